"""The grid: environments × settings × methods × seeds, one process per run.

::

    python -m recipes.mujoco.benchmark --envs Hopper-v5 --settings noisy_expert \\
        --methods bc,nbcu,iswbc,oracle --seeds 0,1 --steps 50000 --out runs/mujoco --jobs 2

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

import argparse
import csv
import json
import multiprocessing as mp
import os
import sys
from collections import defaultdict
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from recipes.common.progress import GridProgress, quiet_lightning
from recipes.mujoco.data import SETTINGS
from recipes.mujoco.train import METHODS, Config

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
        "iswbc": (3075, 9284, 2624, 2859),
    },
    "expert_random": {
        "nbcu": (4316, -14, 3401, 1189),
        "demodice": (4097, 7401, 3556, 4451),
        "dwbc": (3447, 5307, 3286, 1451),
        "iswbc": (4467, 8697, 3584, 4528),
    },
    "full_replay": {
        "nbcu": (4932, 10566, 3241, 4462),
        "demodice": (5000, 10781, 3394, 4537),
        "dwbc": (2951, 1485, 2567, 1572),
        "iswbc": (4933, 10786, 3434, 4475),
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


def run_path(out: Path, cfg: Config) -> Path:
    return out / "runs" / f"{cfg.env}_{cfg.setting}_{cfg.method}_s{cfg.seed}.json"


def _worker(cfg_dict: dict[str, Any], path: str, verbose: bool = False) -> str:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from recipes.mujoco.train import run

    with quiet_lightning(verbose):
        res = run(Config(**cfg_dict))
    res["config"] = cfg_dict  # what a resumed grid checks its finished runs against
    tmp = Path(path + ".tmp")
    tmp.write_text(json.dumps(res))
    tmp.replace(path)  # atomic: a half-written run never counts as done
    return (
        f"{cfg_dict['env']} {cfg_dict['setting']} {cfg_dict['method']} s{cfg_dict['seed']}: "
        f"return {res['return']:.0f} ({100 * res['normalized_score']:.0f}%), {res['train_steps_per_s']:.0f} steps/s"
    )


def _call(fn, *args) -> tuple[bool, str]:
    """``(True, fn(*args))``, or ``(False, error)``: one broken cell should not lose the grid."""
    try:
        return True, fn(*args)
    except Exception as err:
        return False, f"{type(err).__name__}: {err}"


def load_results(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))]


def write_csv(out: Path, results: list[dict[str, Any]]) -> None:
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in results:
            w.writerow({k: r.get(k, "") for k in COLUMNS})


def table(results: list[dict[str, Any]]) -> str:
    """Markdown: normalised score (%) mean ± std over seeds, one row per method per cell."""
    cells: dict[tuple, list[dict]] = defaultdict(list)
    for r in results:
        cells[(r["env"], r["setting"], r["steps"], r["method"])].append(r)
    lines = [
        "| env | setting | steps | method | seeds | return | normalised (%) | paper: return (norm.) | steps/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    order = {m: i for i, m in enumerate(METHODS)}
    for (env, setting, steps, method), rs in sorted(cells.items(), key=lambda kv: (*kv[0][:3], order[kv[0][3]])):
        ret = np.array([r["return"] for r in rs])
        ns = 100 * np.array([r["normalized_score"] for r in rs])
        sps = np.mean([r["train_steps_per_s"] for r in rs])
        lines.append(
            f"| {env} | {setting} | {steps} | {method} | {len(rs)} | {ret.mean():.0f} ± {ret.std():.0f} | "
            f"{ns.mean():.1f} ± {ns.std():.1f} | {paper_cell(env, setting, method)} | {sps:.0f} |"
        )
    return "\n".join(lines) + "\n"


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
                ns = 100 * np.array([r["normalized_score"] for r in rs])
                ret = np.mean([r["return"] for r in rs])
                out.append(f"{ns.mean():.0f} ± {ns.std():.0f}% ({ret:.0f}, n={len(rs)})")
            else:
                out.append("–")
            paper = paper_score(e, setting, method)
            out.append(f"{paper[1]:.0f}%" if paper else "–")
        lines.append(f"| {setting} | {steps} | {method} | " + " | ".join(out) + " |")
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


def report(out: Path) -> str:
    results = load_results(out)
    write_csv(out, results)
    md = table(results)
    if results:
        md += "\nIn the paper's layout (normalised with our expert and random returns; the paper's with its own):\n\n"
        md += paper_layout(results)
    (out / "results.md").write_text(md)
    if results:
        plots(out, results)
    return md


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="Hopper-v5")
    p.add_argument("--settings", default="noisy_expert")
    p.add_argument("--methods", default="bc,nbcu,iswbc,oracle,demodice,dwbc")
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--final-evals", type=int, default=3)
    p.add_argument("--subsample", type=int, default=20)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gp-coef", type=float, default=1.0, help="ISW-BC gradient penalty (code: 1, paper: 8)")
    p.add_argument("--expert-dir", default=Config.expert_dir)
    p.add_argument("--replay-source", default="", help="full_replay's data (default: the SAC expert's replay file)")
    p.add_argument("--max-replay", type=int, default=Config.max_replay, help="full_replay keeps this many transitions")
    p.add_argument("--estimator", default="", help="iswbc_xfit's estimator with options, e.g. "
                   "conditional@marginal_power=0.5 (default: the callback's own)")
    p.add_argument("--verbose", action="store_true", help="Lightning's own output for every run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar over the runs (one line per finished run)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time, one process each (1: in this process)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    for m in args.methods.split(","):
        if m not in METHODS:
            p.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    for st in args.settings.split(","):
        if st not in SETTINGS:
            p.error(f"unknown setting {st!r}; choose from {', '.join(SETTINGS)}")
    if args.estimator:
        from lightning_iswbc.estimators import make_estimator

        try:
            make_estimator(args.estimator)
        except (TypeError, ValueError) as err:
            p.error(f"--estimator {args.estimator!r}: {err}")
    (args.out / "runs").mkdir(parents=True, exist_ok=True)
    # Datasets live with the results unless the user points Minari elsewhere.
    os.environ.setdefault("MINARI_DATASETS_PATH", str((args.out / "minari").absolute()))
    base = Config(
        steps=args.steps,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        final_evals=args.final_evals,
        subsample=args.subsample,
        lr=args.lr,
        gp_coef=args.gp_coef,
        expert_dir=args.expert_dir,
        replay_source=args.replay_source,
        max_replay=args.max_replay,
        estimator=args.estimator,
    )
    todo = []
    for env in args.envs.split(","):
        for setting in args.settings.split(","):
            # Seed-major: a grid stopped half-way has every method on the first seeds.
            for seed in (int(s) for s in args.seeds.split(",")):
                for method in args.methods.split(","):
                    if (setting, method) in NOT_APPLICABLE:
                        continue
                    cfg = replace(base, env=env, setting=setting, method=method, seed=seed)
                    path = run_path(args.out, cfg)
                    if not path.exists():
                        todo.append(cfg)
                        continue
                    done = json.loads(path.read_text()).get("config", {})
                    diff = [k for k, v in asdict(cfg).items() if k in done and k != "threads" and done[k] != v]
                    if diff:
                        p.error(f"{path} was run with other settings ({', '.join(f'{k}={done[k]!r}' for k in diff)}); "
                                "use another --out for these arguments")  # fmt: skip
    print(f"{len(todo)} runs to do ({args.jobs} at a time)", flush=True)
    if todo:
        from recipes.mujoco.experts import ensure_minari

        with quiet_lightning(args.verbose):
            for env in args.envs.split(","):  # once, before the workers race for it
                ensure_minari(env, expert_dir=args.expert_dir)
        failed = 0

        def cell(c: Config) -> str:
            return f"{c.env} {c.setting} {c.method} s{c.seed}"

        with GridProgress([cell(c) for c in todo], enabled=not args.no_progress) as bar:

            def show(c: Config, ok: bool, msg: str) -> None:
                nonlocal failed
                failed += not ok
                bar.write(msg if ok else f"{cell(c)}: FAILED {msg}")

            if args.jobs == 1:  # sequential: no worker processes to start (each costs an import of torch)
                for c in todo:
                    with bar.run(cell(c)):
                        show(c, *_call(_worker, asdict(c), str(run_path(args.out, c)), args.verbose))
            else:
                ctx = mp.get_context("spawn")
                with ctx.Pool(args.jobs, maxtasksperchild=1) as pool:
                    jobs = [pool.apply_async(_worker, (asdict(c), str(run_path(args.out, c)), args.verbose)) for c in todo]
                    for c, j in zip(todo, jobs):
                        with bar.run(cell(c)):  # runs finish in about this order
                            show(c, *_call(j.get))
    print(report(args.out))
    if todo and failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
