"""Which clean transitions an estimator drops, by the step of the episode they are at (seed 0, weights only).

The rows of ``dropped_by_step_seed0.csv``. Run from the project root, with the datasets a benchmark
folder already holds:

    MINARI_DATASETS_PATH=runs/mujoco_bounded/minari \
        python recipes/mujoco/results/bounded/dropped_by_step_2026-12-17.py Walker2d-v5 expert_random mixture@outlier=auto
"""

import sys

import numpy as np
import torch

from recipes.weights import dropped, fit, load

BINS = [(0, 1), (1, 5), (5, 20), (20, 50), (50, 100), (100, 300), (300, 1000)]


def main(env: str, setting: str, estimator: str) -> None:
    torch.set_num_threads(1)
    expert, supp, bad, discrete = load(f"mujoco:{env}:{setting}", 0)
    cb, _ = fit(expert, supp, bad, discrete, estimator, 0, paper_steps=0)
    assert cb.weights is not None
    drop = dropped(cb.weights)[len(expert["obs"]) :].numpy()
    clean = ~bad.numpy()
    init = supp["is_init"].numpy().astype(bool)
    step = np.zeros(len(init), dtype=int)  # the step of the episode each transition is at
    for i in range(1, len(init)):
        step[i] = 0 if init[i] else step[i - 1] + 1
    drop = clean & drop
    print(f"{env} {setting} {estimator}: clean dropped {drop.sum() / clean.sum():.4f}")
    for lo, hi in BINS:
        m = clean & (step >= lo) & (step < hi)
        if m.any():
            print(f"steps [{lo}, {hi}): {m.sum()} clean transitions, dropped {100 * (drop & m).sum() / m.sum():.1f}%")
    metrics = cb.weight_metrics()
    print({k: round(v, 3) for k, v in metrics.items() if "clean" in k or "corrupted" in k or k.endswith("ess")})


if __name__ == "__main__":
    main(*sys.argv[1:4])
