"""The robustness suite: the library's default weighting on corruptions nobody tuned it on.

Three kinds of cells:

- **trained** (digits, ``recipes/robustness/corruptions.py``): symmetric, pair-flip, two-class,
  instance-dependent noise, out-of-distribution rows, covariate shift with its true ratio known,
  10 / 100 / 1000 trusted samples. Each cell trains the digits recipe's learner (its ``Classifier``,
  MLP 64-256-256-10, Adam 1e-3, batch 64) on these data selections: ``bc`` (trusted only), ``nbcu``
  (the union, weight 1), ``iswbc`` (the union weighted by ``DiscriminatorCallback`` with the
  library's default estimator, ``estimator="auto"``: on labels the held-out selection among the
  label ratio, BC and the label ratio mixed half-and-half with NBCU), ``iswbc_labels`` and
  ``iswbc_defensive`` (the same with the label ratio, ``"labels"``, and with its mixture,
  ``"labels@defensive=0.5"``: the selection's estimator candidates, so each pick can be scored
  against the candidates' own runs),
  ``iswbc_paper`` (the same with the paper's in-sample discriminator on [pixels, one-hot label],
  fitted before training) and ``oracle``
  (trusted + the clean supplementary rows; it alone reads the corruption flags), and the baselines
  ``demodice`` (every row a one-step episode, ``γ = 0``, the union's inputs its initial states) and
  ``dwbc`` (the classifier's own log-likelihood in its discriminator), both as published otherwise.
  Both ISW-BC methods post-process their weights alike (capped at ``clip_max``, under ``delta`` dropped).
- **trained control** (MuJoCo, and MinAtar on a learning DQN's replay: ``recipes/robustness/control.py``):
  the MuJoCo and atari recipes' policies and methods, scored by normalised return;
- **weight-only** (MuJoCo, ``recipes/robustness/control.py``), where training to a return costs
  too much here: each estimator's weights from ``fit_weights`` and their quality alone (ESS, the
  weight mass on corrupted samples, the clean-vs-corrupted AUC).

Run::

    python -m recipes.robustness --quick          # a subset, <= 15 minutes on a 2-core CPU
    python -m recipes.robustness                  # the full suite
    python -m recipes.robustness --report-only --out recipes/robustness/results   # the table from run files

Every run is one file ``<out>/runs/<name>.json``: a rerun resumes, ``--report-only`` only reads them.
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader

from lightning_iswbc import (
    DemoDICE,
    DiscriminatorCallback,
    TensorDictDataset,
    WeightPostprocess,
    batch_collate,
    fit_weights,
    make_union,
)
from lightning_iswbc.estimators import make_estimator
from recipes.common.cli import CLI, GridOptions
from recipes.common.grid import Cell, load_runs, run_grid
from recipes.common.methods import METHODS as ALL_METHODS
from recipes.common.methods import check_method, make_weighting
from recipes.common.progress import quiet_lightning
from recipes.common.results import write_csv, write_markdown
from recipes.digits.run import Classifier
from recipes.robustness import control as control_data
from recipes.robustness import corruptions, report

METHODS = ("bc", "nbcu", "iswbc", "iswbc_labels", "iswbc_defensive", "iswbc_paper", "oracle", "demodice", "dwbc")
#: The methods that fit a selection candidate by name, and its estimator (the report's
#: ``CANDIDATE_METHODS`` read the other way; BC and NBCU are methods of their own).
CANDIDATE_ESTIMATORS = {m: c for c, m in report.CANDIDATE_METHODS.items() if c not in ("bc", "nbcu")}
#: Learners of the trained control cells: every method of the recipes' one factory.
CONTROL_METHODS = ALL_METHODS
#: A run's rough time relative to BC's on a digits cell (measured here), which orders ``--jobs`` only: the
#: default's selection fits every candidate; a trained control cell trains a policy, weight-only cells are fits.
_COST = {"iswbc": 30.0, "iswbc_defensive": 15.0, "iswbc_labels": 7.0, "iswbc_paper": 5.0}
FULL_CELLS = ("symmetric:0.4@100", "pairflip:0.45@100", "concentrated:0.6@100", "instance@100", "ood:0.3@100",
              "covariate@100", "symmetric:0.4@10", "symmetric:0.4@1000", "instance@10", "instance@1000")  # fmt: skip
FULL_CONTROL = tuple(f"{env}:{s}" for env in ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5")
                     for s in ("noisy_expert", "expert_random", "gaussian", "worse")) + (
    "Hopper-v5:worse:1", "Hopper-v5:other_agent", "Hopper-v5:replay")  # fmt: skip


@dataclass
class Config:
    """What the suite runs; the defaults are the full suite, ``--quick`` a subset (:data:`QUICK`).

    Attributes:
        cells: trained digits cells, ``kind[:rate][@n_trusted]`` (``recipes/robustness/corruptions.py``).
        methods: learners of the trained cells, a subset of bc, nbcu, iswbc, iswbc_labels and
            iswbc_defensive (the estimators ``"labels"`` and ``"labels@defensive=0.5"``, the
            default's estimator candidates on labels), iswbc_paper, oracle,
            demodice (each row a one-step episode: ``done = 1``, ``γ = 0``, the union's inputs its
            initial states, so ``ν(x)`` divides the input ratio out of the cost network's), dwbc.
        seeds: seeds of the trained cells (the split, the corruption, the networks, the batches).
        steps: classifier gradient steps of every method (the digits recipe's 1500).
        batch_size: classifier batch size (the digits recipe's).
        lr: classifier Adam learning rate (the digits recipe's).
        hidden: classifier hidden width, two layers (the digits recipe's).
        default: ``iswbc``'s estimator: the library's default.
        paper: ``iswbc_paper``'s estimator, the paper's in-sample discriminator with its options.
        paper_input: ``classifier``: the paper's discriminator sees the classifier's own penultimate
            features (gradient stopped) and is refitted every 10 epochs, Adam 1e-3, weight decay 1e-4
            (the digits recipe's ``iswbc_paper``, but at the estimator's own batch of 256 where that
            recipe draws 64, and with ``delta`` where it has none); ``pixels``: it sees [pixels,
            one-hot label], fitted once before training.
        clip_max: both ISW-BC methods: cap on the weights (the digits recipe's).
        delta: both ISW-BC methods: weights under it are dropped (the paper's δ; the digits recipe's).
        control: weight-only MuJoCo cells, ``ENV:SETTING[:SUBSAMPLE]`` (``recipes/robustness/control.py``).
        control_estimators: estimators of the weight-only cells, as ``fit_weights`` reads them.
        control_seeds: seeds of the weight-only cells.
        control_trained: trained MuJoCo cells (the same ``ENV:SETTING[:SUBSAMPLE]`` data): each method
            of ``control_methods`` trains the MuJoCo recipe's policy for ``control_steps`` steps and is
            scored by its normalised return (10 evaluation episodes every 1 500 steps, the mean of
            the last 3 evaluations; 0% the random policy, 100% the committed expert).
        control_methods: learners of the trained control cells, a subset of the MuJoCo recipe's
            bc, nbcu, iswbc, iswbc_paper, oracle, demodice, dwbc (``iswbc`` with ``default``).
        control_steps: policy gradient steps of the trained control cells.
        control_trained_seeds: seeds of the trained control cells.
        minatar_dir: where ``MinAtar/GAME:SETTING`` cells of ``control_trained`` read their data
            (``<dir>/<game>``, made by ``python -m recipes.atari.minatar``: ``control.minatar_command``);
            they train the atari recipe's MinAtar policy at its benchmark's budget (10 000 steps at
            batch 128, 20 greedy evaluation episodes), not ``control_steps`` (refused where every
            trained control cell is a MinAtar one, as ``minatar_dir`` is where none is).
    """

    cells: list[str] = field(default_factory=lambda: list(FULL_CELLS))
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    steps: int = 1500
    batch_size: int = 64
    lr: float = 1e-3
    hidden: int = 256
    default: str = "auto"
    paper: str = "paper@steps=300@hidden_sizes=256x256"
    paper_input: str = "classifier"
    clip_max: float = 10.0
    delta: float = 0.5
    control: list[str] = field(default_factory=lambda: list(FULL_CONTROL))
    control_estimators: list[str] = field(default_factory=lambda: ["auto", "paper", "crossfit", "conditional", "mixture"])
    control_seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    control_trained: list[str] = field(default_factory=lambda: ["Hopper-v5:worse", "Walker2d-v5:worse",
                                                                "MinAtar/breakout:full_replay",
                                                                "MinAtar/breakout:noisy_expert"])
    control_methods: list[str] = field(default_factory=lambda: list(CONTROL_METHODS))
    control_steps: int = 6000
    control_trained_seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    minatar_dir: str = control_data.MINATAR_DIR


#: ``--quick``: what runs in <= 15 minutes on a 2-core CPU (fields the command line sets win).
QUICK = {"cells": ["instance@100", "concentrated:0.6@100"], "seeds": [0, 1],
         "methods": ["bc", "nbcu", "iswbc", "iswbc_labels", "iswbc_defensive", "oracle"],
         "control": ["Hopper-v5:noisy_expert", "Hopper-v5:worse"], "control_estimators": ["auto", "paper", "crossfit"],
         "control_seeds": [0], "control_trained": []}  # fmt: skip


@dataclass
class Mode:
    """Which suite, and whether to run it.

    Attributes:
        quick: run :data:`QUICK` (the fields given on the command line still win).
        report_only: train nothing: rebuild ``results.csv``, ``results.md`` and ``paired.png`` from
            ``<out>/runs/*.json`` (every run file there, whatever the cells flags say).
    """

    quick: bool = False
    report_only: bool = False


# ---------------------------------------------------------------------------- the library, in two calls
def _callback(trusted: dict, union: Any, method: str, cfg: Config, seed: int) -> Any:
    """The training-time weighting: ``DiscriminatorCallback`` with the default estimator fitted before
    training, or the paper's (on the classifier's features, refitted every 10 epochs, or on pixels, once)."""
    post = WeightPostprocess(clip_max=cfg.clip_max, delta=cfg.delta)
    if method == "iswbc" or method in CANDIDATE_ESTIMATORS:
        est = cfg.default if method == "iswbc" else CANDIDATE_ESTIMATORS[method]
        return DiscriminatorCallback(trusted, union, est, target_embedding="onehot", postprocess=post, seed=seed)
    features = cfg.paper_input == "classifier"
    est = make_estimator(cfg.paper, optimizer_kwargs={"lr": 1e-3, "weight_decay": 1e-4}) if features else cfg.paper
    return DiscriminatorCallback(trusted, union, est, target_embedding="onehot", postprocess=post, seed=seed,
                                 shared_backbone=features, schedule="refresh" if features else "pretrain",
                                 refresh_every_n_epochs=10 if features else None)  # fmt: skip


def _one_step_episodes(d: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A classification set as DemoDICE's trajectories: every row its own episode, so it starts one
    (``is_init``) and ends it (``done``; the next state is never read at ``done = 1``)."""
    ones = torch.ones(len(d["action"]))
    return {**d, "next_obs": d["obs"], "done": ones, "is_init": ones.bool()}


def _baseline(trusted: dict, union: Any, method: str, seed: int) -> Any:
    """DemoDICE or DWBC on the digits cells, as published but for DemoDICE's one-step episodes (``γ = 0``)."""
    options = {"demodice": {"rule": DemoDICE(gamma=0.0)}} if method == "demodice" else {}
    return make_weighting(method, trusted, union, target_embedding="onehot", seed=seed, **options)


def _fit_weights(trusted: dict, supp: dict, estimator: str, is_corrupted: torch.Tensor, seed: int) -> torch.Tensor:
    """Weight-only: ``fit_weights``' union weights (trusted first), raw ratios (no clip, no δ)."""
    return fit_weights(trusted, supp, estimator, target_embedding="identity", is_corrupted=is_corrupted, seed=seed).weights


# ---------------------------------------------------------------------------- runs
def run_trained(cell: str, method: str, seed: int, cfg: Config) -> dict[str, Any]:
    """One (digits cell, method, seed): test accuracy and, for ISW-BC, its weights' quality."""
    d = corruptions.make(cell, seed)
    callbacks: list[L.Callback] = []
    if method == "bc":
        train = TensorDictDataset(d.trusted)
    elif method == "oracle":
        clean = ~d.is_corrupted
        train = TensorDictDataset({k: torch.cat([d.trusted[k], d.supplementary[k][clean]]) for k in d.trusted})
    elif method in METHODS:  # the others train on the union
        trusted, supp = d.trusted, d.supplementary
        if method == "demodice":
            trusted, supp = _one_step_episodes(trusted), _one_step_episodes(supp)
        train = make_union(trusted, supp, is_corrupted=d.is_corrupted)
        if method in ("demodice", "dwbc"):
            callbacks.append(_baseline(trusted, train, method, seed))
        elif method != "nbcu":
            callbacks.append(_callback(trusted, train, method, cfg, seed))
    else:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    L.seed_everything(seed, verbose=False)
    model = Classifier(cfg.hidden, cfg.lr)
    trainer = L.Trainer(max_steps=cfg.steps, max_epochs=-1, accelerator="cpu", devices=1, logger=False,
                        enable_checkpointing=False, enable_model_summary=False, enable_progress_bar=False,
                        callbacks=callbacks)  # fmt: skip
    loader = DataLoader(train, batch_size=cfg.batch_size, shuffle=True, collate_fn=batch_collate,
                        generator=torch.Generator().manual_seed(seed))  # fmt: skip
    start = time.time()
    trainer.fit(model, loader)
    with torch.no_grad():
        right = (model.net(d.test["obs"]).argmax(1) == d.test["action"]).double()
    w_test = d.test.get("weight", torch.ones(len(right))).double()  # covariate shift: accuracy under d_E
    row: dict[str, Any] = {"suite": "trained", "cell": cell, "method": method, "seed": seed,
                           "accuracy": float((w_test * right).sum() / w_test.sum()), "noise_rate": d.noise_rate,
                           "wall_s": round(time.time() - start, 2)}  # fmt: skip
    if callbacks and callbacks[0].weights is not None:  # DWBC keeps no weight per row
        w = callbacks[0].weights
        is_trusted = torch.arange(len(w)) < len(d.trusted["action"])
        row |= report.weight_quality(w, is_trusted, d.is_corrupted, d.true_ratio)
    if callbacks and isinstance(callbacks[0], DiscriminatorCallback):
        diag = callbacks[0].estimator.diagnostics
        row["selection"] = {k.removeprefix("disc/"): v for k, v in diag.items()
                            if k.startswith(("disc/select", "disc/labels/input_shift", "disc/input_shift"))}  # fmt: skip
    return row


def run_control(cell: str, method: str, seed: int, cfg: Config) -> dict[str, Any]:
    """One (control cell, method, seed) trained by the MuJoCo recipe (a MinAtar cell: the atari
    recipe): the normalised return and, for the weighting methods, their weights' quality."""
    from recipes.mujoco.train import Config as MujocoConfig
    from recipes.mujoco.train import run

    if control_data.is_minatar(cell):
        return run_minatar(cell, method, seed, cfg)

    d = control_data.load(cell, seed)
    env = control_data.parse(cell)[0]
    mcfg = MujocoConfig(env=env, method=method, seed=seed, steps=cfg.control_steps, eval_every=1500,
                        estimator=cfg.default if method == "iswbc" else "")  # fmt: skip
    res = run(mcfg, data=d.offline)
    row: dict[str, Any] = {"suite": "control", "cell": cell, "method": method, "seed": seed,
                           "score": float(res["normalized_score"]), "return": float(res["return"]),
                           "noise_rate": float(d.is_corrupted.float().mean()),
                           "wall_s": round(float(res["wall_s"]), 2)}  # fmt: skip
    if "weights" in res:
        w = res["weights"]
        n_e, n_c = len(w["expert"]), len(w["clean"])
        flat = torch.tensor([*w["expert"], *w["clean"], *w["corrupted"]])
        is_trusted = torch.arange(len(flat)) < n_e
        row |= report.weight_quality(flat, is_trusted, torch.arange(len(flat) - n_e) >= n_c)
    return row


def run_minatar(cell: str, method: str, seed: int, cfg: Config) -> dict[str, Any]:
    """One (MinAtar cell, method, seed) trained by the atari recipe: the score normalised by the
    random policy's (0%) and the trusted checkpoint's greedy score (100%), from the data's
    ``scores.json``, and the weights' quality where the callback keeps weights."""
    from recipes.atari.benchmark import reference_scores
    from recipes.atari.train import run

    acfg = control_data.minatar_config(cell, method, seed, cfg.default, cfg.minatar_dir)
    low, high = reference_scores(str(Path(acfg.data_dir).parent), acfg.game, acfg.expert_ckpt)
    if low is None or high is None or high <= low:  # checked before training, not after it
        raise ValueError(f"{acfg.data_dir}/scores.json should hold the random policy's score and checkpoint "
                         f"{acfg.expert_ckpt}'s, the latter above the former; got {low} and {high}")  # fmt: skip
    res = run(acfg)
    # Every checkpoint holds the same number of transitions (one slice of the DQN's frames each).
    share = 1 / len(acfg.supplementary_ckpts) if acfg.setting == "noisy_expert" else 0.0
    row: dict[str, Any] = {"suite": "control", "cell": cell, "method": method, "seed": seed,
                           "score": (res["score"] - low) / (high - low), "return": res["score"], "noise_rate": share,
                           "wall_s": res["train_s"], "union_size": res["union_size"]}  # fmt: skip
    if acfg.setting == "noisy_expert":
        row["corrupted_share"] = share
    names = {"ess": "weights/ess", "mean_w_trusted": "weights/mean_expert", "mean_w_supplementary":
             "weights/mean_supplementary", "mean_w_clean": "weights/mean_clean", "mean_w_corrupted":
             "weights/mean_corrupted", "mass_corrupted": "weights/mass_corrupted",
             "auc_clean_vs_corrupted": "weights/auc_clean_vs_corrupted"}  # fmt: skip
    row |= {k: float(res[v]) for k, v in names.items() if v in res}
    return row


def run_weights(cell: str, estimator: str, seed: int) -> dict[str, Any]:
    """One (control cell, estimator, seed): the quality of ``fit_weights``' weights, and the fit's seconds."""
    d = control_data.load(cell, seed)
    start = time.time()
    w = _fit_weights(d.trusted, d.supplementary, estimator, d.is_corrupted, seed)
    wall = round(time.time() - start, 2)
    is_trusted = torch.arange(len(w)) < len(d.trusted["action"])
    return {"suite": "weights", "cell": cell, "estimator": estimator, "seed": seed, "wall_s": wall,
            "worse_return": d.worse_return, "worse_sigma": d.worse_sigma, "expert_return": d.expert_return,
            **report.weight_quality(w, is_trusted, d.is_corrupted)}  # fmt: skip


def _run(kind: str, *args: Any) -> dict[str, Any]:
    """The grid's one run function (module level, so ``--jobs`` can spawn it)."""
    torch.set_num_threads(1)
    return {"trained": run_trained, "control": run_control, "weights": run_weights}[kind](*args)


def slug(text: str) -> str:
    """A file-name-safe form of a cell or estimator spec: ``instance@100`` -> ``instance_100``."""
    return re.sub(r"[^A-Za-z0-9.]+", "_", text)


def _minatar_steps() -> int:
    """The atari recipe's MinAtar budget, which the MinAtar cells train at."""
    from recipes.atari.benchmark import MINATAR

    return int(MINATAR["steps"])


def grid(cfg: Config, out: Path) -> list[Cell]:
    """Every run of ``cfg`` as a grid cell, with the settings its result depends on."""
    learner = {k: v for k, v in asdict(cfg).items() if k in ("steps", "batch_size", "lr", "hidden")}
    cells = []
    for c in cfg.cells:
        for seed in cfg.seeds:
            for m in cfg.methods:
                est = {"iswbc": {"estimator": cfg.default}, **{k: {"estimator": v} for k, v in CANDIDATE_ESTIMATORS.items()},
                       "iswbc_paper": {"estimator": cfg.paper, "paper_input": cfg.paper_input}}.get(m, {})  # fmt: skip
                post = {"clip_max": cfg.clip_max, "delta": cfg.delta} if est else {}
                cells.append(Cell(f"{slug(c)}-{m}-s{seed}", f"{c} {m} seed {seed}", ("trained", c, m, seed, cfg),
                                  {"cell": c, "method": m, "seed": seed, **learner, **est, **post},
                                  _COST.get(m, 1.0)))  # fmt: skip
    for c in cfg.control_trained:
        minatar = control_data.is_minatar(c)
        steps = _minatar_steps() if minatar else cfg.control_steps
        for seed in cfg.control_trained_seeds:
            for m in cfg.control_methods:
                if minatar and m == "oracle" and control_data.parse(c)[1] != "noisy_expert":
                    continue  # nothing corrupted to leave out
                est = {"estimator": cfg.default} if m == "iswbc" else {}
                if minatar:
                    est["iswbc_l2"] = control_data.MINATAR_POLICY_L2  # what control.minatar_config trains with
                cells.append(Cell(f"c_{slug(c)}-{m}-s{seed}", f"{c} {m} seed {seed}", ("control", c, m, seed, cfg),
                                  {"cell": c, "method": m, "seed": seed, "steps": steps, **est},
                                  20.0 * _COST.get(m, 1.0)))  # fmt: skip
    for c in cfg.control:
        for seed in cfg.control_seeds:
            for e in cfg.control_estimators:
                cells.append(Cell(f"w_{slug(c)}-{slug(e)}-s{seed}", f"{c} weights {e} seed {seed}",
                                  ("weights", c, e, seed), {"cell": c, "estimator": e, "seed": seed}, 2.0))  # fmt: skip
    return cells


# ---------------------------------------------------------------------------- table
def write_report(rows: list[dict[str, Any]], out: Path, header: str) -> str:
    """``results.csv``, ``results.md`` and ``paired.png`` in ``out`` from the rows; returns the Markdown."""
    trained = [r for r in rows if r.get("suite") == "trained"]
    control = [r for r in rows if r.get("suite") == "control"]
    weights = [r for r in rows if r.get("suite") == "weights"]
    cells = list(dict.fromkeys(r["cell"] for r in trained))
    control_cells = list(dict.fromkeys(r["cell"] for r in control))
    methods = [m for m in METHODS if any(r["method"] == m for r in trained)]
    pairs = report.paired_rows(trained + control, cells + control_cells)
    paired_md, reading = report.paired_table(pairs)
    parts = [header]
    if trained:
        parts += ["## Trained cells: test accuracy (%), mean ± SE over seeds (bold: the best non-oracle method)",
                  report.wide_table(trained, cells, methods),
                  "## Trained cells: the ISW-BC methods' weights beside",
                  report.method_table(trained, cells, methods)]  # fmt: skip
    if control:
        c_methods = [m for m in CONTROL_METHODS if any(r["method"] == m for r in control)]
        parts += ["## Trained control cells (MuJoCo, MinAtar): normalised return (%), mean ± SE over seeds (bold: the best "
                  "non-oracle method)", report.wide_table(control, control_cells, c_methods),
                  "## Trained control cells: the weighting methods' weights beside",
                  report.method_table(control, control_cells, c_methods, "normalised return (%)",
                                      report.WEIGHT_COLUMNS[:6])]  # fmt: skip
    if pairs:
        parts += ["## The default (`iswbc`) paired with the others (same seeds; points of accuracy or normalised "
                  "return, ± SE, `*` beyond 2 SE)", paired_md, "\n".join(f"- {line}" for line in reading)]  # fmt: skip
    sel_md, sel_reading = report.selection_table(trained, cells)
    if sel_reading:
        parts += ["## The default's held-out selection (digits cells): its pick against the candidates' test scores",
                  sel_md, "\n".join(f"- {line}" for line in sel_reading)]  # fmt: skip
    if weights:
        controls = list(dict.fromkeys(r["cell"] for r in weights))
        estimators = list(dict.fromkeys(r["estimator"] for r in weights))
        parts += ["## Weight-only cells (MuJoCo): the weights' quality, mean ± SE over seeds",
                  report.control_table(weights, controls, estimators)]  # fmt: skip
    md = "\n\n".join(parts)
    write_csv(out / "results.csv", rows)
    write_markdown(out / "results.md", md)
    report.plot(pairs, out / "paired.png")
    return md


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    cli = CLI(__doc__)
    cli.add(Config, presets=True)
    cli.add(Mode)
    cli.add(GridOptions, skip=("logger",), defaults={"out": "runs/robustness"})
    args = cli.parse(argv)
    mode, opts = args.make(Mode), args.make(GridOptions)
    given = args.given(Config)
    cfg = replace(Config(), **{**(QUICK if mode.quick else {}), **given})
    unread = sorted({"control_methods", "control_steps", "control_trained_seeds"} & set(given))
    if unread and not cfg.control_trained:
        flags = ", ".join("--" + k.replace("_", "-") for k in unread)
        cli.error(f"{flags} configure the trained control cells, and there are none (--control-trained is empty"
                  f"{' under --quick' if mode.quick else ''}): add --control-trained ENV:SETTING or drop them")  # fmt: skip
    minatar = [c for c in cfg.control_trained if control_data.is_minatar(c)]
    if "minatar_dir" in given and not minatar:
        cli.error("--minatar-dir is read by the MinAtar/GAME:SETTING cells of --control-trained, and there are none: "
                  "add one or drop it")  # fmt: skip
    if "control_steps" in given and cfg.control_trained and len(minatar) == len(cfg.control_trained):
        cli.error("--control-steps is the MuJoCo cells' budget, and every --control-trained cell is a MinAtar one "
                  "(they train at the atari recipe's MinAtar budget): drop it or add a MuJoCo cell")  # fmt: skip
    if cfg.paper_input not in ("classifier", "pixels"):
        cli.error(f"--paper-input should be 'classifier' or 'pixels', got {cfg.paper_input!r}")
    for m in cfg.methods:
        if m not in METHODS:
            cli.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    try:
        for c in cfg.cells:
            corruptions.parse(c)
        for c in [*cfg.control, *cfg.control_trained]:
            control_data.parse(c)
        for c in cfg.control:
            if control_data.is_minatar(c):
                raise ValueError(f"{c} is a trained cell (its weights come from the policy's own training): "
                                 "pass it in --control-trained, not --control")  # fmt: skip
        for m in cfg.control_methods:
            check_method(m, CONTROL_METHODS)
    except ValueError as err:
        cli.error(str(err))
    out = Path(opts.out)
    torch.set_num_threads(1)
    if mode.report_only:
        rows = load_runs(out)
        if not rows:
            cli.error(f"--report-only reads {out}/runs/*.json and found none: run the suite with --out {out} first")
    else:
        cli.save(out / "config.yaml", args, cfg)
        with quiet_lightning(opts.verbose):
            rows, _ = run_grid(grid(cfg, out), _run, out, jobs=opts.jobs, progress=opts.progress, verbose=opts.verbose,
                               line=_line)  # fmt: skip
    steps = sorted({int(r["settings"]["steps"]) for r in rows if r.get("suite") == "trained"})
    c_steps = sorted({int(r["settings"]["steps"]) for r in rows if r.get("suite") == "control"})
    order = {c: i for i, c in enumerate([*cfg.cells, *cfg.control_trained, *cfg.control, *CONTROL_METHODS,
                                         *cfg.control_estimators])}  # fmt: skip

    def place(r: dict[str, Any]) -> tuple:  # the grid's order, for run files read back by name too
        return (order.get(r["cell"], len(order)), r["cell"], r["seed"], order.get(r.get("method", r.get("estimator")), 0))

    rows = sorted(({k: v for k, v in r.items() if k != "settings"} for r in rows), key=place)
    header = (f"# Robustness suite\n\nTrained cells: the digits recipe's learner, {', '.join(map(str, steps)) or '–'} "
              f"steps; trained control cells: the MuJoCo recipe's policy (MinAtar: the atari recipe's), "
              f"{', '.join(map(str, c_steps)) or '–'} steps; "
              f"weight-only cells: `fit_weights`, raw ratios. {len(rows)} runs.")  # fmt: skip
    md = write_report(rows, out, header)
    print("\n" + md + f"\n\nwritten: {out / 'results.csv'}, {out / 'results.md'}, {out / 'paired.png'}")
    return rows


def _line(row: dict[str, Any]) -> str:
    if row.get("suite") == "trained":
        return f"accuracy {100 * float(row['accuracy']):.1f}%"
    if row.get("suite") == "control":
        return f"normalised return {100 * float(row['score']):.0f}%"
    return f"ESS {row['ess']:.2f}, mass on corrupted {row['mass_corrupted']:.2f}, AUC {row['auc_clean_vs_corrupted']:.2f}"


if __name__ == "__main__":
    main()
