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
