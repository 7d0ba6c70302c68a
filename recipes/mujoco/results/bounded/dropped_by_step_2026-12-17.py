"""Which clean transitions an estimator drops, by the step of the episode they are at (seed 0, weights only).

The rows of ``dropped_by_step_seed0.csv``. Run from the project root, with the datasets a benchmark
folder already holds:

    MINARI_DATASETS_PATH=runs/mujoco_bounded/minari \
        python recipes/mujoco/results/bounded/dropped_by_step_2026-12-17.py Walker2d-v5 expert_random mixture@outlier=auto
"""

import sys

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from lightning_iswbc import DiscriminatorCallback, batch_collate, make_union
from lightning_iswbc.estimators import make_estimator
from recipes.mujoco.train import Config, load_data, resolve
from recipes.weights import NullLearner

BINS = [(0, 1), (1, 5), (5, 20), (20, 50), (50, 100), (100, 300), (300, 1000)]


def main(env: str, setting: str, estimator: str) -> None:
    torch.set_num_threads(1)
    d = load_data(resolve(Config(env=env, setting=setting, seed=0)))
    union = make_union(d.expert, d.supplementary, is_corrupted=d.is_corrupted)
    cb = DiscriminatorCallback(d.expert, union, target_embedding="identity", estimator=make_estimator(estimator), seed=0)
    trainer = L.Trainer(max_steps=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_model_summary=False, enable_progress_bar=False, callbacks=[cb])  # fmt: skip
    trainer.fit(NullLearner(), DataLoader(union, batch_size=32, collate_fn=batch_collate))
    assert cb.weights is not None
    w = cb.weights.numpy()
    supp = w[len(d.expert["obs"]) :]
    clean = ~d.is_corrupted.numpy()
    init = d.supplementary["is_init"].numpy().astype(bool)
    step = np.zeros(len(init), dtype=int)  # the step of the episode each transition is at
    for i in range(1, len(init)):
        step[i] = 0 if init[i] else step[i - 1] + 1
    dropped = clean & (supp < 0.5 * w.max())
    print(f"{env} {setting} {estimator}: clean dropped {dropped.sum() / clean.sum():.4f}")
    for lo, hi in BINS:
        m = clean & (step >= lo) & (step < hi)
        if m.any():
            print(f"steps [{lo}, {hi}): {m.sum()} clean transitions, dropped {100 * (dropped & m).sum() / m.sum():.1f}%")
    metrics = cb.weight_metrics()
    print({k: round(v, 3) for k, v in metrics.items() if "clean" in k or "corrupted" in k or k.endswith("ess")})


if __name__ == "__main__":
    main(*sys.argv[1:4])
