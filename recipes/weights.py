"""Weight quality in seconds: every ratio estimator on a recipe's data, no learner, no environment.

For each data set and estimator it fits the weights exactly as ``DiscriminatorCallback`` does
before training and reports what matters about them: the effective sample size, the mean
weight on trusted, clean and corrupted samples, how well the weights rank clean above corrupted
supplementary samples (AUC; the data sets here know their corruption), the share of clean and of
trusted samples all but dropped (weight under half the largest; the trusted share needs no
corruption flag, and for a cross-fitted estimator it is measured out of fold), the memorisation gauge
(weight a member gives trusted samples it trained on / the weight they get held out) and the
estimator's held-out loss, and the seconds it took.

Run::

    python -m recipes.weights --data digits:symmetric:0.4,digits:pairflip:0.6 --seeds 0,1,2
    python -m recipes.weights --data mujoco:Hopper-v5:noisy_expert --estimators paper,crossfit,conditional

An estimator may carry keyword arguments: ``conditional@marginal_floor=0.1@folds=3@hidden_sizes=64x64@residual=true``.

Data: ``digits:KIND:RATE`` (the main job's data) or ``mujoco:ENV:SETTING[:SUBSAMPLE]`` (the MuJoCo
recipe's, built from the committed experts; needs the ``mujoco`` extra; ``SUBSAMPLE`` keeps every
n-th step of the trusted trajectory, the recipe's ``--subsample``: 20 unless given, 1 is the paper's
protocol). ``paper`` is the in-sample
discriminator fitted for ``--paper-steps`` steps before training (its ``pretrain`` schedule).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import nn
from torch.utils.data import DataLoader

from lightning_iswbc import DiscriminatorCallback, batch_collate, make_union, weighted_mean
from lightning_iswbc.estimators import ESTIMATORS, make_estimator

COLUMNS = ("ess", "mean_w_trusted", "mean_w_clean", "mean_w_corrupted", "auc_clean_vs_corrupted", "dropped_clean",
           "dropped_trusted", "memorisation", "heldout_loss", "seconds")  # fmt: skip


class NullLearner(L.LightningModule):
    """One parameter, one step: just enough of a module for the callback to fit its weights."""

    def __init__(self) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.zeros(1))

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        return weighted_mean(self.p.expand(len(batch["index"])) ** 2, batch)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.0)


def load(spec: str, seed: int) -> tuple[dict, dict, torch.Tensor, bool]:
    """(expert, supplementary, is_corrupted, discrete) for ``digits:KIND:RATE`` or ``mujoco:ENV:SETTING``."""
    kind, _, rest = spec.partition(":")
    if kind == "digits":
        from recipes.digits.run import Config, make_data

        noise, _, rate = rest.partition(":")
        d = make_data(noise, float(rate), seed, Config())
        return d["expert"], d["supplementary"], d["is_corrupted"], True  # type: ignore[return-value]
    if kind == "mujoco":
        from recipes.mujoco.train import Config as MujocoConfig
        from recipes.mujoco.train import load_data

        env, _, setting = rest.partition(":")
        setting, _, every = setting.partition(":")
        if every and not (every.isdigit() and int(every) > 0):
            raise ValueError(f"mujoco:ENV:SETTING:SUBSAMPLE takes a positive whole SUBSAMPLE, got {every!r} in {spec!r}")
        data = load_data(MujocoConfig(env=env, setting=setting, seed=seed, subsample=int(every or 20)))
        return data.expert, data.supplementary, data.is_corrupted, False
    raise ValueError("--data entries look like digits:symmetric:0.4, mujoco:Hopper-v5:noisy_expert or "
                     f"mujoco:Hopper-v5:noisy_expert:1, got {spec!r}")


def fit(expert: dict, supp: dict, bad: torch.Tensor, discrete: bool, estimator: str, seed: int,
        paper_steps: int) -> tuple[DiscriminatorCallback, float]:  # fmt: skip
    """The callback with its weights fitted as before training, and the seconds the fit took."""
    union = make_union(expert, supp, is_corrupted=bad)
    emb = "onehot" if discrete else "identity"
    if estimator == "paper":
        cb = DiscriminatorCallback(expert, union, target_embedding=emb, estimator="paper", schedule="pretrain",
                                   pretrain_steps=paper_steps, seed=seed,
                                   gradient_penalty=None if discrete else "interpolates")  # fmt: skip
    else:
        cb = DiscriminatorCallback(expert, union, target_embedding=emb, estimator=make_estimator(estimator), seed=seed)
    trainer = L.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_model_summary=False, enable_progress_bar=False, callbacks=[cb])  # fmt: skip
    t0 = time.perf_counter()
    trainer.fit(NullLearner(), DataLoader(union, batch_size=32, collate_fn=batch_collate))
    return cb, time.perf_counter() - t0


def dropped(weights: torch.Tensor) -> torch.Tensor:
    """Which samples an estimator all but drops: weight under half the largest."""
    return weights < 0.5 * weights.max()


def measure(expert: dict, supp: dict, bad: torch.Tensor, discrete: bool, estimator: str, seed: int,
            paper_steps: int) -> dict[str, float]:  # fmt: skip
    cb, seconds = fit(expert, supp, bad, discrete, estimator, seed, paper_steps)
    m = cb.weight_metrics()
    diag = getattr(cb.estimator, "diagnostics", {}) if estimator != "paper" else {}
    gauge = next((v for k, v in diag.items() if k.endswith("memorisation")), float("nan"))
    held = next((v for k, v in diag.items() if "heldout" in k), float("nan"))
    w, corrupted = cb.weights, cb.union.is_corrupted
    assert w is not None and corrupted is not None
    clean = ~cb.union.is_expert & ~corrupted
    share = float(dropped(w)[clean].float().mean()) if bool(clean.any()) else float("nan")
    trusted = float(dropped(w)[cb.union.is_expert].float().mean())  # needs no corruption flag
    return {"ess": m["weights/ess"], "mean_w_trusted": m["weights/mean_expert"],
            "mean_w_clean": m.get("weights/mean_clean", float("nan")),
            "mean_w_corrupted": m.get("weights/mean_corrupted", float("nan")),
            "auc_clean_vs_corrupted": m.get("weights/auc_clean_vs_corrupted", float("nan")),
            "dropped_clean": share, "dropped_trusted": trusted, "memorisation": gauge, "heldout_loss": held,
            "seconds": seconds}  # fmt: skip


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| data | estimator | " + " | ".join(COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]
    for key in dict.fromkeys((r["data"], r["estimator"]) for r in rows):
        rs = [r for r in rows if (r["data"], r["estimator"]) == key]
        cells = []
        for c in COLUMNS:
            vals = [float(r[c]) for r in rs if r[c] == r[c]]  # NaN: not reported by this estimator
            sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
            cells.append(f"{statistics.mean(vals):.2f} ± {sd:.2f}" if vals else "-")
        lines.append(f"| {key[0]} | {key[1]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", default="digits:symmetric:0.4,digits:pairflip:0.6", help="comma-separated data sets")
    p.add_argument("--estimators", default=",".join(ESTIMATORS),
                   help=f"subset of {','.join(ESTIMATORS)} (a*b: their weights multiplied)")
    p.add_argument("--seeds", default="0")
    p.add_argument("--paper-steps", type=int, default=2000, help="steps of the paper's in-sample discriminator")
    p.add_argument("--out", default="runs/weights", help="folder for results.csv and results.md")
    a = p.parse_args(argv)
    estimators = a.estimators.split(",")
    for e in estimators:
        if e == "paper":
            continue
        try:
            make_estimator(e)  # the names and options it reads, as the callback will
        except (TypeError, ValueError) as err:
            p.error(f"unknown estimator {e!r} ({err}); choose from {', '.join(ESTIMATORS)}")
    torch.set_num_threads(1)
    rows = []
    for spec in a.data.split(","):
        for seed in [int(s) for s in a.seeds.split(",")]:
            expert, supp, bad, discrete = load(spec, seed)
            for est in estimators:
                if est.startswith("factorised") and not discrete:
                    continue  # classifier heads need discrete targets
                rows.append({"data": spec, "estimator": est, "seed": seed,
                             **measure(expert, supp, bad, discrete, est, seed, a.paper_steps)})  # fmt: skip
                print(f"{spec} {est} seed {seed}: " + ", ".join(f"{k} {rows[-1][k]:.3f}" for k in COLUMNS), flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    md = table(rows)
    (out / "results.md").write_text(md + "\n")
    print("\n" + md + f"\n\nwritten: {out / 'results.csv'}, {out / 'results.md'}")
    return rows


if __name__ == "__main__":
    main()
