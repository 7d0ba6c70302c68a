"""The grid: environments × settings × methods × seeds, one process per run.

::

    python -m recipes.mujoco.benchmark --envs Hopper-v5 --settings noisy_expert \\
        --methods bc,nbcu,iswbc,iswbc_paper,oracle --seeds 0,1 --steps 50000 --out runs/mujoco --jobs 2

Writes into ``--out``: ``runs/<env>_<setting>_<method>_s<seed>.json`` (one per finished
run, written atomically by the run's own process), ``results.csv`` (one row per run),
``results.md`` (mean ± std per cell), ``curves.png`` (learning curves) and
``weights.png`` (weight histograms: expert / clean supplementary / corrupted
supplementary). Resumable: a run whose JSON exists is skipped, so a killed grid
continues where it stopped and several grids may share one ``--out`` (a finished run
made with other arguments, e.g. ``--steps``, stops the grid with an error instead).
``full_replay`` and ``expert`` have no oracle cell: no corruption is known there.
"""

from __future__ import annotations

import os
import sys
from collections import defaultdict
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from recipes.common.cli import CLI, GridOptions
from recipes.common.grid import Cell, pending, run_grid
from recipes.common.loggers import describe
from recipes.common.progress import quiet_lightning
from recipes.common.results import (
    Stat,
    count,
    mean_std,
    paired_report,
    paper_column,
    summary,
    write_csv,
    write_markdown,
)
from recipes.mujoco.data import SETTINGS
from recipes.mujoco.experts import ensure_minari
from recipes.mujoco.train import METHODS, OWN, Config, anchors, load_own, resolve, run, run_name

COLUMNS = [
    "env",
    "setting",
    "method",
    "seed",
    "steps",
    "return",
    "normalized_score",
    "wall_s",
    "train_steps_per_s",
    "n_expert",
    "n_supplementary",
    "weights_ess",
    "weights_mean_clean",
    "weights_mean_corrupted",
    "weights_auc_clean_vs_corrupted",
    "eval_action_sq",
    "eval_length",
]

#: The paper's raw returns (Table 2: noisy expert; Table 5: expert & random; BC is the
#: same run in both) and its random/expert anchors, to print beside ours.
PAPER_ANCHORS = {"Ant-v5": (-326, 5229), "HalfCheetah-v5": (-280, 11115), "Hopper-v5": (-20, 3589), "Walker2d-v5": (2, 5082)}
_BC = {"Ant-v5": 1759, "HalfCheetah-v5": 931, "Hopper-v5": 2468, "Walker2d-v5": 1738}
PAPER = {
    "noisy_expert": {
        "nbcu": (3259, 5561, 558, 518),
        "demodice": (2523, 6020, 1990, 1685),
        "dwbc": (3270, 5688, 3317, 1985),
        "iswbc_paper": (3075, 9284, 2624, 2859),
    },
    "expert_random": {
        "nbcu": (4316, -14, 3401, 1189),
        "demodice": (4097, 7401, 3556, 4451),
        "dwbc": (3447, 5307, 3286, 1451),
        "iswbc_paper": (4467, 8697, 3584, 4528),
    },
    "full_replay": {
        "nbcu": (4932, 10566, 3241, 4462),
        "demodice": (5000, 10781, 3394, 4537),
        "dwbc": (2951, 1485, 2567, 1572),
        "iswbc_paper": (4933, 10786, 3434, 4475),
    },
}
#: (setting, method) cells that do not exist: the oracle needs known corruption to leave
#: out, and full replay and expert data have none.
NOT_APPLICABLE = {("full_replay", "oracle"), ("expert", "oracle")}


def paper_score(env: str, setting: str, method: str) -> tuple[int, float] | None:
    """The paper's ``(return, normalised %)``, or None where it has no such cell."""
    envs = ("Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5")
    if env not in envs or setting not in PAPER:
        return None
    ret = _BC[env] if method == "bc" else PAPER[setting].get(method, (None,) * 4)[envs.index(env)]
    if ret is None:
        return None
    lo, hi = PAPER_ANCHORS[env]
    return ret, 100 * (ret - lo) / (hi - lo)


def paper_cell(env: str, setting: str, method: str) -> str:
    """``return (normalised %)`` from the paper, or '' where it has no such cell."""
    score = paper_score(env, setting, method)
    return f"{score[0]} ({score[1]:.0f}%)" if score else ""


def table(results: list[dict[str, Any]]) -> str:
    """Markdown: normalised score (%) mean ± std over seeds, one row per method per cell."""
    order = {m: i for i, m in enumerate(METHODS)}
    ours = [count(), Stat("return", "return", digits=0), Stat("normalised (%)", "normalized_score", scale=100)]
    theirs = paper_column("paper: return (norm.)", lambda env, setting, steps, method: paper_cell(env, setting, method))
    columns = [*ours, theirs, Stat("steps/s", "train_steps_per_s", mean=".0f")]
    return summary(results, by=("env", "setting", "steps", "method"), columns=columns,
                   order=lambda k: (*k[:3], order[k[3]])) + "\n"


def paper_layout(results: list[dict[str, Any]]) -> str:
    """Markdown in the paper's layout: one row per (setting, steps, method), one column per
    environment, each cell ``ours: normalised % ± std (mean return) | paper: normalised %``."""
    cells: dict[tuple, list[dict]] = defaultdict(list)
    for r in results:
        cells[(r["setting"], r["steps"], r["method"], r["env"])].append(r)
    envs = sorted({r["env"] for r in results})
    rows = sorted({k[:3] for k in cells}, key=lambda k: (k[0], k[1], METHODS.index(k[2])))
    head = " | ".join(f"{e} (ours) | {e} (paper)" for e in envs)
    lines = [f"| setting | steps | method | {head} |", "|---|---|---|" + "---|---|" * len(envs)]
    for setting, steps, method in rows:
        out = []
        for e in envs:
            rs = cells.get((setting, steps, method, e), [])
            if rs:
                ret = np.mean([r["return"] for r in rs])
                out.append(f"{mean_std([r['normalized_score'] for r in rs], digits=0, scale=100)}% ({ret:.0f}, n={len(rs)})")
            else:
                out.append("–")
            paper = paper_score(e, setting, method)
            out.append(f"{paper[1]:.0f}%" if paper else "–")
        lines.append(f"| {setting} | {steps} | {method} | " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


def paired_section(results: list[dict[str, Any]]) -> str:
    """Markdown: the methods of every cell paired over the seeds (returns): each one's mean difference to the
    cell's best method and to the oracle, ± standard error, then every pair more than 2 standard errors apart."""
    rep = paired_report(results, by=("env", "setting", "steps"), arm="method", value="return", order=METHODS,
                        reference="oracle", digits=0)  # fmt: skip
    lines = ["Paired over seeds (returns; each method's mean difference to its cell's best and to the oracle "
             "± its standard error, `*`: more than 2 standard errors):", "", rep.table, "",
             "Pairs more than 2 standard errors apart: " + (str(len(rep.apart)) if rep.apart else "none"),
             *(f"- {a}" for a in rep.apart)]  # fmt: skip
    return "\n".join(lines) + "\n"


def plots(out: Path, results: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in results:
        groups[(r["env"], r["setting"])].append(r)
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 3.5), squeeze=False)
    for ax, ((env, setting), rs) in zip(axes[0], sorted(groups.items())):
        by_method: dict[str, list] = defaultdict(list)
        for r in rs:
            by_method[r["method"]].append(np.array(r["curve"], dtype=float))
        for m, curves in sorted(by_method.items()):
            n = min(len(c) for c in curves)
            c = np.stack([c[:n] for c in curves])
            mean, std = c[:, :, 1].mean(0), c[:, :, 1].std(0)
            ax.plot(c[0, :, 0], mean, label=m)
            ax.fill_between(c[0, :, 0], mean - std, mean + std, alpha=0.2)
        ax.set(title=f"{env} {setting}", xlabel="training steps", ylabel="return")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=100)
    plt.close(fig)
    # One panel per (env, setting): ISW-BC's lowest seed (another weighting method where
    # ISW-BC did not run).
    first: dict[tuple, dict] = {}
    for r in sorted(results, key=lambda r: (not r["method"].startswith("iswbc"), r["method"], r["seed"])):
        if "weights" in r:
            first.setdefault((r["env"], r["setting"]), r)
    weighted = [first[k] for k in sorted(first)]
    if not weighted:
        return
    fig, axes = plt.subplots(1, len(weighted), figsize=(4 * len(weighted), 3), squeeze=False)
    for ax, r in zip(axes[0], weighted):
        for part in ("expert", "clean", "corrupted"):
            w = np.asarray(r["weights"][part])
            if len(w):
                ax.hist(np.log10(np.maximum(w, 1e-6)), bins=40, alpha=0.5, density=True, label=part)
        ax.set(title=f"{r['env']} {r['setting']}\n{r['method']} s{r['seed']}", xlabel="log10 weight")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "weights.png", dpi=100)
    plt.close(fig)


def report(out: Path, results: list[dict[str, Any]]) -> str:
    """``results.csv``, ``results.md`` (both layouts) and the plots of ``results``; returns the Markdown."""
    write_csv(out / "results.csv", results, COLUMNS)
    md = table(results)
    if results:
        md += "\nIn the paper's layout (normalised with our expert and random returns; the paper's with its own):\n\n"
        md += paper_layout(results)
        md += "\n" + paired_section(results)
    write_markdown(out / "results.md", md)
    if results:
        plots(out, results)
    return md


def main(argv: list[str] | None = None) -> None:
    cli = CLI(__doc__)
    cli.add(Config, skip=("extra",), axes={"env": "envs", "setting": "settings", "method": "methods", "seed": "seeds"},
            defaults={"methods": METHODS, "seeds": (0, 1, 2, 3, 4)})
    cli.add(GridOptions, defaults={"out": "runs/mujoco"})
    args = cli.parse(argv)
    base, opts = args.make(Config), args.make(GridOptions)
    for m in args.axis("methods"):
        if m not in METHODS:
            cli.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    for st in args.axis("settings"):
        if st not in (*SETTINGS, OWN, ""):
            cli.error(f"unknown setting {st!r}; choose from {', '.join((*SETTINGS, OWN))}")
    if base.estimator:
        from lightning_iswbc.estimators import make_estimator

        try:
            make_estimator(base.estimator)
        except (TypeError, ValueError) as err:
            cli.error(f"--estimator {base.estimator!r}: {err}")
    out = Path(opts.out)
    cli.save(out / "config.yaml", args)
    # Datasets live with the results unless the user points Minari elsewhere.
    os.environ.setdefault("MINARI_DATASETS_PATH", str((out / "minari").absolute()))
    cells, skipped = [], set()
    for env in args.axis("envs"):
        for setting in args.axis("settings"):
            try:  # your own files: checked (and the random return measured) once, before any run
                first = resolve(replace(base, env=env, setting=setting))
                if first.setting == OWN:
                    expert_return, random_return = anchors(first, load_own(first))
                    first = replace(first, expert_return=expert_return, random_return=random_return)
            except (ValueError, FileNotFoundError, KeyError) as err:
                cli.error(str(err))
            # Seed-major: a grid stopped half-way has every method on the first seeds.
            for seed in args.axis("seeds"):
                for method in args.axis("methods"):
                    why = ""
                    if (first.setting, method) in NOT_APPLICABLE:
                        why = "no corruption is known there"
                    elif method == "oracle" and first.setting == OWN and not first.corrupted_mask:
                        why = "the oracle needs to know the corrupted transitions: --corrupted-mask FILE"
                    if why:
                        skipped.add(f"skipped: {method} on {env} {first.setting} ({why})")
                        continue
                    c = replace(first, method=method, seed=seed)
                    settings = {k: v for k, v in asdict(c).items() if k != "threads"}
                    cells.append(Cell(run_name(c), f"{env} {c.setting} {method} s{seed}",
                                      (c, False, opts.logger, str(out / "logs")), settings))  # fmt: skip
    for note in sorted(skipped):
        print(note)
    todo = pending(cells, out)
    if todo:
        with quiet_lightning(opts.verbose):
            for env in sorted({c.args[0].env for c in todo if c.args[0].setting != OWN}):  # once, before the workers race
                ensure_minari(env, expert_dir=base.expert_dir)
    results, failed = run_grid(cells, run, out, jobs=opts.jobs, progress=opts.progress, verbose=opts.verbose, line=_line)
    print(report(out, results))
    logs = describe(opts.logger, out / "logs")
    if logs:
        print(logs)
    if failed:
        sys.exit(1)


def _line(res: dict[str, Any]) -> str:
    return f"return {res['return']:.0f} ({100 * res['normalized_score']:.0f}%), {res['train_steps_per_s']:.0f} steps/s"


if __name__ == "__main__":
    main()
