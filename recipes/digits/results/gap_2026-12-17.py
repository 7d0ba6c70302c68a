"""Where ISW-BC's points to the oracle go on the digits job (recipes/digits/README.md, "Where the
last points go"): the default estimator's weights, fitted as the job fits them, then the
prototype's plain-PyTorch learner (the job's MLP, Adam, 1500 steps at batch 64) trained on edited
weights. Not part of the recipe; kept so the numbers can be rerun:

    python recipes/digits/results/gap_2026-12-17.py symmetric:0.4

Prints, per seed: how many clean supplementary samples the weights drop and corrupted ones they
keep, the learner's test accuracy (%) on the weights as they are, on the oracle's selection, on
the oracle's plus the kept corrupted samples, on the oracle's minus the dropped clean ones, on the
weights with the corrupted samples zeroed, and with cuts relative to the median kept weight.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader

from lightning_iswbc import DiscriminatorCallback, batch_collate, make_union
from lightning_iswbc.estimators import FactorisedClassifierRatio
from recipes.digits.run import Config, make_data
from recipes.weights import NullLearner

_spec = importlib.util.spec_from_file_location("proto", Path(__file__).with_name("prototype_2026-12-16.py"))
assert _spec is not None and _spec.loader is not None
_proto = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_proto)


def weights(expert: dict, union: object, cfg: Config, seed: int) -> torch.Tensor:
    """The job's ISW-BC weights (its estimator, clip and cut), fitted as before training."""
    est = FactorisedClassifierRatio(steps=cfg.estimator_steps, refine_steps=cfg.refine_steps, rounds=cfg.rounds,
                                    refine=cfg.refine)  # fmt: skip
    cb = DiscriminatorCallback(expert, union, target_embedding="onehot", num_classes=10, estimator=est,
                               clip_max=cfg.clip_max, delta=cfg.delta, seed=seed)  # fmt: skip
    trainer = L.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_model_summary=False, enable_progress_bar=False, callbacks=[cb])  # fmt: skip
    trainer.fit(NullLearner(), DataLoader(union, batch_size=32, collate_fn=batch_collate))  # type: ignore[arg-type]
    return cb.weights.float()


def main(setting: str) -> None:
    torch.set_num_threads(1)
    kind, rate = setting.split(":")
    cfg = Config()
    for seed in (0, 1, 2):
        d = make_data(kind, float(rate), seed, cfg)
        ex, sp, bad = d["expert"], d["supplementary"], d["is_corrupted"]
        w = weights(ex, make_union(ex, sp, is_corrupted=bad), cfg, seed)
        ne, n = len(ex["obs"]), len(w)
        x, y = torch.cat([ex["obs"], sp["obs"]]), torch.cat([ex["action"], sp["action"]])
        corr = torch.cat([torch.zeros(ne, dtype=torch.bool), bad])
        sup, clean, kept = torch.arange(n) >= ne, ~corr, w > 0
        tx, ty = d["test"]["obs"], d["test"]["action"]

        def acc(ww: torch.Tensor, x: torch.Tensor = x, y: torch.Tensor = y, tx: torch.Tensor = tx,
                ty: torch.Tensor = ty, seed: int = seed) -> float:  # fmt: skip
            net = _proto.learner(x, y, ww.float(), seed)
            with torch.no_grad():
                return round(100 * float((net(tx).argmax(1) == ty).float().mean()), 2)

        med = float(w[kept].median())
        res = {
            "weights": acc(w), "oracle": acc(clean), "oracle + kept corrupted": acc(clean | (kept & corr)),
            "oracle - dropped clean": acc(clean & kept), "weights, corrupted zeroed": acc(torch.where(corr, 0 * w, w)),
            **{f"cut at {r} x median kept": acc(torch.where(w >= r * med, w, 0 * w)) for r in (0.45, 0.6, 0.75)},
        }  # fmt: skip
        kc = w[corr & kept].sort().values
        print(f"{setting} seed {seed}: dropped clean {int((sup & clean & ~kept).sum())} of {int((sup & clean).sum())}, "
              f"kept corrupted {int((corr & kept).sum())} of {int(corr.sum())} (weights {[round(float(v), 2) for v in kc]}; "
              f"median kept weight {med:.2f}); accuracy {res}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "symmetric:0.4")
