"""Benchmark command: games × settings × methods × seeds → results.csv, results.md, plots.

Small default (2 CPU cores, well under an hour, on data made by ``recipes.atari.generate``)::

    python -m recipes.atari.benchmark --data runs/atari_data --out runs/atari_bench

Paper scale (a GPU; the DQN Replay checkpoints 45..49 of each game under ``--data``)::

    python -m recipes.atari.benchmark --paper --data /data/dqn_replay --out runs/atari_paper \\
        --games Alien,MsPacman,Phoenix,Qbert,SpaceInvaders --seeds 0,1,2

``--data`` holds one directory per game (``<data>/<game>/$store$_..._ckpt.N.gz`` and, for
normalised scores, ``scores.json`` with the random policy's and the expert's mean scores).
Runs are resumable: a run whose row is already in ``results.csv`` is skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from dataclasses import replace

import numpy as np

from recipes.atari.train import METHODS, Config, run

# MsPacman, bc,nbcu,iswbc, both settings: ≈ 17 min of one core.
SMALL = dict(steps=2000, batch_size=32, first=None, eval_episodes=5, eval_max_steps=2000)
PAPER = dict(steps=200_000, batch_size=256, first=100_000, eval_episodes=10, eval_max_steps=27_000)  # Appendix H.1.2
KEY = ("game", "setting", "method", "seed")
# The paper's Table 3 (raw scores), for the README's side-by-side table.
PAPER_TABLE3 = {
    "Random": {"Alien": -228, "MsPacman": 307, "Phoenix": 761, "Qbert": 164, "SpaceInvaders": 148},
    "Expert": {"Alien": 2443, "MsPacman": 3601, "Phoenix": 4869, "Qbert": 10955, "SpaceInvaders": 1783},
}


def _read_rows(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write_rows(path: str, rows: list[dict]) -> None:
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    with open(path + ".tmp", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(path + ".tmp", path)


def reference_scores(data_dir: str, game: str) -> tuple[float | None, float | None]:
    """(random, expert) mean scores recorded next to the data, or ``None`` when absent."""
    path = os.path.join(data_dir, game, "scores.json")
    if not os.path.exists(path):
        return None, None
    with open(path) as f:
        s = json.load(f)
    return s.get("random", {}).get("mean"), s.get("ckpt49", {}).get("mean")


# Arguments that change a run's result; a resumed grid must have been made with the same.
SCALE_COLUMNS = {"steps": "steps", "batch_size": "batch_size", "first": "first",
                 "eval_max_steps": "eval_max_steps", "eval_episodes": "episodes"}  # fmt: skip


def check_resumable(rows: list[dict], scale: dict, path: str) -> None:
    """Refuse to mix runs of another scale into ``path``: finished rows are skipped on resume, so
    a row made with other ``--steps`` (etc.) would silently stand in the new table."""
    for r in rows:
        for arg, col in SCALE_COLUMNS.items():
            if col not in r:  # rows written before the column existed
                continue
            want = "" if scale[arg] is None else str(scale[arg])
            if r[col] != want:
                raise SystemExit(
                    f"{path} holds {r['game']}/{r['setting']}/{r['method']}/seed {r['seed']} with {col}={r[col]!r}, "
                    f"but this grid asks for {arg}={want!r}: pass the same arguments, or another --out"
                )


def summarise(rows: list[dict], data_dir: str) -> str:
    """Markdown table: mean ± std over seeds of the raw score, and the normalised average."""
    games = sorted({r["game"] for r in rows})
    groups = sorted({(r["setting"], r["method"]) for r in rows}, key=lambda x: (x[0], METHODS.index(x[1])))
    refs = {g: reference_scores(data_dir, g) for g in games}
    lines = [
        "| setting | method | " + " | ".join(games) + " | normalised avg |",
        "|---|---|" + "---|" * (len(games) + 1),
    ]
    for name, idx in (("Random", 0), ("Expert", 1)):
        vals = [refs[g][idx] for g in games]
        lines.append(f"| | {name} | " + " | ".join("—" if v is None else f"{v:.0f}" for v in vals) + f" | {100 * idx}% |")
    for setting, method in groups:
        cells, norms = [], []
        for g in games:
            s = np.array([float(r["score"]) for r in rows if (r["game"], r["setting"], r["method"]) == (g, setting, method)])
            if len(s) == 0:
                cells.append("—")
                continue
            cells.append(f"{s.mean():.0f} ± {s.std():.0f}")
            lo, hi = refs[g]
            if lo is not None and hi is not None and hi != lo:
                norms.append((s.mean() - lo) / (hi - lo))
        avg = f"{100 * np.mean(norms):.0f}%" if norms else "—"
        lines.append(f"| {setting} | {method} | " + " | ".join(cells) + f" | {avg} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], out: str) -> None:
    """One bar chart per (game, setting): mean score per method with the seeds' std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for game, setting in sorted({(r["game"], r["setting"]) for r in rows}):
        sel = [r for r in rows if (r["game"], r["setting"]) == (game, setting)]
        methods = [m for m in METHODS if any(r["method"] == m for r in sel)]
        scores = [[float(r["score"]) for r in sel if r["method"] == m] for m in methods]
        fig, ax = plt.subplots(figsize=(1.2 * len(methods) + 2, 3))
        ax.bar(methods, [np.mean(s) for s in scores], yerr=[np.std(s) for s in scores], capsize=3)
        ax.set_title(f"{game}, {setting}")
        ax.set_ylabel("score")
        fig.tight_layout()
        fig.savefig(os.path.join(out, f"{game}_{setting}.png"), dpi=100)
        plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--games", default="MsPacman")
    p.add_argument("--settings", default="full_replay,noisy_expert")
    p.add_argument("--methods", default="bc,nbcu,iswbc")
    p.add_argument("--seeds", default="0")
    p.add_argument("--data", default="runs/atari_data", help="one replay directory per game")
    p.add_argument("--out", default="runs/atari_bench")
    p.add_argument("--paper", action="store_true", help="paper scale: batch 256, 200k steps, 100k transitions, 10 episodes")
    p.add_argument("--steps", type=int, help="gradient steps per run (overrides the scale)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--first", type=int, help="transitions kept per checkpoint")
    p.add_argument("--eval-episodes", type=int)
    p.add_argument("--eval-max-steps", type=int)
    p.add_argument("--accelerator", default="auto")
    p.add_argument("--num-workers", type=int, default=0, help="loader worker processes (use a few on a GPU)")
    p.add_argument("--progress-bar", action="store_true")
    args = p.parse_args(argv)
    scale = dict(PAPER if args.paper else SMALL)
    for k in ("steps", "batch_size", "first", "eval_episodes", "eval_max_steps"):
        if getattr(args, k) is not None:
            scale[k] = getattr(args, k)
    methods = args.methods.split(",")
    for m in methods:
        if m not in METHODS:
            p.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "results.csv")
    rows = _read_rows(path)
    done = {tuple(str(r[k]) for k in KEY) for r in rows}
    check_resumable(rows, scale, path)
    base = Config(accelerator=args.accelerator, num_workers=args.num_workers, progress_bar=args.progress_bar, **scale)
    for game in args.games.split(","):
        for setting in args.settings.split(","):
            for method in methods:
                for seed in (int(s) for s in args.seeds.split(",")):
                    if (game, setting, method, str(seed)) in done:
                        continue
                    cfg = replace(base, game=game, data_dir=os.path.join(args.data, game), setting=setting,
                                  method=method, seed=seed)  # fmt: skip
                    row = run(cfg)
                    print(json.dumps(row), flush=True)
                    rows.append({k: str(v) for k, v in row.items()})
                    _write_rows(path, rows)
    if rows:
        with open(os.path.join(args.out, "results.md"), "w") as f:
            f.write(summarise(rows, args.data))
        plot(rows, args.out)


if __name__ == "__main__":
    main()
