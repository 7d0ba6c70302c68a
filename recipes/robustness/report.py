"""The suite's table, from its run files alone: accuracy per cell and method, the default's paired
differences, the worst cell, the weights' quality beside; and one plot.

Nothing here needs the library or a model: ``python -m recipes.robustness --report-only --out DIR``
rebuilds ``results.csv``, ``results.md`` and ``paired.png`` from ``DIR/runs/*.json``.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr
from sklearn.metrics import roc_auc_score

from recipes.common.results import Paired, group, markdown, paired

DEFAULT, ORACLE, BASELINES = "iswbc", "oracle", ("bc", "nbcu")
#: The weight columns, as (header, row key); the same for trained and weight-only cells.
WEIGHT_COLUMNS = (("ESS", "ess"), ("mass on corrupted", "mass_corrupted"), ("corrupted share", "corrupted_share"),
                  ("mean w clean", "mean_w_clean"), ("mean w corrupted", "mean_w_corrupted"),
                  ("AUC clean vs corrupted", "auc_clean_vs_corrupted"), ("rank corr. true ratio", "spearman_true_ratio"),
                  ("trusted w / true", "trusted_w_over_true"))  # fmt: skip


def weight_quality(w: Any, is_trusted: Any, is_corrupted: Any, true_ratio: Any = None) -> dict[str, float]:
    """What matters about one set of union weights (trusted first), by a formula that does not
    depend on the estimator.

    ``ess``: Kish's effective sample size ``(Σw)² / Σw²`` as a fraction of the union's size;
    ``mass_corrupted``: the share of the supplementary weight that lies on corrupted samples, to
    read against ``corrupted_share`` (their share of the supplementary samples: flat weights give
    exactly that, however well they rank); ``auc_clean_vs_corrupted``: how well the weights rank
    clean supplementary samples above corrupted ones; with a known ratio, the Spearman correlation
    of the weights with it over the union and the mean trusted weight over the mean true trusted ratio.
    """
    w = np.asarray(w, dtype=np.float64)
    trusted = np.asarray(is_trusted, dtype=bool)
    bad = np.zeros(len(w), dtype=bool)
    bad[~trusted] = np.asarray(is_corrupted, dtype=bool)
    supp = ~trusted
    nan = float("nan")
    out = {"ess": float(w.sum() ** 2 / (w**2).sum() / len(w)) if (w > 0).any() else 0.0,
           "mean_w_trusted": float(w[trusted].mean()), "mean_w_supplementary": float(w[supp].mean()) if supp.any() else nan,
           "corrupted_share": float(bad[supp].mean()) if supp.any() else nan,
           "mean_w_clean": nan, "mean_w_corrupted": nan, "mass_corrupted": nan, "auc_clean_vs_corrupted": nan,
           "spearman_true_ratio": nan, "trusted_w_over_true": nan}  # fmt: skip
    clean = supp & ~bad
    if bad.any() and clean.any():
        total = w[supp].sum()
        out |= {"mean_w_clean": float(w[clean].mean()), "mean_w_corrupted": float(w[bad].mean()),
                "mass_corrupted": float(w[bad].sum() / total) if total > 0 else nan,
                "auc_clean_vs_corrupted": float(roc_auc_score(clean[supp], w[supp]))}  # fmt: skip
    if true_ratio is not None:
        r = np.asarray(true_ratio, dtype=np.float64)
        out["spearman_true_ratio"] = float(spearmanr(w, r).statistic) if w.std() > 0 else 0.0
        out["trusted_w_over_true"] = float(w[trusted].mean() / r[trusted].mean())
    return out


def _se(xs: Sequence[float]) -> float:
    return statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else math.nan


def _mean_se(xs: Sequence[float], scale: float = 1.0, digits: int = 1) -> str:
    xs = [scale * x for x in xs if x == x]
    if not xs:
        return "–"
    se = _se(xs)
    return f"{statistics.fmean(xs):.{digits}f}" + (f" ± {se:.{digits}f}" if se == se else "")


def _mean(rows: Sequence[dict[str, Any]], key: str) -> float:
    xs = [float(r[key]) for r in rows if r.get(key) not in (None, "") and float(r[key]) == float(r[key])]
    return statistics.fmean(xs) if xs else math.nan


def _shown(p: Paired | None) -> str:
    """A paired difference in points, its SE, ``*`` beyond 2 SE."""
    return "–" if p is None else p.format(1, 2.0)


def points(row: dict[str, Any]) -> float:
    """A trained row's score in points: test accuracy (%) for digits cells, normalised return (%) for control cells."""
    return 100 * float(row["accuracy"] if row.get("accuracy") not in (None, "") else row["score"])


def paired_rows(rows: Sequence[dict[str, Any]], cells: Sequence[str]) -> list[dict[str, Any]]:
    """Per trained cell: the default's paired difference (same seeds, points of :func:`points`) to
    the best other non-oracle method and to the better of BC and NBCU, each with the method it was taken to."""
    out = []
    groups = group([{**r, "acc": points(r)} for r in rows], ("cell",))
    for cell in cells:
        sel = groups.get((cell,), [])
        methods = sorted({r["method"] for r in sel})  # sorted: a tie goes to the same method on every run
        if DEFAULT not in methods:
            continue
        means = {m: _mean([r for r in sel if r["method"] == m], "acc") for m in methods}
        others = [m for m in methods if m not in (DEFAULT, ORACLE)]
        base = [m for m in BASELINES if m in methods]
        row: dict[str, Any] = {"cell": cell}
        for tag, pool in (("best", others), ("base", base)):
            if pool:
                ref = max(pool, key=lambda m: means[m])
                row[tag], row[f"{tag}_vs"] = paired(sel, "method", DEFAULT, ref, "acc"), ref
        out.append(row)
    return out


def method_table(rows: Sequence[dict[str, Any]], cells: Sequence[str], methods: Sequence[str],
                 score: str = "accuracy (%)", columns: Sequence[tuple[str, str]] = WEIGHT_COLUMNS) -> str:  # fmt: skip
    """The score (:func:`points`) per cell and method, mean ± SE over seeds, weight quality beside."""
    groups = group(rows, ("cell", "method"))
    body = []
    for cell in cells:
        for m in methods:
            sel = groups.get((cell, m))
            if not sel:
                continue
            weights = [_mean_se([float(r[k]) for r in sel if r.get(k) not in (None, "")], digits=2)
                       if any(r.get(k) not in (None, "") for r in sel) else "" for _, k in columns]  # fmt: skip
            body.append([cell, m, len(sel), _mean_se([points(r) for r in sel]), *weights])
    return markdown(["cell", "method", "seeds", score, *(h for h, _ in columns)], body)


def wide_table(rows: Sequence[dict[str, Any]], cells: Sequence[str], methods: Sequence[str]) -> str:
    """One line per cell: every method's score (:func:`points`), mean ± SE over seeds; bold the best
    non-oracle mean."""
    groups = group(rows, ("cell", "method"))
    body = []
    for cell in cells:
        means = {m: statistics.fmean(points(r) for r in groups[(cell, m)]) for m in methods if (cell, m) in groups}
        best = max((m for m in means if m != ORACLE), key=lambda m: means[m], default=None)
        line: list[Any] = [cell]
        for m in methods:
            sel = groups.get((cell, m))
            text = _mean_se([points(r) for r in sel]) if sel else "–"
            line.append(f"**{text}**" if m == best else text)
        body.append(line)
    return markdown(["cell", *methods], body)


def paired_table(pairs: Sequence[dict[str, Any]]) -> tuple[str, list[str]]:
    """The default's paired differences per cell, and the reading lines (worst cells, counts)."""
    body = [[p["cell"], f"{_shown(p.get('best'))} (vs {p.get('best_vs', '–')})",
             f"{_shown(p.get('base'))} (vs {p.get('base_vs', '–')})"] for p in pairs]  # fmt: skip
    text = markdown(["cell", "default − best other non-oracle (points)", "default − max(BC, NBCU) (points)"], body)
    lines = []
    for tag, what in (("best", "the best other non-oracle method"), ("base", "max(BC, NBCU)")):
        have = [p for p in pairs if p.get(tag) is not None]
        if not have:
            continue
        worst = min(have, key=lambda p: p[tag].mean)
        lines.append(f"Worst cell against {what}: {worst['cell']}, {_shown(worst[tag])} (vs {worst[f'{tag}_vs']}).")
        behind = [p["cell"] for p in have if p[tag].se == p[tag].se and p[tag].mean < -p[tag].se]
        lines.append(f"Cells where the default is more than one SE under {what}: {len(behind)} of {len(have)}"
                     + (f" ({', '.join(behind)})." if behind else "."))  # fmt: skip
    return text, lines


#: The selection's candidates and the suite methods whose runs give each one's true score.
CANDIDATE_METHODS = {"labels": "iswbc_labels", "labels@defensive=0.5": "iswbc_defensive", "bc": "bc", "nbcu": "nbcu"}
#: Shorter names of candidates in the selection table.
SHORT = {"labels@defensive=0.5": "labels+nbcu"}


def selection_table(rows: Sequence[dict[str, Any]], cells: Sequence[str]) -> tuple[str, list[str]]:
    """The default's held-out selection per trained cell: what it picked on each seed, whether that
    was the candidate with the best test score on that seed (a hit), the regret (points: the best
    candidate's score minus the picked one's), and each candidate's held-out criterion; and the
    reading lines (hit rate, mean and worst regret). Seeds that lack a candidate's run are left out."""
    by = {(r["cell"], r["method"], int(r["seed"])): r for r in rows}
    body, hits, regrets = [], 0, []
    for cell in cells:
        picks, cell_regret, crit = [], [], {}
        for (c, m, seed), r in sorted(by.items(), key=lambda kv: kv[0][2]):
            sel = r.get("selection") if c == cell and m == DEFAULT else None
            if not sel:
                continue
            chosen = next((k.removeprefix("selected/") for k, v in sel.items()
                           if k.startswith("selected/") and v and k != "selected/select"), None)  # fmt: skip
            cand = [k.split("/")[1] for k in sel if k.startswith("select/") and k.endswith("/logloss")]
            true = {k: points(by[(cell, CANDIDATE_METHODS[k], seed)]) for k in cand
                    if k in CANDIDATE_METHODS and (cell, CANDIDATE_METHODS[k], seed) in by}  # fmt: skip
            for k in cand:
                crit.setdefault(k, []).append(float(sel[f"select/{k}/logloss"]))
            if chosen is None or len(true) < len(cand):
                continue
            best = max(true.values())
            picks.append(SHORT.get(chosen, chosen))
            cell_regret.append(best - true[chosen])
            hits += true[chosen] >= best
            regrets.append(best - true[chosen])
        if not picks:
            continue
        body.append([cell, ", ".join(picks), f"{sum(x == 0 for x in cell_regret)}/{len(picks)}",
                     f"{statistics.fmean(cell_regret):.1f}",
                     ", ".join(f"{SHORT.get(k, k)} {statistics.fmean(v):.2f}" for k, v in crit.items())])  # fmt: skip
    text = markdown(["cell", "picked (per seed)", "hits", "regret (points)", "held-out trusted log-loss"], body)
    lines = [] if not regrets else [
        f"Hit rate {hits} of {len(regrets)} (cell, seed) pairs; regret {statistics.fmean(regrets):.1f} points on "
        f"average, {max(regrets):.1f} at worst."]  # fmt: skip
    return text, lines


def control_table(rows: Sequence[dict[str, Any]], cells: Sequence[str], estimators: Sequence[str]) -> str:
    """Weight-only cells: the weights' quality per cell and estimator, mean ± SE over seeds."""
    groups = group(rows, ("cell", "estimator"))
    body = []
    for cell in cells:
        for e in estimators:
            sel = groups.get((cell, e))
            if sel:
                body.append([cell, e, len(sel),
                             *(_mean_se([float(r[k]) for r in sel if r.get(k) not in (None, "")], digits=2)
                               for _, k in WEIGHT_COLUMNS[:6]),
                             _mean_se([float(r["wall_s"]) for r in sel], digits=0)])  # fmt: skip
    return markdown(["cell", "estimator", "seeds", *(h for h, _ in WEIGHT_COLUMNS[:6]), "fit (s)"], body)


def plot(pairs: Sequence[dict[str, Any]], path: str | Path) -> Path | None:
    """Per cell, the default's paired differences (± SE) to the best other non-oracle method and to max(BC, NBCU)."""
    if not pairs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y = np.arange(len(pairs))
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(pairs) + 1.4))
    for shift, tag, label in ((-0.18, "best", "− best other non-oracle"), (0.18, "base", "− max(BC, NBCU)")):
        m = [p[tag].mean if p.get(tag) else np.nan for p in pairs]
        se = [p[tag].se if p.get(tag) and p[tag].se == p[tag].se else 0.0 for p in pairs]
        ax.barh(y + shift, m, height=0.34, xerr=se, capsize=2, label=label)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(y, [p["cell"] for p in pairs])
    ax.invert_yaxis()
    ax.set_xlabel("default's paired difference (± SE), points of\ntest accuracy or normalised return")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
