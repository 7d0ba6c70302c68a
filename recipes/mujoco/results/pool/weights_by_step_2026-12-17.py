"""Where an estimator puts the clean mass, by episode and by the step of the episode (weights only).

The rows of ``weights_by_step_seed0.txt``: the union's ESS, the ESS of its clean transitions alone,
the corrupted share of the mass, the clean weight quantiles, each clean trajectory's mean weight,
and the mean weight of clean and of held-out trusted transitions by episode step (weights
normalised to mean 1 over the union). Run from the project root, with the datasets a benchmark
folder already holds:

    MINARI_DATASETS_PATH=runs/mujoco_subsample1/minari \\
        python recipes/mujoco/results/pool/weights_by_step_2026-12-17.py Walker2d-v5 noisy_expert \\
        paper,conditional,mixture@outlier=auto,mixture@outlier=auto@pool_episodes=r2 0 1

(the last two arguments: the seed and the trusted trajectory's subsampling).
"""

import sys

import numpy as np
import torch

from recipes.weights import fit, load

BINS = [(0, 1), (1, 5), (5, 20), (20, 50), (50, 100), (100, 300), (300, 1000)]


def ess(w: np.ndarray) -> float:
    return float(w.sum() ** 2 / (w**2).sum() / len(w))


def main(env: str, setting: str, estimators: str, seed: int = 0, sub: str = "1") -> None:
    torch.set_num_threads(1)
    expert, supp, bad, discrete = load(f"mujoco:{env}:{setting}:{sub}", seed)
    n_e = len(expert["obs"])
    clean = ~bad.numpy()
    init = supp["is_init"].numpy().astype(bool)
    step, traj = np.zeros(len(init), dtype=int), np.zeros(len(init), dtype=int)
    for i in range(1, len(init)):
        step[i] = 0 if init[i] else step[i - 1] + 1
        traj[i] = traj[i - 1] + int(init[i])
    estep = np.arange(n_e) * int(sub)  # the trusted transitions' steps
    for est in estimators.split(","):
        cb, sec = fit(expert, supp, bad, discrete, est, seed, paper_steps=2000)
        assert cb.weights is not None
        w = cb.weights.numpy().astype(float)
        w = w / w.mean()
        we, ws = w[:n_e], w[n_e:]
        wc = ws[clean]
        print(f"== {env} {setting} sub{sub} {est} ({sec:.0f}s): n_e {n_e} n_s {len(ws)} clean {clean.mean():.3f}")
        print(f"  ESS all {ess(w):.3f}  ESS clean-only {ess(wc):.3f}  corrupted mass {ws[~clean].sum() / w.sum():.3f}"
              f"  trusted mass {we.sum() / w.sum():.3f}  mean w trusted {we.mean():.2f} clean {wc.mean():.2f}"
              f" corr {ws[~clean].mean():.3f}")  # fmt: skip
        print("  clean w quantiles 5/25/50/75/95: " + " ".join(f"{q:.2f}" for q in np.quantile(wc, [0.05, 0.25, 0.5, 0.75, 0.95]))
              + f"  clean < 0.2 x clean mean: {(wc < 0.2 * wc.mean()).mean():.3f}")  # fmt: skip
        print("  per clean traj mean w: " + " ".join(f"{ws[(traj == t) & clean].mean():.2f}" for t in np.unique(traj[clean])))
        parts = []
        for lo, hi in BINS:
            m = (estep >= lo) & (estep < hi)
            if m.any():
                parts.append(f"[{lo},{hi}) {we[m].mean():.2f}/{(we[m] < 0.5 * w.max()).mean():.2f}")
        print("  trusted by step (mean w / dropped<0.5max): " + " ".join(parts))
        print("  diag:", {k: round(v, 3) for k, v in getattr(cb.estimator, "diagnostics", {}).items()})
        print(f"  dropped (<0.5 max): trusted {(we < 0.5 * w.max()).mean():.3f} clean {(wc < 0.5 * w.max()).mean():.3f}")
        print("  by step (clean mean w): " + " ".join(f"[{lo},{hi}) {ws[clean & (step >= lo) & (step < hi)].mean():.2f}"
                                                     for lo, hi in BINS if (clean & (step >= lo) & (step < hi)).any()))


if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0], a[1], a[2], int(a[3]) if len(a) > 3 else 0, a[4] if len(a) > 4 else "1")
