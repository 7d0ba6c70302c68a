"""One results writer for every recipe: ``results.csv``, Markdown tables of mean ± std, the paper's column.

::

    write_csv(out / "results.csv", rows, COLUMNS)
    md = summary(rows, by=("env", "setting", "method"),
                 columns=[count(), Stat("return", "return", digits=0), Stat("normalised (%)", "normalized_score", scale=100),
                          paper_column("paper", paper_cell)])
    write_markdown(out / "results.md", md)

``summary`` groups the rows by some keys (one table row per group, in first-seen order
unless ``order`` says otherwise) and reduces each column over the group's rows (the seeds);
``pivot`` puts one key across the columns (a game, a trusted domain).
"""

from __future__ import annotations

import csv
import math
import os
import statistics
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Any

__all__ = [
    "Column",
    "Paired",
    "PairedReport",
    "Stat",
    "count",
    "group",
    "markdown",
    "mean_std",
    "paired",
    "paired_report",
    "paper_column",
    "pivot",
    "read_csv",
    "summary",
    "write_csv",
    "write_markdown",
]


def _floats(values: Iterable[Any]) -> list[float]:
    out = []
    for v in values:
        if v in (None, ""):
            continue
        x = float(v)
        if not math.isnan(x):
            out.append(x)
    return out


def mean_std(values: Iterable[Any], digits: int = 1, scale: float = 1.0, ddof: int = 0, count: bool = False) -> str:
    """``"mean ± std"`` of the values (blank and NaN ones left out; ``"–"`` when none is left).

    Args:
        values: numbers or numeric strings (a CSV's cells).
        digits: decimals of both numbers.
        scale: multiply first (100: a fraction as %).
        ddof: 0 for the population std (numpy's default), 1 for the sample std.
        count: append ``(n=k)``.
    """
    xs = [scale * x for x in _floats(values)]
    if not xs:
        return "–"
    mu = statistics.fmean(xs)
    sd = (statistics.pstdev(xs) if ddof == 0 else statistics.stdev(xs)) if len(xs) > ddof else 0.0
    return f"{mu:.{digits}f} ± {sd:.{digits}f}" + (f" (n={len(xs)})" if count else "")


@dataclass(frozen=True)
class Stat:
    """A column of a summary: ``header``, reduced over a group's rows from each row's ``key``.

    Attributes:
        header: the column's title.
        key: the row field it reads.
        digits, scale, ddof: as :func:`mean_std`.
        mean: a format spec (``".3g"``): print the mean alone, so formatted.
        count: append ``(n=k)``.
    """

    header: str
    key: str
    digits: int = 1
    scale: float = 1.0
    ddof: int = 0
    mean: str = ""
    count: bool = False

    def cell(self, key: tuple[Any, ...], rows: Sequence[dict[str, Any]]) -> str:
        xs = _floats(r.get(self.key) for r in rows)
        if self.mean:
            return format(self.scale * statistics.fmean(xs), self.mean) if xs else "–"
        return mean_std(xs, self.digits, self.scale, self.ddof, self.count)


@dataclass(frozen=True)
class Column:
    """A column of a summary computed from the group's key and rows: the paper's number, a count.

    Attributes:
        header: the column's title.
        fn: ``fn(group_key, rows) -> str``.
    """

    header: str
    fn: Callable[[tuple[Any, ...], Sequence[dict[str, Any]]], str]

    def cell(self, key: tuple[Any, ...], rows: Sequence[dict[str, Any]]) -> str:
        return self.fn(key, rows)


def count(header: str = "seeds") -> Column:
    """A column with the number of runs in each group."""
    return Column(header, lambda key, rows: str(len(rows)))


def paper_column(header: str, fn: Callable[..., str]) -> Column:
    """The paper's column: ``fn(*group_key) -> str`` (``''`` where the paper has no such cell)."""
    return Column(header, lambda key, rows: fn(*key))


def group(rows: Iterable[dict[str, Any]], by: Sequence[str]) -> dict[tuple[Any, ...], list[dict[str, Any]]]:
    """Rows by the values of ``by``, in first-seen order."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in by), []).append(r)
    return groups


def markdown(header: Sequence[str], body: Iterable[Sequence[Any]]) -> str:
    """A Markdown table."""
    def line(cells: Sequence[Any]) -> str:
        return "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"

    return "\n".join([line(header), "|" + "---|" * len(header), *(line(r) for r in body)])


def summary(rows: Sequence[dict[str, Any]], by: Sequence[str], columns: Sequence[Stat | Column],
            order: Callable[[tuple], Any] | None = None, headers: Sequence[str] | None = None) -> str:  # fmt: skip
    """One row per group of ``by``: the group's keys, then each column over the group's rows.

    Args:
        rows: one per run.
        by: keys of a group (its first columns).
        columns: :class:`Stat` (mean ± std over the group), :class:`Column` (:func:`paper_column`, :func:`count`).
        order: sort key of the groups (default: first seen).
        headers: titles of the ``by`` columns (default: the keys).
    """
    groups = group(rows, by)
    keys = sorted(groups, key=order) if order else list(groups)
    header = [*(headers or by), *(c.header for c in columns)]
    return markdown(header, [[*k, *(c.cell(k, groups[k]) for c in columns)] for k in keys])


def pivot(rows: Sequence[dict[str, Any]], by: Sequence[str], across: str, stat: Stat, columns: Sequence[Any] | None = None,
          extra: Sequence[tuple[str, Callable[[tuple, dict[Any, list[dict[str, Any]]]], str]]] = (),
          order: Callable[[tuple], Any] | None = None, headers: Sequence[str] | None = None,
          leading: Sequence[Sequence[str]] = ()) -> str:  # fmt: skip
    """One row per group of ``by``, one column per value of ``across``, each cell ``stat`` over its rows.

    Args:
        extra: trailing columns ``(header, fn(group_key, {across value: rows}) -> str)`` (an average, say).
        columns: the values of ``across`` in column order (default: sorted).
        leading: rows to put first, already formatted (reference scores).
    """
    cols = list(columns) if columns is not None else sorted({r[across] for r in rows})
    groups = group(rows, by)
    keys = sorted(groups, key=order) if order else list(groups)
    body = [list(r) for r in leading]
    for k in keys:
        cells = {c: [r for r in groups[k] if r[across] == c] for c in cols}
        body.append([*k, *(stat.cell(k, cells[c]) for c in cols), *(fn(k, cells) for _, fn in extra)])
    return markdown([*(headers or by), *map(str, cols), *(h for h, _ in extra)], body)


@dataclass(frozen=True)
class Paired:
    """One arm's paired difference to another over the units (seeds) both ran.

    Attributes:
        mean: the mean of ``arm − reference`` over the shared units.
        se: its standard error (sample std of the differences / √n; NaN for fewer than 2 units).
        n: the number of shared units.
    """

    mean: float
    se: float
    n: int

    @property
    def z(self) -> float:
        """``mean / se`` (NaN where the standard error is NaN; ±inf where it is 0 and the mean is not)."""
        if math.isnan(self.se):
            return math.nan
        if self.se == 0:
            return 0.0 if self.mean == 0 else math.copysign(math.inf, self.mean)
        return self.mean / self.se

    def format(self, digits: int = 1, apart: float = 2.0) -> str:
        """``"+1.2 ± 0.4"``, with `` *`` where it is more than ``apart`` standard errors; ``(1 seed)`` for one unit."""
        text = f"{self.mean:+.{digits}f}"
        if self.n < 2:
            return text + f" ({self.n} seed)"
        return text + f" ± {self.se:.{digits}f}" + (" *" if abs(self.z) > apart else "")


def paired(rows: Sequence[dict[str, Any]], arm: str, a: Any, b: Any, value: str, unit: str = "seed") -> Paired | None:
    """The paired difference ``a − b`` of ``value`` between two arms (values of the field ``arm``, e.g. two
    methods) over the ``unit`` values (seeds) both have a number for; ``None`` when they share none.
    The rows should be one group already (one game and setting, say)."""
    def by_unit(name: Any) -> dict[Any, float]:
        return {r[unit]: float(r[value]) for r in rows if r[arm] == name and _floats([r.get(value)])}

    xa, xb = by_unit(a), by_unit(b)
    shared = [u for u in xa if u in xb]
    if not shared:
        return None
    diffs = [xa[u] - xb[u] for u in shared]
    se = statistics.stdev(diffs) / math.sqrt(len(diffs)) if len(diffs) > 1 else math.nan
    return Paired(statistics.fmean(diffs), se, len(diffs))


@dataclass(frozen=True)
class PairedReport:
    """What :func:`paired_report` found.

    Attributes:
        table: Markdown, one row per group and arm: mean ± sample std, ``− best``, ``− <reference>``.
        apart: every pair of arms of a group more than ``apart`` standard errors apart, as text.
        above_reference, below_reference: the arms more than ``apart`` standard errors above / below the
            reference of their group, as text.
    """

    table: str
    apart: list[str]
    above_reference: list[str]
    below_reference: list[str]


def paired_report(rows: Sequence[dict[str, Any]], by: Sequence[str], arm: str, value: str, order: Sequence[Any],
                  reference: Any = None, digits: int = 1, apart: float = 2.0, unit: str = "seed") -> PairedReport:  # fmt: skip
    """The arms of every group (a cell: environment and setting) paired over the units (seeds): each arm's
    mean ± sample std, its :func:`paired` difference to the group's best arm and, where the group has
    ``reference`` (the oracle), to it, ± standard error, ``*`` beyond ``apart`` of them.

    Args:
        by: the keys of a group (its first columns).
        arm: the field that tells the compared runs apart (``method``); ``order``: its values in table order.
        value: the number compared (``score``, ``return``).
    """
    body: list[list[Any]] = []
    told, above, below = [], [], []

    def shown(p: Paired | None) -> str:
        return "–" if p is None else p.format(digits, apart)

    for key, sel in group(rows, by).items():
        arms = [a for a in order if any(r[arm] == a for r in sel)]
        means = {a: statistics.fmean(_floats(r.get(value) for r in sel if r[arm] == a) or [math.nan]) for a in arms}
        arms = [a for a in arms if not math.isnan(means[a])]
        if not arms:
            continue
        best = max(arms, key=lambda a: means[a])
        cell = " ".join(map(str, key))
        for a in arms:
            vs_best = "best" if a == best else shown(paired(sel, arm, a, best, value, unit))
            has_ref = reference in arms and a != reference
            p = paired(sel, arm, a, reference, value, unit) if has_ref else None
            body.append([*key, a, mean_std([r.get(value) for r in sel if r[arm] == a], digits, ddof=1), vs_best,
                         shown(p) if has_ref else ""])  # fmt: skip
            if p is not None and abs(p.z) > apart:
                (above if p.mean > 0 else below).append(f"{cell}: {a} {p.format(digits, apart)}")
        for a, b in combinations(arms, 2):
            p = paired(sel, arm, a, b, value, unit)
            if p is not None and abs(p.z) > apart:
                hi, lo = (a, b) if p.mean > 0 else (b, a)
                told.append(f"{cell}: {hi} over {lo} by {abs(p.mean):.{digits}f} ± {p.se:.{digits}f} ({abs(p.z):.1f} SE)")
    header = [*by, arm, f"{value} (mean ± sample std)", "− best", f"− {reference}" if reference is not None else ""]
    return PairedReport(markdown(header, body), told, above, below)


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """Rows of a CSV file (empty when there is none)."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def write_csv(path: str | Path, rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> Path:
    """Write ``rows`` atomically; columns: ``columns``, else every scalar key in first-seen order
    (lists and mappings, such as learning curves, stay in the per-run files)."""
    path = Path(path)
    if columns is None:
        columns = list(dict.fromkeys(k for r in rows for k, v in r.items() if not isinstance(v, (list, dict, tuple))))
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in columns})
    os.replace(tmp, path)
    return path


def write_markdown(path: str | Path, text: str) -> Path:
    """Write a Markdown report (with a final newline)."""
    path = Path(path)
    path.write_text(text if text.endswith("\n") else text + "\n")
    return path
