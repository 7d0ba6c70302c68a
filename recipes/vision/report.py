"""Outputs shared by the two vision commands: the accuracy and weight tables (written with
:mod:`recipes.common.results`), the paper's Table 4, and weight histograms per source."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from recipes.common.results import Stat, markdown, pivot

PAPER_TABLE4 = {
    "bc": (89.31, 55.80, 90.14, 85.61, 96.19, 87.58, 84.10),
    "nbcu": (89.16, 56.32, 88.29, 84.78, 95.31, 87.57, 83.57),
    "dwbc": (90.00, 57.44, 90.89, 85.09, 96.35, 88.86, 84.77),
    "iswbc_paper": (90.86, 57.52, 91.78, 84.97, 96.56, 89.63, 85.22),
}
"""The paper's Table 4: test accuracy (%) per trusted domain (clipart, infograph, painting,
quickdraw, real, sketch) and the average; its ± values are all <= 0.09."""

METHOD_NAMES = {"bc": "BC", "nbcu": "NBCU", "dwbc": "DWBC", "iswbc_paper": "ISW-BC, paper's discriminator",
                "iswbc": "ISW-BC, default estimator"}
#: The paper's own row names (its ISW-BC is the paper's discriminator).
PAPER_NAMES = {**METHOD_NAMES, "iswbc_paper": "ISW-BC"}


def method_names(estimator: str = "auto") -> dict[str, str]:
    """Row names of the methods; ``iswbc``'s says which estimator when it is not the default."""
    return {**METHOD_NAMES, **({"iswbc": f"ISW-BC, estimator `{estimator}`"} if estimator != "auto" else {})}


def accuracy_table(rows: list[dict], columns: Sequence[str], methods: Sequence[str], column_key: str = "trusted",
                   estimator: str = "auto") -> str:  # fmt: skip
    """Methods × columns of test accuracy (%), mean ± std over seeds, and the average of the means;
    ``iswbc``'s row is named after ``estimator`` when it is not the default."""
    names = method_names(estimator)

    def avg(key: tuple, cells: dict) -> str:
        means = [100 * np.mean([float(r["accuracy"]) for r in cells[c]]) for c in columns if cells[c]]
        return f"{np.mean(means):.2f}" if len(means) == len(columns) else "–"

    named = [{**r, "method": names.get(r["method"], r["method"])} for r in rows if r["method"] in methods]
    order = [names.get(m, m) for m in methods]
    return pivot(named, by=("method",), across=column_key, stat=Stat("accuracy", "accuracy", digits=2, scale=100, count=True),
                 columns=columns, extra=[("Avg", avg)], order=lambda k: order.index(k[0]))  # fmt: skip


def paper_table() -> str:
    cols = ["Clipart", "Infograph", "Painting", "Quickdraw", "Real", "Sketch", "Avg"]
    return markdown(["method (paper)", *cols],
                    [[PAPER_NAMES[m], *[f"{v:.2f}" for v in vals]] for m, vals in PAPER_TABLE4.items()])


def mean_weight_table(weights: dict[str, list[tuple[np.ndarray, np.ndarray]]], sources: Sequence[str]) -> str:
    """Mean ISW-BC weight per source (rows: trusted domain), averaged over seeds.

    Args:
        weights: trusted domain -> list over seeds of (weights, source of each sample).
        sources: column order.
    """
    body = []
    for trusted, runs in weights.items():
        cells = [trusted]
        for s in sources:
            vals = [float(w[g == s].mean()) for w, g in runs if (g == s).any()]
            cells.append(f"{np.mean(vals):.3g}" if vals else "–")
        body.append(cells)
    return markdown(["trusted \\ source", *sources], body)


def plot_weight_histograms(weights: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str) -> None:
    """One panel per trusted domain (or data set): a histogram of log10 weights per source.

    Args:
        weights: panel name -> (weights of one seed, source of each sample).
        path: the PNG to write.
        title: the figure's title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(weights)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    names = sorted({s for _, g in weights.values() for s in g.tolist()}, key=lambda s: (s != "trusted", s))
    color = {s: plt.get_cmap("tab10")(i % 10) for i, s in enumerate(names)}  # one colour per source everywhere
    for ax, (panel, (w, g)) in zip(axes.flat, weights.items()):
        lw = np.log10(np.clip(w, 1e-4, None))
        bins = np.linspace(lw.min(), max(lw.max(), lw.min() + 1e-3), 30)
        for s in sorted(set(g.tolist()), key=lambda s: (s != "trusted", s)):
            ax.hist(lw[g == s], bins=bins, histtype="step", lw=1.5, label=s, density=True, color=color[s])
        ax.set_title(f"trusted: {panel}")
        ax.set_xlabel("log10 weight (floored at 1e-4)")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
