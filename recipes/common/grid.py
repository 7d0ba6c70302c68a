"""One grid runner for every recipe: resume, refusal to mix arguments, ``--jobs N``, one quiet view.

A grid is a list of :class:`Cell`: a name (its result file), a label (its line on the
progress bar), the arguments of the recipe's run function, and the settings its result depends
on. Each finished run is written atomically, by the process that ran it, to
``<out>/runs/<name>.json`` (the run's row plus its ``settings``)::

    cells = [Cell(f"{c.env}_{c.method}_s{c.seed}", f"{c.env} {c.method} s{c.seed}", (c,), settings(c)) for c in cfgs]
    rows = run_grid(cells, run, out, jobs=2, line=lambda row: f"return {row['return']:.0f}")

Resumable: a cell whose file exists is not run again, so a killed grid continues where it
stopped and several grids may share one folder; a finished cell made with other settings
(e.g. other ``--steps``) stops the grid before anything runs, with the settings that differ.
``run`` is a module-level function (``--jobs`` > 1 runs it in fresh ``spawn`` processes).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from recipes.common.progress import GridProgress, quiet_lightning

__all__ = ["Cell", "MixedGridError", "load_runs", "run_grid", "run_single"]


class MixedGridError(SystemExit):
    """A finished run in the output folder was made with other settings than this grid's."""


@dataclass
class Cell:
    """One run of a grid.

    Attributes:
        name: file stem of its result (``<out>/runs/<name>.json``); unique in the grid.
        label: what the progress bar and the log line call it.
        args: positional arguments of the run function (picklable).
        settings: everything its result depends on (JSON-able), checked on resume.
        cost: its expected run time relative to the grid's other cells; with ``jobs`` > 1 the
            costliest start first (longest first: no long run left to start last, alone). It
            orders the runs only: results and their order do not depend on it.
    """

    name: str
    label: str
    args: tuple[Any, ...]
    settings: dict[str, Any] = field(default_factory=dict)
    cost: float = 1.0


def _path(out: Path, cell: Cell) -> Path:
    return out / "runs" / f"{cell.name}.json"


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def load_runs(out: str | Path) -> list[dict[str, Any]]:
    """Every finished run's row in ``<out>/runs`` (by file name)."""
    return [json.loads(p.read_text()) for p in sorted((Path(out) / "runs").glob("*.json"))]


def _work(fn: Callable[..., dict[str, Any]], args: tuple[Any, ...], settings: dict[str, Any], path: str,
          verbose: bool) -> dict[str, Any]:  # fmt: skip
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with quiet_lightning(verbose):
        row = fn(*args)
    row["settings"] = settings  # what a resumed grid checks its finished runs against
    tmp = Path(path + ".tmp")
    tmp.write_text(json.dumps(row, default=str))
    tmp.replace(path)  # atomic: a half-written run never counts as done
    return row


def _call(fn: Callable[..., Any], *args: Any) -> tuple[bool, Any]:
    """``(True, fn(*args))``, or ``(False, error)``: one broken cell should not lose the grid."""
    try:
        return True, fn(*args)
    except Exception as err:
        return False, f"{type(err).__name__}: {err}"


def pending(cells: Sequence[Cell], out: Path, legacy: dict[str, Any] | None = None) -> list[Cell]:
    """The cells without a result; raises :class:`MixedGridError` if a finished one differs.

    A setting a finished run does not record is not compared, at any depth of nested settings (so
    adding a field whose default keeps the old behaviour does not stop old grids), unless ``legacy`` says what runs made
    before it had: ``{"refine": "weighted"}`` when a new field's default changed the behaviour."""
    todo = []
    legacy = _jsonable(legacy or {})
    for c in cells:
        path = _path(out, c)
        if not path.exists():
            todo.append(c)
            continue
        saved = json.loads(path.read_text())
        done = saved.get("settings", saved.get("config", {}))  # "config": the MuJoCo grid's files before this runner
        done = {**legacy, **done}
        want = _jsonable(c.settings)
        diff = [k for k, v in want.items() if k in done and _differs(done[k], v)]
        if diff:
            raise MixedGridError(f"{path} was run with other settings ({', '.join(f'{k}={done[k]!r}' for k in diff)}) "
                                 f"than this grid's ({', '.join(f'{k}={want[k]!r}' for k in diff)}); "
                                 "pass the same arguments, or use another --out for these")  # fmt: skip
    return todo


def _differs(done: Any, want: Any) -> bool:
    """Whether a finished run's setting differs from the grid's; inside nested settings (a
    recipe's ``train`` config, say) a key the finished run does not record is not compared either."""
    if isinstance(done, dict) and isinstance(want, dict):
        return any(k in done and _differs(done[k], v) for k, v in want.items())
    return bool(done != want)


@contextlib.contextmanager
def _terminate_raises() -> Iterator[None]:
    """SIGTERM raises ``SystemExit`` while a process pool runs, so the pool's ``__exit__`` stops its
    workers: the default action kills this process at once and leaves them running (orphans that
    go on writing into the same run's files as a rerun)."""
    if threading.current_thread() is not threading.main_thread():  # signal handlers: main thread only
        yield
        return

    def stop(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        if previous is not None:  # None: a handler not installed from Python, which cannot be put back
            signal.signal(signal.SIGTERM, previous)


def run_grid(cells: Sequence[Cell], fn: Callable[..., dict[str, Any]], out: str | Path, *, jobs: int = 1,
             progress: bool = True, verbose: bool = False, line: Callable[[dict[str, Any]], str] | None = None,
             legacy: dict[str, Any] | None = None) -> tuple[list[dict[str, Any]], int]:  # fmt: skip
    """Run the cells not yet done under ``out`` and return (every cell's row, failures).

    Args:
        cells: the grid, in the order to run it (seed-major keeps a stopped grid balanced).
        fn: ``fn(*cell.args) -> row`` (a dict, JSON-able).
        out: output folder; results go to ``out/runs``.
        jobs: runs at a time, one ``spawn`` process each (1: in this process, no start-up cost).
        progress: one bar over the runs, which shows how the last one ended; a line per finished run
            where stdout is not a terminal (a log file) or without the bar.
        verbose: Lightning's own output for every run.
        line: what to say about a finished run, after its label.
        legacy: what finished runs that predate a setting had (see :func:`pending`).

    Returns:
        The rows of every cell with a result (old ones included) in cell order, and how many
        runs failed (their errors were printed; the rest of the grid still ran).
    """
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    names = [c.name for c in cells]
    if len(set(names)) != len(names):
        raise ValueError("two cells of the grid have the same name")
    todo = pending(cells, out, legacy)
    print(f"{len(todo)} runs to do, {len(cells) - len(todo)} done already ({jobs} at a time)", flush=True)
    failed = 0
    if todo:
        with GridProgress([c.label for c in todo], enabled=progress) as bar:
            # On a terminal the bar says how the last run ended; a log file (or --no-progress) gets a line per run.
            lines = not (progress and sys.stdout.isatty())

            def show(c: Cell, ok: bool, res: Any) -> None:
                nonlocal failed
                failed += not ok
                said = f"{c.label}: {line(res) if line else 'done'}" if ok else f"{c.label}: FAILED {res}"
                if lines or not ok:
                    bar.write(said)
                else:
                    bar.last = said

            if jobs <= 1:
                for c in todo:
                    with bar.run(c.label):
                        show(c, *_call(_work, fn, c.args, c.settings, str(_path(out, c)), verbose))
            else:
                todo = sorted(todo, key=lambda c: -c.cost)  # stable: equal costs keep the grid's order
                ctx = mp.get_context("spawn")
                with _terminate_raises(), ctx.Pool(jobs, maxtasksperchild=1) as pool:
                    handles = [pool.apply_async(_work, (fn, c.args, c.settings, str(_path(out, c)), verbose)) for c in todo]
                    for c, h in zip(todo, handles):
                        with bar.run(c.label):  # runs finish in about this order
                            show(c, *_call(h.get))
    rows = [json.loads(p.read_text()) for c in cells if (p := _path(out, c)).exists()]
    return rows, failed


def run_single(description: str | None, config: type, fn: Callable[..., dict[str, Any]], name: Callable[[Any], str],
               argv: Sequence[str] | None = None, out: str = "runs/train", skip: Sequence[str] = ("extra",)
               ) -> dict[str, Any]:  # fmt: skip
    """The command of one run: flags from ``config``, then ``fn(cfg, logger=..., log_dir=<out>/logs)``.

    Writes ``<out>/<name(cfg)>.json`` (the run's result) and ``<out>/config.yaml`` (rerun it with
    ``--config``); prints the result's scalars. Lightning's progress bar stays: one long run.
    """
    from recipes.common.cli import CLI, GridOptions
    from recipes.common.loggers import describe

    cli = CLI(description)
    cli.add(config, skip=skip)
    cli.add(GridOptions, skip=("jobs", "progress", "verbose"), defaults={"out": out})
    args = cli.parse(argv)
    cfg, opts = args.make(config), args.make(GridOptions)
    folder = Path(opts.out)
    cli.save(folder / "config.yaml", args)
    res = fn(cfg, logger=opts.logger, log_dir=folder / "logs")
    path = folder / f"{name(cfg)}.json"
    path.write_text(json.dumps(res, default=str))
    print(json.dumps({k: v for k, v in res.items() if not isinstance(v, (list, dict))}, indent=1))
    logs = describe(opts.logger, folder / "logs")
    print(f"written: {path}, {folder / 'config.yaml'}" + (f"\n{logs}" if logs else ""))
    return res
