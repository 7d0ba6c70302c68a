"""One ``--logger`` for every recipe: Lightning's CSV, TensorBoard or W&B logger, or none.

Each run gets its own logger (``save_dir/<name>/<version>``), so the callbacks' metrics
(``disc/*``, ``weights/*``), the learner's loss and the run's final scores reach it, and
:func:`finish` adds the run's weight histogram where the backend draws one
(TensorBoard ``add_histogram``, ``wandb.Histogram``; the CSV logger gets the summary only)::

    logger = make_logger(args.logger, out / "logs", name="digits", version="symmetric_0.4-iswbc-s0")
    trainer = L.Trainer(logger=logger, ...)
    ...
    finish(logger, {"test/accuracy": acc}, weights=callback.weights)

W&B runs offline unless ``WANDB_MODE`` says otherwise (nothing leaves the machine; ``wandb
sync`` uploads later). TensorBoard needs the ``tensorboard`` extra, W&B the ``wandb`` extra.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger, WandbLogger
from torch import Tensor

KINDS = ("csv", "tensorboard", "wandb", "none")


def make_logger(kind: str, save_dir: str | Path, name: str, version: str) -> Logger | bool:
    """A fresh logger for one run, or ``False`` (Lightning's "no logger") for ``none``."""
    save_dir = str(save_dir)
    if kind == "none":
        return False
    if kind == "csv":
        return CSVLogger(save_dir, name=name, version=version)
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ImportError("--logger tensorboard needs TensorBoard: pip install -e '.[tensorboard]'") from None
        return TensorBoardLogger(save_dir, name=name, version=version, default_hp_metric=False)
    if kind == "wandb":
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ImportError("--logger wandb needs W&B: pip install -e '.[wandb]'") from None
        os.environ.setdefault("WANDB_MODE", "offline")
        os.environ.setdefault("WANDB_SILENT", "true")
        Path(save_dir).mkdir(parents=True, exist_ok=True)
        return WandbLogger(name=version, project=name, save_dir=save_dir, group=name)
    raise ValueError(f"--logger should be one of {', '.join(KINDS)}, got {kind!r}")


def finish(logger: Logger | bool, metrics: dict[str, float], step: int | None = None, weights: Tensor | None = None) -> None:
    """Log a run's final ``metrics`` (and its weight histogram), then close the logger."""
    if not isinstance(logger, Logger):
        return
    logger.log_metrics(metrics, step=step)
    if weights is not None:
        w = weights.detach().float().cpu()
        if isinstance(logger, TensorBoardLogger):
            logger.experiment.add_histogram("weights/histogram", w, global_step=step or 0)
        elif isinstance(logger, WandbLogger):
            import wandb

            logger.experiment.log({"weights/histogram": wandb.Histogram(w.numpy())})
    logger.finalize("success")
    if isinstance(logger, WandbLogger):
        logger.experiment.finish()


def describe(kind: str, save_dir: str | Path) -> str:
    """Where a grid's logs went, for its last line."""
    where: dict[str, Any] = {"csv": "metrics.csv per run", "tensorboard": "`tensorboard --logdir` it",
                             "wandb": "offline W&B runs; `wandb sync` uploads them"}  # fmt: skip
    return "" if kind == "none" else f"logs ({kind}): {save_dir} ({where[kind]})"
