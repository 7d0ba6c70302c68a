"""Benchmark command: games × settings × methods × seeds → results.csv, results.md, plots.

Small default (2 CPU cores, well under an hour, on data made by ``recipes.atari.generate``)::

    python -m recipes.atari.benchmark --data runs/atari_data --out runs/atari_bench

Paper scale (a GPU; the DQN Replay checkpoints 45..49 of each game under ``--data``)::

    python -m recipes.atari.benchmark --paper --data /data/dqn_replay --out runs/atari_paper \\
        --games Alien,MsPacman,Phoenix,Qbert,SpaceInvaders --seeds 0,1,2

MinAtar (``--suite minatar``; data made by ``recipes.atari.minatar``, one directory per game,
expert = the last checkpoint, supplementary = all the earlier ones, noisy = the one just
before the expert, unless ``--expert-ckpt`` / ``--supplementary-ckpts`` / ``--noisy-ckpt``
say otherwise; every method, oracle included)::

    python -m recipes.atari.benchmark --suite minatar --games breakout --data-dir data/minatar \
        --seeds 0,1,2,3,4 --out runs/minatar_bench

``--data`` (or ``--data-dir``) holds one directory per game (``<data>/<game>/$store$_..._ckpt.N.gz``
and, for normalised scores, ``scores.json`` with the random policy's and the expert's mean
scores; MinAtar's also holds every checkpoint's, which ``results.md`` lists under the table).
Runs are resumable: a run whose row is already in ``results.csv`` is skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from dataclasses import replace

import numpy as np

from recipes.atari.train import METHODS, SUITES, Config, run

# MsPacman, bc,nbcu,iswbc, both settings: ≈ 17 min of one core.
SMALL = dict(steps=2000, batch_size=32, first=None, eval_episodes=5, eval_max_steps=2000)
PAPER = dict(steps=200_000, batch_size=256, first=100_000, eval_episodes=10, eval_max_steps=27_000)  # Appendix H.1.2
# MinAtar (10x10 states, a ~130k-parameter CNN): a first guess at the budget, not yet shown to make BC learn
# the expert (pass --steps / --batch-size for the table); evaluation as the
# DQN's greedy scores in scores.json (20 episodes of at most 10k steps).
MINATAR = dict(steps=5000, batch_size=128, first=None, eval_episodes=20, eval_max_steps=10_000)
MINATAR_METHODS = "bc,nbcu,iswbc,demodice,dwbc,oracle"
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


def read_scores(data_dir: str, game: str) -> dict:
    """``<data_dir>/<game>/scores.json``, or ``{}`` when absent."""
    path = os.path.join(data_dir, game, "scores.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def reference_scores(data_dir: str, game: str, expert_ckpt: int = 49) -> tuple[float | None, float | None]:
    """(random, expert) mean scores recorded next to the data, or ``None`` when absent."""
    s = read_scores(data_dir, game)
    return s.get("random", {}).get("mean"), s.get(f"ckpt{expert_ckpt}", {}).get("mean")


def minatar_checkpoints(data_dir: str, game: str, expert: int | None, supplementary: tuple[int, ...] | None,
                        noisy: int | None) -> tuple[int, tuple[int, ...], int]:  # fmt: skip
    """(expert, supplementary, noisy) checkpoints of a MinAtar run: by default the last one the run
    makes (``meta.config.checkpoints`` in ``scores.json``, whether written yet or not), all the
    earlier ones, and the one just before the expert."""
    if expert is None:
        meta = read_scores(data_dir, game).get("meta")
        if meta is None:
            raise SystemExit(f"no scores.json with `meta` in {os.path.join(data_dir, game)!r}: make the data with "
                             "`python -m recipes.atari.minatar`, or pass --expert-ckpt and --supplementary-ckpts")  # fmt: skip
        expert = int(meta["config"]["checkpoints"]) - 1
    if supplementary is None:
        supplementary = tuple(range(expert))
    if not supplementary:
        raise SystemExit(f"no supplementary checkpoint before the expert checkpoint {expert}")
    return expert, tuple(supplementary), supplementary[-1] if noisy is None else noisy


def sources_table(data_dir: str, game: str, expert: int, supplementary: tuple[int, ...], noisy: int) -> str:
    """Markdown: what each source checkpoint of ``game`` scores (``scores.json``), and the random policy."""
    s = read_scores(data_dir, game)
    lines = [f"Sources of {game} ({os.path.join(data_dir, game, 'scores.json')}):", "",
             "| source | role | agent steps at its end | greedy score (episodes) | ε-greedy behaviour score (episodes) |",
             "|---|---|---|---|---|"]  # fmt: skip
    rnd = s.get("random", {})
    if "mean" in rnd:
        lines.append(f"| random policy | 0% | – | {rnd['mean']:.2f} ({len(rnd.get('scores', []))}) | – |")
    for k in sorted({expert, *supplementary}):
        c = s.get(f"ckpt{k}")
        role = "expert" if k == expert else "supplementary" + (" (noisy: actions made random)" if k == noisy else "")
        if c is None:
            lines.append(f"| ckpt {k} | {role} | not written yet | – | – |")
            continue
        beh = "–" if c.get("behaviour_mean") is None else f"{c['behaviour_mean']:.2f} ({c.get('behaviour_episodes')})"
        lines.append(f"| ckpt {k} | {role} | {c.get('frames')} | {c['mean']:.2f} ({len(c.get('greedy_scores', []))}) | {beh} |")
    return "\n".join(lines) + "\n"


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
            if arg not in scale:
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
    expert_ckpt = {r["game"]: int(r["expert_ckpt"]) for r in rows if r.get("expert_ckpt") not in (None, "")}
    refs = {g: reference_scores(data_dir, g, expert_ckpt.get(g, 49)) for g in games}
    fmt = ".2f" if expert_ckpt else ".0f"  # MinAtar scores are small
    lines = [
        "| setting | method | " + " | ".join(games) + " | normalised avg |",
        "|---|---|" + "---|" * (len(games) + 1),
    ]
    for name, idx in (("Random", 0), ("Expert", 1)):
        vals = [refs[g][idx] for g in games]
        lines.append(f"| | {name} | " + " | ".join("—" if v is None else f"{v:{fmt}}" for v in vals) + f" | {100 * idx}% |")
    for setting, method in groups:
        cells, norms = [], []
        for g in games:
            s = np.array([float(r["score"]) for r in rows if (r["game"], r["setting"], r["method"]) == (g, setting, method)])
            if len(s) == 0:
                cells.append("—")
                continue
            cells.append(f"{s.mean():{fmt}} ± {s.std():{fmt}}")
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
    p.add_argument("--suite", default="ale", choices=SUITES, help="ale (84x84 Atari) or minatar (10x10xC MinAtar)")
    p.add_argument("--games", help="default MsPacman (ale), breakout (minatar)")
    p.add_argument("--settings", default="full_replay,noisy_expert")
    p.add_argument("--methods", help=f"default bc,nbcu,iswbc (ale), {MINATAR_METHODS} (minatar)")
    p.add_argument("--seeds", default="0")
    p.add_argument("--data", "--data-dir", dest="data", help="one replay directory per game (default runs/atari_data, "
                   "data/minatar with --suite minatar)")  # fmt: skip
    p.add_argument("--out", help="default runs/atari_bench (ale), runs/minatar_bench (minatar)")
    p.add_argument("--expert-ckpt", type=int, help="default 49 (ale), the last checkpoint (minatar)")
    p.add_argument("--supplementary-ckpts", help="comma-separated; default 45..48 (ale), all before the expert (minatar)")
    p.add_argument("--noisy-ckpt", type=int, help="default 45 (ale), the last supplementary one (minatar)")
    p.add_argument("--paper", action="store_true", help="paper scale: batch 256, 200k steps, 100k transitions, 10 episodes")
    p.add_argument("--steps", type=int, help="gradient steps per run (overrides the scale)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--first", type=int, help="transitions kept per checkpoint")
    p.add_argument("--eval-episodes", type=int)
    p.add_argument("--eval-max-steps", type=int)
    p.add_argument("--accelerator", default="auto")
    p.add_argument("--num-workers", type=int, default=0, help="loader worker processes (use a few on a GPU)")
    p.add_argument("--progress-bar", action="store_true")
    p.add_argument("--torch-threads", type=int, help="torch CPU threads; default torch's (ale), 1 (minatar: its small "
                   "network ran 65 steps/s on 1 thread and 7 on 2 on this shared 2-core machine)")  # fmt: skip
    args = p.parse_args(argv)
    minatar = args.suite == "minatar"
    args.games = args.games or ("breakout" if minatar else "MsPacman")
    args.methods = args.methods or (MINATAR_METHODS if minatar else "bc,nbcu,iswbc")
    args.data = args.data or ("data/minatar" if minatar else "runs/atari_data")
    args.out = args.out or ("runs/minatar_bench" if minatar else "runs/atari_bench")
    supp_arg = tuple(int(c) for c in args.supplementary_ckpts.split(",")) if args.supplementary_ckpts else None
    if minatar and args.paper:
        p.error("--paper is the ALE paper's scale; with --suite minatar pass --steps/--batch-size")
    scale = dict(MINATAR if minatar else PAPER if args.paper else SMALL)
    threads = args.torch_threads if args.torch_threads is not None else (1 if minatar else None)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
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
    base = Config(accelerator=args.accelerator, num_workers=args.num_workers, progress_bar=args.progress_bar,
                  suite=args.suite, **scale)  # fmt: skip
    ckpts: dict[str, tuple[int, tuple[int, ...], int]] = {}
    for game in args.games.split(","):
        if minatar:
            from recipes.atari.minatar import normalise_game

            game = normalise_game(game)
            ckpts[game] = minatar_checkpoints(args.data, game, args.expert_ckpt, supp_arg, args.noisy_ckpt)
        else:
            ckpts[game] = (49 if args.expert_ckpt is None else args.expert_ckpt, supp_arg or (45, 46, 47, 48),
                           45 if args.noisy_ckpt is None else args.noisy_ckpt)  # fmt: skip
    if minatar:  # the checkpoints are part of a row's scale: refuse to mix others into the table
        for r in rows:
            e, sup, nz = ckpts.get(r["game"], (None, None, None))
            if e is not None and "expert_ckpt" in r and (r["expert_ckpt"], r["supplementary_ckpts"], r["noisy_ckpt"]) != (
                    str(e), " ".join(map(str, sup)), str(nz)):  # fmt: skip
                raise SystemExit(f"{path} holds {r['game']}/{r['method']}/seed {r['seed']} made with checkpoints "
                                 f"{r['expert_ckpt']} / {r['supplementary_ckpts']} / noisy {r['noisy_ckpt']}, but this grid "
                                 f"asks for {e} / {' '.join(map(str, sup))} / noisy {nz}: another --out")  # fmt: skip
    for game in ckpts:
        expert, supp, noisy = ckpts[game]
        for setting in args.settings.split(","):
            for method in methods:
                if method == "oracle" and setting != "noisy_expert":
                    continue  # every buffer is clean: the oracle is NBCU
                for seed in (int(s) for s in args.seeds.split(",")):
                    if (game, setting, method, str(seed)) in done:
                        continue
                    cfg = replace(base, game=game, data_dir=os.path.join(args.data, game), setting=setting,
                                  method=method, seed=seed, expert_ckpt=expert, supplementary_ckpts=supp,
                                  noisy_ckpt=noisy)  # fmt: skip
                    row = run(cfg)
                    print(json.dumps(row), flush=True)
                    rows.append({k: str(v) for k, v in row.items()})
                    _write_rows(path, rows)
    if rows:
        text = summarise(rows, args.data)
        if minatar:
            for game in sorted({r["game"] for r in rows} & set(ckpts)):
                text += "\n" + sources_table(args.data, game, *ckpts[game])
        with open(os.path.join(args.out, "results.md"), "w") as f:
            f.write(text)
        if minatar:
            print(text, flush=True)
        plot(rows, args.out)


if __name__ == "__main__":
    main()
