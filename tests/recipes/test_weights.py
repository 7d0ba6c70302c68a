"""The weight-quality command, run tiny on the digits data."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("sklearn")
from recipes.weights import main  # noqa: E402


def test_weights_command_writes_one_row_per_estimator(tmp_path: Path) -> None:
    rows = main(["--data", "digits:pairflip:0.6", "--estimators", "paper,crossfit@steps=20,factorised@steps=30@rounds=0",
                 "--paper-steps", "20", "--out", str(tmp_path)])  # fmt: skip
    assert [r["estimator"] for r in rows] == ["paper", "crossfit@steps=20", "factorised@steps=30@rounds=0"]
    for r in rows:
        assert 0 < r["ess"] <= 1 and r["seconds"] > 0
        assert 0 <= r["dropped_trusted"] <= 1
    assert rows[2]["auc_clean_vs_corrupted"] > 0.6  # even 30 steps of heads find pair-flipped labels
    assert rows[1]["memorisation"] == rows[1]["memorisation"]  # cross-fitted estimators report the gauge
    md = (tmp_path / "results.md").read_text()
    assert "| digits:pairflip:0.6 | factorised@steps=30@rounds=0 |" in md
    assert (tmp_path / "results.csv").read_text().count("\n") == 4


def test_weights_command_rejects_unknown_estimators() -> None:
    with pytest.raises(SystemExit):
        main(["--estimators", "magic"])


@pytest.mark.parametrize("spec", ["mujoco:Hopper-v5:noisy_expert:0", "mujoco:Hopper-v5:noisy_expert:every"])
def test_weights_command_rejects_a_bad_subsample(spec: str) -> None:
    from recipes.weights import load

    with pytest.raises(ValueError, match="positive whole SUBSAMPLE"):
        load(spec, seed=0)
