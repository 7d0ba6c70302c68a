"""A real 2-process gloo DDP run through a Lightning Trainer (no mocks)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import torch

WORKER = Path(__file__).parent / "ddp_worker.py"


def run_worker(out: Path, epochs: int, ckpt: Path | None = None, estimator: str = "paper") -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1]), "OMP_NUM_THREADS": "1", "ISWBC_ESTIMATOR": estimator}
    cmd = [sys.executable, str(WORKER), str(out), str(epochs)] + ([str(ckpt)] if ckpt else [])
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [torch.load(out / f"rank{r}.pt", weights_only=False) for r in (0, 1)]


@pytest.mark.parametrize("estimator", ["paper", "factorised", "conditional", "mixture", "product", "pooled", "demodice"])
def test_ddp_weights_identical_shards_disjoint_and_resume_exact(tmp_path: Path, estimator: str) -> None:
    full = run_worker(tmp_path / "full", epochs=3, estimator=estimator)
    r0, r1 = full
    # Identical weights and discriminators on every rank (gradients all-reduced, weights all-gathered).
    assert torch.equal(r0["weights"], r1["weights"])
    assert all(torch.equal(a, b) for a, b in zip(r0["disc"], r1["disc"]))
    assert all(torch.equal(a, b) for a, b in zip(r0["params"], r1["params"]))
    for epoch in range(3):
        # Every rank drew the same global sequence ...
        assert r0["draws"][epoch] == r1["draws"][epoch]
        # ... and the two shards are disjoint pieces whose union is that draw.
        shards = Counter(r0["seen"][epoch]) + Counter(r1["seen"][epoch])
        assert shards == Counter(r0["draws"][epoch])
        assert len(r0["seen"][epoch]) == len(r1["seen"][epoch]) == 128
    assert r0["draws"][0] != r0["draws"][1]  # epochs differ: set_epoch reached the sampler
    # The union-wide pass: each rank computed only its own contiguous half, and both ended with all of it.
    n = len(r0["gathered"])
    assert set(r0["computed"]).isdisjoint(r1["computed"])
    assert sorted(r0["computed"] + r1["computed"]) == list(range(n))
    assert len(r0["computed"]) == len(r1["computed"]) == n // 2
    assert torch.equal(r0["gathered"], torch.arange(n).float()) and torch.equal(r1["gathered"], r0["gathered"])

    # Interrupted after 2 epochs, resumed to 3: the same weights, draws and parameters.
    part = tmp_path / "part"
    run_worker(part, epochs=2, estimator=estimator)
    resumed = run_worker(tmp_path / "resumed", epochs=3, ckpt=part / "ckpt" / "last.ckpt", estimator=estimator)
    for rank in (0, 1):
        assert torch.equal(resumed[rank]["weights"], full[rank]["weights"])
        assert resumed[rank]["draws"][2] == full[rank]["draws"][2]
        assert resumed[rank]["seen"][2] == full[rank]["seen"][2]
        assert all(torch.equal(a, b) for a, b in zip(resumed[rank]["params"], full[rank]["params"]))
        assert all(torch.equal(a, b) for a, b in zip(resumed[rank]["disc"], full[rank]["disc"]))
