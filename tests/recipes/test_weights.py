"""The weight-quality commands, run tiny on the digits data."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytest.importorskip("sklearn")
from recipes.digits.weights import main  # noqa: E402

ROOT = Path(__file__).parents[2]


def test_weights_command_writes_one_row_per_estimator(tmp_path: Path) -> None:
    rows = main(["--data", "pairflip:0.6", "--estimators", "paper,crossfit@steps=20,factorised@steps=30@rounds=0",
                 "--paper-steps", "20", "--out", str(tmp_path)])  # fmt: skip
    assert [r["estimator"] for r in rows] == ["paper", "crossfit@steps=20", "factorised@steps=30@rounds=0"]
    for r in rows:
        assert 0 < r["ess"] <= 1 and r["seconds"] > 0
        assert 0 <= r["dropped_trusted"] <= 1
    assert rows[2]["auc_clean_vs_corrupted"] > 0.6  # even 30 steps of heads find pair-flipped labels
    assert rows[1]["memorisation"] == rows[1]["memorisation"]  # cross-fitted estimators report the gauge
    md = (tmp_path / "results.md").read_text()
    assert "| pairflip:0.6 | factorised@steps=30@rounds=0 |" in md
    assert (tmp_path / "results.csv").read_text().count("\n") == 4


@pytest.mark.parametrize("estimator", ["magic", "crossfit@magic=1"])
def test_weights_command_rejects_unknown_estimators(estimator: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--estimators", estimator])
    assert "estimator" in capsys.readouterr().err


def test_weights_command_rejects_a_bad_setting() -> None:
    from recipes.digits.weights import load

    with pytest.raises(ValueError, match="symmetric:0.4"):
        load("digits:symmetric:0.4", seed=0)


@pytest.mark.parametrize("spec", ["Hopper-v5:noisy_expert:0", "Hopper-v5:noisy_expert:every"])
def test_mujoco_weights_command_rejects_a_bad_subsample(spec: str) -> None:
    pytest.importorskip("gymnasium")
    from recipes.mujoco.weights import load

    with pytest.raises(ValueError, match="positive whole SUBSAMPLE"):
        load(spec, seed=0)


def test_the_measuring_module_imports_no_recipe() -> None:
    tree = ast.parse((ROOT / "recipes" / "common" / "weights.py").read_text())
    modules = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    modules += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in modules if m.startswith("recipes") and not m.startswith("recipes.common")], modules
