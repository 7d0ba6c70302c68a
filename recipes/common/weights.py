"""Weight quality in seconds: ratio estimators on a recipe's data, no learner, no environment.

For each data set and estimator it fits the weights with :func:`lightning_iswbc.fit_weights`
(what ``DiscriminatorCallback`` does before training) and reports what matters about them: the
effective sample size, the mean weight on trusted, clean and corrupted samples, how well the weights
rank clean above corrupted supplementary samples (AUC; the data sets here know their corruption),
the share of clean and of trusted samples all but dropped (weight under half the largest; the
trusted share needs no corruption flag, and for a cross-fitted estimator it is measured out of fold),
the memorisation gauge (weight a member gives trusted samples it trained on / the weight they get
held out), the estimator's held-out loss, and the seconds it took.

A recipe's command gives its data (``load(spec, seed)``) to :func:`main`; this module imports no
recipe. The commands: ``python -m recipes.digits.weights`` and ``python -m recipes.mujoco.weights``.
An estimator may carry keyword arguments: ``conditional@marginal_floor=0.1@folds=3@hidden_sizes=64x64``;
``paper`` is the in-sample discriminator fitted for ``--paper-steps`` steps (its ``pretrain``
schedule; with the interpolate gradient penalty on continuous targets, as published).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from lightning_iswbc import PaperDiscriminator, RatioEstimator, fit_weights, make_estimator
from lightning_iswbc.estimators import ESTIMATORS

__all__ = ["COLUMNS", "Loader", "dropped", "estimator_of", "main", "measure", "table"]

COLUMNS = ("ess", "mean_w_trusted", "mean_w_clean", "mean_w_corrupted", "auc_clean_vs_corrupted", "dropped_clean",
           "dropped_trusted", "memorisation", "heldout_loss", "seconds")  # fmt: skip

#: ``load(spec, seed) -> (trusted, supplementary, is_corrupted, discrete)``: a recipe's data set by its spec.
Loader = Callable[[str, int], tuple[dict[str, Tensor], dict[str, Tensor], Tensor, bool]]


def estimator_of(name: str, discrete: bool, paper_steps: int) -> RatioEstimator:
    """``paper``: the paper's discriminator, ``paper_steps`` steps; any other name: ``make_estimator(name)``."""
    if name == "paper":
        return PaperDiscriminator(steps=paper_steps, gradient_penalty=None if discrete else "interpolates")
    return make_estimator(name)


def dropped(weights: Tensor) -> Tensor:
    """Which samples an estimator all but drops: weight under half the largest."""
    return weights < 0.5 * weights.max()


def measure(trusted: dict[str, Tensor], supp: dict[str, Tensor], bad: Tensor, discrete: bool, estimator: str,
            seed: int, paper_steps: int) -> dict[str, float]:  # fmt: skip
    """One estimator's weights on one data set: the :data:`COLUMNS`."""
    t0 = time.perf_counter()
    res = fit_weights(trusted, supp, estimator_of(estimator, discrete, paper_steps),
                      target_embedding="onehot" if discrete else "identity", is_corrupted=bad, seed=seed)  # fmt: skip
    seconds = time.perf_counter() - t0
    m, diag = res.metrics(), res.diagnostics
    gauge = next((v for k, v in diag.items() if k.endswith("memorisation")), float("nan"))
    held = next((v for k, v in diag.items() if "heldout" in k), float("nan"))
    w, trusted_part = res.weights, res.is_expert
    assert res.is_corrupted is not None
    clean = ~trusted_part & ~res.is_corrupted
    share = float(dropped(w)[clean].float().mean()) if bool(clean.any()) else float("nan")
    return {"ess": m["weights/ess"], "mean_w_trusted": m["weights/mean_expert"],
            "mean_w_clean": m.get("weights/mean_clean", float("nan")),
            "mean_w_corrupted": m.get("weights/mean_corrupted", float("nan")),
            "auc_clean_vs_corrupted": m.get("weights/auc_clean_vs_corrupted", float("nan")),
            "dropped_clean": share, "dropped_trusted": float(dropped(w)[trusted_part].float().mean()),
            "memorisation": gauge, "heldout_loss": held, "seconds": seconds}  # fmt: skip


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: mean ± std over seeds per (data, estimator); ``-`` where an estimator reports nothing."""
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


def main(argv: list[str] | None, *, load: Loader, description: str, default_data: str, data_help: str,
         out: str) -> list[dict[str, Any]]:  # fmt: skip
    """The command: ``--data`` specs (read by ``load``), ``--estimators``, ``--seeds``; writes
    ``results.csv`` and ``results.md`` into ``--out`` and returns the rows."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=default_data, help=f"comma-separated data sets: {data_help} (default {default_data})")
    p.add_argument("--estimators", default=",".join(ESTIMATORS),
                   help=f"subset of {','.join(ESTIMATORS)}, options as conditional@folds=3 (a*b: weights multiplied)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds, ranges as 0-2 (default 0)")
    p.add_argument("--paper-steps", type=int, default=2000, help="steps of the paper's discriminator (default 2000)")
    p.add_argument("--out", default=out, help=f"folder of results.csv and results.md (default {out})")
    a = p.parse_args(argv)
    estimators = a.estimators.split(",")
    for e in estimators:
        try:
            estimator_of(e, True, a.paper_steps)  # the names and options it reads, before any data are loaded
        except (TypeError, ValueError) as err:
            p.error(f"estimator {e!r}: {err}")
    try:
        seeds = [s for part in a.seeds.split(",") for s in _seeds(part)]
    except ValueError:
        p.error(f"--seeds takes whole numbers and ranges as 0,1,2 or 0-2, got {a.seeds!r}")
    torch.set_num_threads(1)
    rows = []
    for spec in a.data.split(","):
        for seed in seeds:
            trusted, supp, bad, discrete = load(spec, seed)
            for est in estimators:
                if est.startswith("factorised") and not discrete:
                    continue  # classifier heads need discrete targets
                rows.append({"data": spec, "estimator": est, "seed": seed,
                             **measure(trusted, supp, bad, discrete, est, seed, a.paper_steps)})  # fmt: skip
                print(f"{spec} {est} seed {seed}: " + ", ".join(f"{k} {rows[-1][k]:.3f}" for k in COLUMNS), flush=True)
    folder = Path(a.out)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    md = table(rows)
    (folder / "results.md").write_text(md + "\n")
    print("\n" + md + f"\n\nwritten: {folder / 'results.csv'}, {folder / 'results.md'}")
    return rows


def _seeds(part: str) -> list[int]:
    lo, sep, hi = part.strip().partition("-")
    return list(range(int(lo), int(hi) + 1)) if sep and lo else [int(part)]
