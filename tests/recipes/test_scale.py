"""The scale command on a small union: every stage runs and is reported."""

from __future__ import annotations

from pathlib import Path

from recipes.scale import main


def test_scale_reports_every_stage(tmp_path: Path) -> None:
    rows = main(["--sizes", "3000", "--data-dir", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
                 "--skip-multinomial"])  # fmt: skip
    assert [r["stage"] for r in rows] == ["write + memory-map the data", "make_union", "fit + union-wide weights",
                                          "union-wide weights alone (one pass)", "one epoch of sampler draws"]
    assert all(r["n"] == 3000 and r["seconds"] >= 0 and r["peak_rss_mb"] > 0 for r in rows)
    assert (tmp_path / "out" / "results.md").read_text().count("| 3,000 |") == 5
    assert (tmp_path / "data" / "x_3000.npy").is_file()


def test_scale_times_any_named_estimator_as_one_fit_and_refuses_a_wrong_name(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    import pytest

    rows = main(["--sizes", "2000", "--data-dir", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
                 "--skip-multinomial", "--estimator", "crossfit@steps=20@hidden_sizes=8@folds=2"])  # fmt: skip
    assert [r["stage"] for r in rows][2] == "fit_weights, estimator='crossfit@steps=20@hidden_sizes=8@folds=2'"
    assert len(rows) == 4
    with pytest.raises(SystemExit):
        main(["--sizes", "2000", "--estimator", "magic"])
    assert "unknown estimator 'magic'" in capsys.readouterr().err
