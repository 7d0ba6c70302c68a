"""One quiet progress view for a grid of runs.

A grid (methods × settings × seeds) shows one bar over its runs, with the run being trained,
elapsed and remaining time, and prints its table at the end; each inner Trainer is silent: no
per-run progress bar, no "GPU available" banner, no logging tip, no "Trainer.fit stopped" line.
``verbose=True`` keeps all of Lightning's output (one bar per run), as a single run shows it::

    with quiet_lightning(verbose), GridProgress(cells, enabled=show) as grid:
        for cell in cells:
            with grid.run(cell):
                trainer = L.Trainer(..., enable_progress_bar=verbose)
                trainer.fit(...)

The bar is ``tqdm``'s, the library Lightning's own progress bar is built on.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import warnings
from collections.abc import Iterator, Sequence

from tqdm.auto import tqdm

#: Loggers whose INFO lines (banners, tips, "fitting the estimator") a quiet grid hides.
LOGGERS = ("lightning", "lightning.pytorch", "lightning.fabric", "lightning_iswbc")
#: Warnings that say nothing about a recipe's own runs.
NOISE = (
    r".*does not have many workers.*",
    r".*isinstance\(treespec, LeafSpec\).*",
    r".*GPU available but not used.*",
    r".*The number of training batches .* is smaller than the logging interval.*",
    r".*`(eval_env|algorithm_name|description)` is set to None.*",  # Minari, on datasets written here
    r".*Experiment logs directory .* exists and is not empty.*",  # a rerun replaces its own run's log
)


@contextlib.contextmanager
def quiet_lightning(verbose: bool = False) -> Iterator[None]:
    """Hide Lightning's INFO output and the warnings in :data:`NOISE` (nothing when ``verbose``).

    Warnings about the user's own setup still show; levels and filters are restored on exit.
    """
    if verbose:
        yield
        return
    saved = {name: logging.getLogger(name).level for name in LOGGERS}
    try:
        for name in LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
        with warnings.catch_warnings():
            for pattern in NOISE:
                warnings.filterwarnings("ignore", message=pattern)
            yield
    finally:
        for name, level in saved.items():
            logging.getLogger(name).setLevel(level)


class GridProgress:
    """One bar over a grid's runs: ``run k/n: <cell>``, elapsed and remaining time.

    Args:
        cells: a label per run, in the order they run.
        enabled: ``False`` shows nothing (``--no-progress``).
        desc: what the bar counts.
    """

    def __init__(self, cells: Sequence[str], enabled: bool = True, desc: str = "runs") -> None:
        self.cells, self.enabled, self.desc = list(cells), enabled, desc
        self.done = 0
        self.bar: tqdm | None = None
        self.last = ""  #: how the last finished run ended, shown after the current one

    def __enter__(self) -> GridProgress:
        self.bar = tqdm(total=len(self.cells), desc=self.desc, unit="run", disable=not self.enabled, dynamic_ncols=True,
                        bar_format="{desc}: {n_fmt}/{total_fmt} |{bar}| {elapsed}<{remaining}{postfix}")  # fmt: skip
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    @contextlib.contextmanager
    def run(self, cell: str) -> Iterator[None]:
        """Mark ``cell`` as the run in progress; it counts as done when the block ends."""
        if self.bar is not None:
            last = f" · last: {self.last}" if self.last else ""
            self.bar.set_postfix_str(f"run {self.done + 1}/{len(self.cells)}: {cell}{last}")
        yield
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)

    def write(self, line: str) -> None:
        """Print a line (to stdout) above the bar without breaking it; a plain print when there is none."""
        tqdm.write(line)
        sys.stdout.flush()  # a grid's log file gets each line as its run ends
