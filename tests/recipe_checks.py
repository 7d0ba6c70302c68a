"""Checks every recipe command's test makes: each logger wrote its files, the config round-trips."""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest
import yaml

LOGGERS = ("csv", "tensorboard", "wandb")


def needs(logger: str) -> None:
    """Skip where the logger's package is not installed (the ``tensorboard`` / ``wandb`` extras)."""
    if logger != "csv":
        pytest.importorskip(logger)


def assert_logged(logs: Path, logger: str, name: str, versions: Sequence[str], keys: Sequence[str] = ()) -> None:
    """``logs`` holds one run per version: ``metrics.csv`` with ``keys`` (CSV), event files
    (TensorBoard) or offline W&B runs."""
    if logger == "csv":
        for v in versions:
            with open(logs / name / v / "metrics.csv") as f:
                rows = list(csv.DictReader(f))
            for key in keys:
                assert any(r.get(key) not in (None, "") for r in rows), (v, key)
    elif logger == "tensorboard":
        for v in versions:
            assert list((logs / name / v).glob("events.out.tfevents.*")), v
    else:
        assert len(list((logs / "wandb").glob("offline-run-*"))) == len(versions)


def assert_round_trip(main: Callable[[list[str]], object], out: Path, again: Path, *extra: str) -> None:
    """``main(["--config", out/config.yaml, "--out", again])`` resolves the same config (but ``out``)."""
    first = yaml.safe_load((out / "config.yaml").read_text())
    main(["--config", str(out / "config.yaml"), "--out", str(again), *extra])
    second = yaml.safe_load((again / "config.yaml").read_text())
    assert {k: v for k, v in first.items() if k != "out"} == {k: v for k, v in second.items() if k != "out"}
    assert second["out"] == str(again)
