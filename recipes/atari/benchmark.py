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
Writes into ``--out``: ``runs/<game>_<setting>_<method>_s<seed>.json`` (one per finished run),
``results.csv``, ``results.md``, a bar chart per (game, setting), ``config.yaml`` (rerun with
``--config``) and ``logs/`` (``--logger``). Resumable: a run whose file exists is skipped; one
made with other settings (``--steps``, ...) stops the grid instead. ``--help`` lists every flag.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from recipes.atari.train import METHODS, SUITES, Config, run, run_name
from recipes.common.cli import CLI, GridOptions
from recipes.common.grid import Cell, run_grid
from recipes.common.loggers import describe
from recipes.common.progress import quiet_lightning
from recipes.common.results import Stat, paired_report, pivot, write_csv, write_markdown

# MsPacman, bc,nbcu,iswbc_paper, both settings: ≈ 17 min of one core.
SMALL = dict(steps=2000, batch_size=32, first=None, eval_episodes=5, eval_max_steps=2000)
PAPER = dict(steps=200_000, batch_size=256, first=100_000, eval_episodes=10, eval_max_steps=27_000)  # Appendix H.1.2
# MinAtar (10x10 states, a ~130k-parameter CNN): BC on the expert checkpoint alone reached the expert's
# greedy score on Breakout (14.05 against 13.65) and 71% of it on SpaceInvaders at this budget (README);
# evaluation as the DQN's greedy scores in scores.json (20 episodes of at most 10k steps).
MINATAR = dict(steps=10_000, batch_size=128, first=None, eval_episodes=20, eval_max_steps=10_000)
ALE_METHODS = "bc,nbcu,iswbc_paper,iswbc"
MINATAR_METHODS = "bc,nbcu,iswbc_paper,iswbc,demodice,dwbc,oracle"
# The paper's Table 3 (raw scores), for the README's side-by-side table.
PAPER_TABLE3 = {
    "Random": {"Alien": -228, "MsPacman": 307, "Phoenix": 761, "Qbert": 164, "SpaceInvaders": 148},
    "Expert": {"Alien": 2443, "MsPacman": 3601, "Phoenix": 4869, "Qbert": 10955, "SpaceInvaders": 1783},
}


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


def expert_checkpoints(rows: list[dict]) -> dict[str, int]:
    """The expert checkpoint of each game whose rows name one (MinAtar's; ALE rows do not: 49)."""
    return {r["game"]: int(r["expert_ckpt"]) for r in rows if r.get("expert_ckpt") not in (None, "")}


def summarise(rows: list[dict], data_dir: str) -> str:
    """Markdown table: mean ± std over seeds of the raw score per game, and the normalised average."""
    games = sorted({r["game"] for r in rows})
    expert_ckpt = expert_checkpoints(rows)
    refs = {g: reference_scores(data_dir, g, expert_ckpt.get(g, 49)) for g in games}
    digits = 2 if expert_ckpt else 0  # MinAtar scores are small
    leading = [["", name, *("—" if refs[g][i] is None else f"{refs[g][i]:.{digits}f}" for g in games), f"{100 * i}%"]
               for i, name in enumerate(("Random", "Expert"))]  # fmt: skip

    def normalised(key: tuple, cells: dict) -> str:
        norms = [(np.mean([float(r["score"]) for r in cells[g]]) - refs[g][0]) / (refs[g][1] - refs[g][0])
                 for g in games if cells[g] and None not in refs[g] and refs[g][1] != refs[g][0]]  # fmt: skip
        return f"{100 * np.mean(norms):.0f}%" if norms else "—"

    return pivot(rows, by=("setting", "method"), across="game", stat=Stat("score", "score", digits=digits), columns=games,
                 extra=[("normalised avg", normalised)], order=lambda k: (k[0], METHODS.index(k[1])),
                 leading=leading) + "\n"  # fmt: skip


#: Two methods are "told apart" where their paired difference over the seeds exceeds this many standard errors.
APART = 2.0


def comparisons(rows: list[dict], data_dir: str) -> str:
    """Markdown, per game: every method paired over the seeds against the setting's best method and, where the
    oracle ran, against the oracle (mean difference ± standard error, ``*`` beyond :data:`APART` of them); then
    what a valid table needs (issue 12): the expert checkpoint's score against the random policy's, whether the
    oracle leads or ties, and the pairs of methods told apart."""
    text = []
    expert_ckpt = expert_checkpoints(rows)
    for game in sorted({r["game"] for r in rows}):
        sel = [r for r in rows if r["game"] == game]
        digits = 2 if game in expert_ckpt else 0
        rep = paired_report(sel, by=("setting",), arm="method", value="score", order=METHODS, reference="oracle",
                            digits=digits, apart=APART)  # fmt: skip
        rnd, exp = reference_scores(data_dir, game, expert_ckpt.get(game, 49))
        lines = [f"Paired over seeds, {game}: each method's mean difference to the setting's best and to the oracle "
                 f"± its standard error (`*`: more than {APART:g} standard errors).", "", rep.table, "",
                 f"What a valid table needs (issue 12), {game}:",
                 "- the expert well above random: " + ("no scores.json" if None in (rnd, exp) else
                                                       f"expert {exp:.{digits}f}, random {rnd:.{digits}f}")]  # fmt: skip
        if any(r["method"] == "oracle" for r in sel):
            lines.append("- the oracle leads or ties: " + ("no" if rep.above_reference else "yes") +
                         f" (above it by more than {APART:g} SE: {', '.join(rep.above_reference) or 'none'}; "
                         f"below it: {', '.join(rep.below_reference) or 'none'})")  # fmt: skip
        lines.append(f"- pairs told apart (more than {APART:g} SE): " + (str(len(rep.apart)) if rep.apart else "none"))
        lines += [f"  - {a}" for a in rep.apart]
        text.append("\n".join(lines) + "\n")
    return "\n".join(text)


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


@dataclass
class Grid:
    """What the grid runs; ``None``: the suite's default.

    Attributes:
        suite: ``ale`` (84x84 Atari) or ``minatar`` (10x10xC MinAtar).
        games: default MsPacman (ale), breakout (minatar).
        settings: ``full_replay`` and/or ``noisy_expert``.
        methods: default bc,nbcu,iswbc_paper,iswbc (ale), bc,nbcu,iswbc_paper,iswbc,demodice,dwbc,oracle (minatar).
        seeds: one run per seed.
        data: one replay directory per game (default runs/atari_data, data/minatar with --suite minatar).
        paper: paper scale (ALE): batch 256, 200k steps, 100k transitions, 10 episodes.
        torch_threads: torch CPU threads; default torch's (ale), 1 (minatar: its small network ran
            65 steps/s on 1 thread and 7 on 2 on this shared 2-core machine).
    """

    suite: str = "ale"
    games: tuple[str, ...] | None = None
    settings: tuple[str, ...] = ("full_replay", "noisy_expert")
    methods: tuple[str, ...] | None = None
    seeds: tuple[int, ...] = (0,)
    data: str | None = None
    paper: bool = False
    torch_threads: int | None = None


def main(argv: list[str] | None = None) -> None:
    cli = CLI(__doc__)
    cli.add(Grid, aliases={"data": ["--data-dir"]})
    # A run's settings; unset ones come from the scale (SMALL, PAPER, MINATAR) and the suite.
    cli.add(Config, presets=True, skip=("game", "suite", "data_dir", "setting", "method", "seed", "extra"))
    cli.add(GridOptions)
    args = cli.parse(argv)
    grid, opts, given = args.make(Grid), args.make(GridOptions), args.given(Config)
    minatar = grid.suite == "minatar"
    if grid.suite not in SUITES:
        cli.error(f"--suite should be one of {', '.join(SUITES)}, got {grid.suite!r}")
    if minatar and grid.paper:
        cli.error("--paper is the ALE paper's scale; with --suite minatar pass --steps/--batch-size")
    games = list(grid.games or (("breakout",) if minatar else ("MsPacman",)))
    methods = list(grid.methods or (MINATAR_METHODS if minatar else ALE_METHODS).split(","))
    for m in methods:
        if m not in METHODS:
            cli.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    data = grid.data or ("data/minatar" if minatar else "runs/atari_data")
    out = Path(opts.out or ("runs/minatar_bench" if minatar else "runs/atari_bench"))
    threads = grid.torch_threads if grid.torch_threads is not None else (1 if minatar else None)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    ckpt_args = {k: given.pop(k, None) for k in ("expert_ckpt", "supplementary_ckpts", "noisy_ckpt")}
    base = Config(suite=grid.suite, **{**(MINATAR if minatar else PAPER if grid.paper else SMALL), **given})
    cells = []
    for game in games:
        if minatar:
            from recipes.atari.minatar import normalise_game

            game = normalise_game(game)
            expert, supp, noisy = minatar_checkpoints(data, game, ckpt_args["expert_ckpt"], ckpt_args["supplementary_ckpts"],
                                                      ckpt_args["noisy_ckpt"])  # fmt: skip
        else:
            expert, supp, noisy = (49 if ckpt_args["expert_ckpt"] is None else ckpt_args["expert_ckpt"],
                                   ckpt_args["supplementary_ckpts"] or (45, 46, 47, 48),
                                   45 if ckpt_args["noisy_ckpt"] is None else ckpt_args["noisy_ckpt"])  # fmt: skip
        for setting in grid.settings:
            for method in methods:
                if method == "oracle" and setting != "noisy_expert":
                    continue  # every buffer is clean: the oracle is NBCU
                for seed in grid.seeds:
                    cfg = replace(base, game=game, data_dir=os.path.join(data, game), setting=setting, method=method,
                                  seed=seed, expert_ckpt=expert, supplementary_ckpts=tuple(supp), noisy_ckpt=noisy)  # fmt: skip
                    settings = {k: v for k, v in asdict(cfg).items() if k not in ("accelerator", "num_workers", "progress_bar")}
                    cells.append(Cell(run_name(cfg), f"{game} {setting} {method} s{seed}",
                                      (cfg, opts.logger, str(out / "logs")), settings))  # fmt: skip
    cli.save(out / "config.yaml", args, grid, replace(base, **ckpt_args))
    with quiet_lightning(opts.verbose):
        rows, failed = run_grid(cells, run, out, jobs=opts.jobs, progress=opts.progress, verbose=opts.verbose,
                                line=lambda r: f"score {r['score']:.2f} ({r['steps_per_s']:.0f} steps/s)")  # fmt: skip
    if rows:
        write_csv(out / "results.csv", rows)
        text = summarise(rows, data) + "\n" + comparisons(rows, data)
        if minatar:
            for game in sorted({r["game"] for r in rows}):
                cell = next(c for c in cells if c.args[0].game == game).args[0]
                text += "\n" + sources_table(data, game, cell.expert_ckpt, cell.supplementary_ckpts, cell.noisy_ckpt)
        write_markdown(out / "results.md", text)
        print("\n" + text, flush=True)
        plot(rows, str(out))
    logs = describe(opts.logger, out / "logs")
    if logs:
        print(logs)
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
