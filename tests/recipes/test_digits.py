"""The embedded default job, run tiny."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sklearn")
from recipe_checks import assert_round_trip  # noqa: E402

from recipes.digits.run import corrupt  # noqa: E402

ROOT = Path(__file__).parents[2]


@pytest.mark.parametrize("kind", ["symmetric", "pairflip"])
def test_corrupt_changes_exactly_the_flagged_labels(kind: str) -> None:
    y = np.arange(100) % 10
    noisy, flags = corrupt(y, kind, 0.4, np.random.default_rng(0))
    assert flags.sum() == 40
    assert (noisy[flags] != y[flags]).all() and (noisy[~flags] == y[~flags]).all()
    if kind == "pairflip":
        assert (noisy[flags] == (y[flags] + 1) % 10).all()


def test_corrupt_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="noise kind"):
        corrupt(np.zeros(3, dtype=int), "gaussian", 0.1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="noise rate"):
        corrupt(np.zeros(3, dtype=int), "symmetric", 1.5, np.random.default_rng(0))


def test_job_runs_tiny_and_writes_its_table(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "recipes.digits", "--settings", "pairflip:0.6", "--seeds", "0", "--steps", "60",
           "--disc-steps", "60",
           "--estimator-steps", "60", "--refine-steps", "60", "--rounds", "1", "--out", str(tmp_path)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == ["bc", "nbcu", "iswbc", "iswbc_paper", "oracle"]
    assert all(0 <= float(r["accuracy"]) <= 1 for r in rows)
    for row in rows[2:4]:  # both estimators put more weight on clean samples than on corrupted ones
        assert float(row["mean_w_clean"]) > float(row["mean_w_corrupted"])
    assert "| pairflip:0.6 | iswbc |" in (tmp_path / "results.md").read_text()
    assert "| pairflip:0.6 | iswbc |" in proc.stdout
    # The demo says where the suspects are and how to get the README's table.
    assert f"{tmp_path / 'suspects_pairflip_0.6.png'}" in proc.stdout and "--seeds 0-9" in proc.stdout
    assert len(proc.stdout.splitlines()) <= 40
    # One quiet progress view: a bar over the 5 runs, none of Lightning's per-run output.
    assert "runs: 5/5" in proc.stderr and "run 5/5: pairflip:0.6 oracle seed 0" in proc.stderr
    for noise in ("GPU available", "Tip", "Trainer.fit", "fitting the", "LeafSpec", "it/s"):
        assert noise not in proc.stdout + proc.stderr, noise
    assert len(proc.stdout) + len(proc.stderr) < 20_000
    # The suspects: every training sample's weight, and a picture of the lowest-weight ones.
    with open(tmp_path / "weights_pairflip_0.6.csv") as f:
        weights = list(csv.DictReader(f))
    assert len(weights) == 1797 - round(0.3 * 1797) and sum(int(r["trusted"]) for r in weights) == 100
    assert list(weights[0]) == ["id", "weight", "given_label", "prediction", "trusted", "corrupted"]
    assert all(float(r["weight"]) >= 0 for r in weights)
    assert (tmp_path / "suspects_pairflip_0.6.png").stat().st_size > 10_000


def test_demo_defaults_to_one_seed_and_reads_seed_ranges() -> None:
    from recipes.common.cli import CLI
    from recipes.digits.run import Config

    cli = CLI()
    cli.add(Config)
    assert cli.parse([]).make(Config).seeds == [0]
    assert cli.parse(["--seeds", "0-9"]).make(Config).seeds == list(range(10))


def test_job_rejects_unknown_method() -> None:
    cmd = [sys.executable, "-m", "recipes.digits", "--methods", "magic"]
    proc = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2 and "unknown method 'magic'" in proc.stderr


@pytest.mark.parametrize("logger", ["csv", "tensorboard", "wandb"])
def test_every_run_logs_its_metrics(tmp_path: Path, logger: str) -> None:
    if logger != "csv":
        pytest.importorskip(logger)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WANDB_MODE": "offline"}
    cmd = [sys.executable, "-m", "recipes.digits", "--methods", "bc,iswbc", "--settings", "pairflip:0.6", "--seeds", "0",
           "--steps", "60", "--estimator-steps", "30", "--refine-steps", "30", "--rounds", "1", "--no-progress",
           "--logger", logger, "--out", str(tmp_path)]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    logs = tmp_path / "logs"
    assert f"logs ({logger}): {logs}" in proc.stdout
    if logger == "csv":
        with open(logs / "digits" / "pairflip_0.6-iswbc-s0" / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        for key in ("train/loss", "weights/ess", "disc/memorisation", "test/accuracy"):
            assert any(r.get(key) for r in rows), key
        assert (logs / "digits" / "pairflip_0.6-bc-s0" / "metrics.csv").exists()
    elif logger == "tensorboard":
        for run in ("pairflip_0.6-bc-s0", "pairflip_0.6-iswbc-s0"):
            assert list((logs / "digits" / run).glob("events.out.tfevents.*")), run
    else:
        assert len(list((logs / "wandb").glob("offline-run-*"))) == 2
    if logger == "csv":
        from recipes.digits.run import main

        assert_round_trip(main, tmp_path, tmp_path / "again", "--no-progress")


def test_resample_draws_the_isw_batches_by_weight() -> None:
    from recipes.digits.run import Config, run_one

    tiny = {"steps": 40, "estimator_steps": 30, "refine_steps": 30, "rounds": 1}
    rows = [run_one("iswbc", "pairflip", 0.6, 0, Config(**tiny, resample=r)) for r in (False, True)]
    # Same weights (the estimator does not see how they are applied), other batches: another classifier.
    assert rows[0]["mean_w_corrupted"] == rows[1]["mean_w_corrupted"]
    assert rows[0]["accuracy"] != rows[1]["accuracy"]
    # The methods without weights ignore it: NBCU's run is the same with or without.
    nbcu = [run_one("nbcu", "pairflip", 0.6, 0, Config(**tiny, resample=r))["accuracy"] for r in (False, True)]
    assert nbcu[0] == nbcu[1]
