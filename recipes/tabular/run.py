"""One command for the tabular theory check: Example 1, Monte Carlo tables and plots.

    python -m recipes.tabular.run --out runs/tabular            # a few minutes on 2 cores
    python -m recipes.tabular.run --out runs/tabular --quick    # seconds, tiny sizes
    python -m recipes.tabular.run --config runs/tabular/config.yaml --out runs/again   # the same run

Writes into ``--out``: ``example1.csv``, ``monte_carlo.csv``, ``bc_shape.csv``,
``results.md`` (all tables in Markdown), ``config.yaml`` (every resolved field) and
``gap_vs_n_prop1.png``, ``gap_vs_n_poison.png``, ``nbcu_limit.png``, ``bc_shape.png``.
Every field of ``Config`` is a flag; ``--quick`` and ``--seeds N`` set several at once,
and a field's own flag wins over them.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from recipes.common.cli import CLI, GridOptions
from recipes.common.progress import GridProgress
from recipes.common.results import markdown, write_csv, write_markdown
from recipes.tabular.experiments import LEARNERS, bc_shape, bc_shape_cells, make_setting, monte_carlo, monte_carlo_cells
from recipes.tabular.theory import example1, example1_rows

SETTINGS = ("prop1", "poison")


@dataclass(frozen=True)
class Config:
    """Every knob of the recipe (the defaults are the full run of recipes/tabular/README.md).

    Attributes:
        seed: root seed; each data set uses ``default_rng([seed, ...])``.
        replicates: data sets per Monte Carlo cell.
        etas: expert fractions ``eta`` (Assumption 1 / 3).
        num_totals: ``N_tot`` grid.
        num_states: ``|S|`` of both environments (the cliff MDP's last state is the bad one).
        horizon: ``H``.
        actions_prop1: ``|A|`` of the Standard Imitation MDP.
        actions_poison: ``|A|`` of the cliff MDP (poisoned labels are uniform over it).
        eta_clean: ``eta'`` of Assumption 3, the clean fraction of ``D^S``.
        delta: the ``delta > 0`` threshold of Eq. (3) for the "ISW-BC d>0" column;
            a weight ``w = exp(logit)`` below it is dropped. Expert-style pairs get
            ``w >= 1`` with action features, union-only actions ``w ~ 1e-6``.
        shape_sizes: ``(|S|, H)`` pairs of the BC-shape experiment.
        shape_num_experts: ``N_E`` grid of the BC-shape experiment.
        shape_replicates: data sets per BC-shape cell.
    """

    seed: int = 0
    replicates: int = 200
    etas: tuple[float, ...] = (0.1, 0.3, 0.5, 0.7, 0.9)
    num_totals: tuple[int, ...] = (10, 20, 50, 100, 200, 500, 1000, 2000)
    num_states: int = 20
    horizon: int = 10
    actions_prop1: int = 2
    actions_poison: int = 3
    eta_clean: float = 0.5
    delta: float = 0.1
    shape_sizes: tuple[tuple[int, int], ...] = field(default=((5, 10), (10, 10), (20, 10), (40, 10), (10, 5), (10, 20)))
    shape_num_experts: tuple[int, ...] = (1, 2, 5, 10, 20, 50, 100, 200, 500)
    shape_replicates: int = 200


def quick(config: Config) -> Config:
    """The ``--quick`` sizes: every code path, seconds of work."""
    return replace(
        config,
        replicates=4,
        etas=(0.2, 0.8),
        num_totals=(5, 50),
        num_states=4,
        horizon=3,
        shape_sizes=((4, 3),),
        shape_num_experts=(1, 10),
        shape_replicates=4,
    )


@dataclass(frozen=True)
class Presets:
    """Shorthands that set several :class:`Config` fields (a field's own flag wins over them).

    Attributes:
        quick: the tiny sizes of ``quick()``: every code path in seconds (for tests).
        seeds: data sets per cell of both experiments: sets ``replicates`` and ``shape_replicates``.
    """

    quick: bool = False
    seeds: int | None = None


def _f(x: float, digits: int = 3) -> str:
    """Fixed-point text without a "-0.000" for round-off below zero (a gap of -1e-15)."""
    return f"{round(x, digits) + 0.0:.{digits}f}"


def example1_table() -> str:
    """Example 1 (Appendix D.5): computed values beside the paper's."""
    rows = [
        [name, f"{ours:.4f}", f"{paper:.3f}", f"{ours - paper:+.4f}"] for name, ours, paper in example1_rows(example1())
    ]
    return markdown(["quantity", "computed", "paper", "difference"], rows)


def monte_carlo_table(rows: list[dict]) -> str:
    """Mean gap ± standard error per learner, with NBCU's population limit."""
    header = ["setting", "eta", "N_tot", "mean N_E", *LEARNERS, "NBCU limit", "Delta(theta*)>0", "Prop 2 |diff|"]
    body = [
        [
            r["setting"],
            f"{r['eta']:.1f}",
            str(r["N_tot"]),
            f"{r['N_E_mean']:.1f}",
            *[f"{_f(r[f'gap/{n}'])} ± {_f(r[f'se/{n}'])}" for n in LEARNERS],
            _f(r["ref/nbcu_limit"]),
            f"{r['disc/margin_positive']:.2f}",
            f"{r['check/prop2_max_abs']:.1e}",
        ]
        for r in rows
    ]
    return markdown(header, body)


def bc_shape_table(rows: list[dict]) -> str:
    """BC on the cliff MDP: gap, the Appendix C.1 bound and ``gap * N_E / (|S| H^2)``."""
    body = [
        [
            str(r["S"]),
            str(r["H"]),
            str(r["N_E"]),
            f"{_f(r['gap'])} ± {_f(r['se'])}",
            _f(r["bound"]),
            _f(r["gap_scaled"], 4),
        ]
        for r in rows
    ]
    return markdown(["|S|", "H", "N_E", "BC gap", "min(H, 4|S|H²/(9N_E))", "gap·N_E/(|S|H²)"], body)


def plot_gap_vs_n(rows: list[dict], setting: str, path: Path) -> None:
    """One panel per eta: gap against N_tot for each learner, NBCU's limit dashed."""
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r["setting"] == setting]
    etas = sorted({r["eta"] for r in rows})
    fig, axes = plt.subplots(1, len(etas), figsize=(3.2 * len(etas), 3.0), sharey=True, squeeze=False)
    for ax, eta in zip(axes[0], etas, strict=True):
        sub = [r for r in rows if r["eta"] == eta]
        n = [r["N_tot"] for r in sub]
        for name in LEARNERS:
            ax.errorbar(
                n,
                [r[f"gap/{name}"] for r in sub],
                yerr=[r[f"se/{name}"] for r in sub],
                label=name,
                marker="o",
                ms=3,
                capsize=2,
            )
        ax.axhline(sub[0]["ref/nbcu_limit"], color="grey", ls="--", lw=1, label="NBCU limit V(πE)−V(πmix)")
        ax.set_xscale("log")
        ax.set_title(f"{setting}, η = {eta}")
        ax.set_xlabel("N_tot")
    axes[0][0].set_ylabel("imitation gap V(πE) − V(π)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_nbcu_limit(rows: list[dict], path: Path) -> None:
    """NBCU's gap at the largest N_tot against eta, beside (1 − eta)(V(πE) − V(πβ))."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 3.2))
    for setting, marker in (("prop1", "o"), ("poison", "s")):
        sub = [r for r in rows if r["setting"] == setting]
        if not sub:
            continue
        n_max = max(r["N_tot"] for r in sub)
        sub = [r for r in sub if r["N_tot"] == n_max]
        ax.errorbar(
            [r["eta"] for r in sub],
            [r["gap/NBCU"] for r in sub],
            yerr=[r["se/NBCU"] for r in sub],
            marker=marker,
            ls="none",
            label=f"NBCU, {setting}, N_tot={n_max}",
        )
        ax.plot(
            [r["eta"] for r in sub],
            [r["ref/nbcu_limit"] for r in sub],
            ls="--",
            lw=1,
            label=f"population limit, {setting}",
        )
    ax.set_xlabel("η")
    ax.set_ylabel("imitation gap")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_bc_shape(rows: list[dict], path: Path) -> None:
    """Left: BC gap against N_E with the bound; right: gap·N_E/(|S|H²) against N_E/|S|."""
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(8.0, 3.2))
    for s, h in sorted({(r["S"], r["H"]) for r in rows}):
        sub = [r for r in rows if (r["S"], r["H"]) == (s, h)]
        n = np.array([r["N_E"] for r in sub])
        gap = np.array([r["gap"] for r in sub])
        (line,) = left.plot(n, np.maximum(gap, 1e-4), marker="o", ms=3, label=f"|S|={s}, H={h}")
        left.plot(n, [r["bound"] for r in sub], ls=":", color=line.get_color(), lw=1)
        right.plot(n / s, [r["gap_scaled"] for r in sub], marker="o", ms=3, label=f"|S|={s}, H={h}")
    right.axhline(4 / 9, color="grey", ls="--", lw=1, label="4/9 (Appendix C.1 constant)")
    left.set(xscale="log", yscale="log", xlabel="N_E", ylabel="BC gap (zeros drawn at 1e-4)")
    left.set_title("solid: Monte Carlo, dotted: min(H, 4|S|H²/(9N_E))", fontsize=7)
    right.set(xscale="log", xlabel="N_E / |S|", ylabel="gap · N_E / (|S| H²)")
    right.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def run(config: Config, out: Path, progress: bool = True) -> dict[str, list[dict]]:
    """Run everything, print the tables, write CSV / Markdown / PNG into ``out``."""
    start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    ex1 = example1_table()
    print("Example 1 (Appendix D.5), computed beside the paper:\n" + ex1 + "\n", flush=True)
    write_csv(out / "example1.csv", [dict(quantity=n, computed=c, paper=p) for n, c, p in example1_rows(example1())])

    cells = [c for name in SETTINGS for c in monte_carlo_cells(name, config.etas, config.num_totals)]
    cells += bc_shape_cells(config.shape_sizes, config.shape_num_experts)
    rows = []
    with GridProgress(cells, enabled=progress, desc="cells") as grid:
        for name, actions in zip(SETTINGS, (config.actions_prop1, config.actions_poison), strict=True):
            setting = make_setting(name, config.num_states, actions, config.horizon, config.eta_clean)
            rows += monte_carlo(setting, config.etas, config.num_totals, config.replicates, config.delta, config.seed,
                                cell=grid.run)  # fmt: skip
        shape = bc_shape(config.shape_sizes, config.shape_num_experts, config.actions_prop1, config.shape_replicates,
                         config.seed, cell=grid.run)  # fmt: skip
    write_csv(out / "monte_carlo.csv", rows)
    write_csv(out / "bc_shape.csv", shape)
    mc, bc = monte_carlo_table(rows), bc_shape_table(shape)
    print("Monte Carlo imitation gaps (mean ± s.e.):\n" + mc + "\n")
    print("BC shape on the cliff MDP:\n" + bc + "\n")

    plot_gap_vs_n(rows, "prop1", out / "gap_vs_n_prop1.png")
    plot_gap_vs_n(rows, "poison", out / "gap_vs_n_poison.png")
    plot_nbcu_limit(rows, out / "nbcu_limit.png")
    plot_bc_shape(shape, out / "bc_shape.png")
    settings = {"out": str(out), **asdict(config)}
    write_markdown(out / "results.md", f"# Tabular theory check\n\nConfig: `{settings}`\n\n## Example 1\n\n{ex1}\n\n"
                                       f"## Monte Carlo\n\n{mc}\n\n## BC shape\n\n{bc}\n")  # fmt: skip
    print(f"wrote {out} in {time.perf_counter() - start:.1f} s")
    return {"monte_carlo": rows, "bc_shape": shape}


def main(argv: list[str] | None = None) -> dict[str, list[dict]]:
    """The command line (see the module docstring); writes ``<out>/config.yaml``, then :func:`run`."""
    full, tiny = asdict(Config()), asdict(quick(Config()))
    cli = CLI(__doc__)
    cli.add(Config, presets=True, helps={k: f"(default {v}" + (f"; with --quick: {tiny[k]})" if tiny[k] != v else ")")
                                         for k, v in full.items()})  # fmt: skip
    cli.add(Presets)
    cli.add(GridOptions, skip=("jobs", "verbose", "logger"), defaults={"out": "runs/tabular"})
    args = cli.parse(argv)
    presets, opts = args.make(Presets), args.make(GridOptions)
    if presets.seeds is not None and presets.seeds < 1:
        cli.error(f"--seeds should be >= 1, got {presets.seeds}")
    config = quick(Config()) if presets.quick else Config()
    if presets.seeds is not None:
        config = replace(config, replicates=presets.seeds, shape_replicates=presets.seeds)
    config = replace(config, **args.given(Config))
    for name in ("replicates", "shape_replicates"):
        if getattr(config, name) < 1:
            cli.error(f"--{name.replace('_', '-')} should be >= 1, got {getattr(config, name)}")
    if config.delta < 0:
        cli.error(f"--delta should be >= 0, got {config.delta}")
    out = Path(opts.out)
    cli.save(out / "config.yaml", args, config)
    return run(config, out, progress=opts.progress)


if __name__ == "__main__":
    main()
