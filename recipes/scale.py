"""Weights for millions of samples: seconds and peak memory per stage, at 10⁵, 10⁶ and 10⁷.

A union of ``n`` supplementary samples (64-d float32 features and an integer label, written
to ``.npy`` files and memory-mapped, so the 10⁷ case reads 2.6 GB from disk instead of holding
copies) and 1 000 trusted ones goes through what a user runs:

1. ``make_union`` (above 1 GiB the union indexes the memory-mapped arrays in place);
2. ``fit_weights`` with the paper's discriminator (``PaperDiscriminator``, 300 steps of a
   64-64 MLP: a fixed cost, as the callback's ``pretrain`` schedule fits it) and the union-wide
   weights by batched inference (one pass over every sample, linear in ``n``), timed apart; or,
   with ``--estimator auto`` (or any name ``make_estimator`` reads), that estimator's whole fit;
3. one epoch of ``ImportanceWeightedSampler`` draws (``n`` indices by inverse CDF).

A last row draws from 2²⁴ + 1 weights, beyond ``torch.multinomial``'s limit of 2²⁴
categories, which the same call shows failing. Run::

    python -m recipes.scale --sizes 100000,1000000,10000000 --out runs/scale
    python -m recipes.scale --sizes 10000000 --estimator auto --out runs/scale_auto

Peak memory is the process's peak resident set (``VmHWM``, reset before each stage where the
kernel allows it); memory-mapped pages that were read count in it.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lightning_iswbc import (
    ImportanceWeightedSampler,
    OneHotEmbedding,
    PaperDiscriminator,
    TensorDictDataset,
    fit_weights,
    make_union,
)
from lightning_iswbc.estimators import FitContext

DIM, N_TRUSTED, CHUNK = 64, 1000, 1 << 20


def _reset_peak() -> None:
    with contextlib.suppress(OSError):  # Linux only: reset the peak resident set
        Path("/proc/self/clear_refs").write_text("5")


def _peak_mb() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def write_data(folder: Path, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``x.npy`` ``[n, 64]`` float32 and ``y.npy`` ``[n]`` int64 (label = [x₀ > 0], 30% flipped),
    written chunk by chunk and opened memory-mapped."""
    folder.mkdir(parents=True, exist_ok=True)
    xp, yp = folder / f"x_{n}.npy", folder / f"y_{n}.npy"
    if not (xp.is_file() and yp.is_file()):
        rng = np.random.default_rng(seed)
        x = np.lib.format.open_memmap(xp.with_suffix(".tmp.npy"), mode="w+", dtype=np.float32, shape=(n, DIM))
        y = np.lib.format.open_memmap(yp.with_suffix(".tmp.npy"), mode="w+", dtype=np.int64, shape=(n,))
        for lo in range(0, n, CHUNK):
            hi = min(n, lo + CHUNK)
            x[lo:hi] = rng.standard_normal((hi - lo, DIM), dtype=np.float32)
            flip = rng.random(hi - lo) < 0.3
            y[lo:hi] = (x[lo:hi, 0] > 0).astype(np.int64) ^ flip
        x.flush()
        y.flush()
        del x, y
        xp.with_suffix(".tmp.npy").rename(xp)
        yp.with_suffix(".tmp.npy").rename(yp)
    return np.load(xp, mmap_mode="r+"), np.load(yp, mmap_mode="r+")


def measure(n: int, folder: Path, estimator: str = "paper") -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []

    def stage(name: str, fn: Any) -> Any:
        _reset_peak()
        t0 = time.perf_counter()
        out = fn()
        rows.append({"n": n, "stage": name, "seconds": round(time.perf_counter() - t0, 2),
                     "peak_rss_mb": round(_peak_mb())})  # fmt: skip
        print(f"n={n:>9} {name:<34} {rows[-1]['seconds']:>8.2f} s  peak {rows[-1]['peak_rss_mb']:>7} MB", flush=True)
        return out

    x, y = stage("write + memory-map the data", lambda: write_data(folder, n))
    g = torch.Generator().manual_seed(1)
    xe = torch.randn(N_TRUSTED, DIM, generator=g)
    # A dataset, not the dict: fit_weights given a ready union counts a dict's keys as its samples.
    trusted = TensorDictDataset({"x": xe, "y": (xe[:, 0] > 0).long()})
    union = stage("make_union", lambda: make_union(trusted, TensorDictDataset({"x": torch.from_numpy(x),
                                                                               "y": torch.from_numpy(y)})))
    keys = {"input_key": "x", "target_key": "y", "target_embedding": OneHotEmbedding(2), "inference_batch_size": 65536}
    if estimator == "paper":
        est = PaperDiscriminator(steps=300, hidden_sizes=(64, 64), batch_size=256)
        result = stage("fit + union-wide weights", lambda: fit_weights(trusted, union, est, **keys))
        ctx = FitContext(union, expert=trusted, **keys)
        stage("union-wide weights alone (one pass)", lambda: est.union_logits(ctx))
    else:
        result = stage(f"fit_weights, estimator={estimator!r}", lambda: fit_weights(trusted, union, estimator, **keys))
        picked = sorted(k.removeprefix("disc/selected/") for k, v in result.diagnostics.items()
                        if k.startswith("disc/selected/") and v)  # fmt: skip
        if picked:
            print(f"n={n:>9} picked: {', '.join(picked)}", flush=True)
    w = result.weights
    assert len(w) == len(union)
    sampler = ImportanceWeightedSampler(w, num_samples=len(union), seed=0)
    draws = stage("one epoch of sampler draws", lambda: list(sampler))
    assert len(draws) == len(union)
    return rows


def beyond_multinomial() -> list[dict[str, Any]]:
    n = (1 << 24) + 1
    w = torch.ones(n)
    try:
        torch.multinomial(w, 10, replacement=True)
        multinomial = "ok"
    except RuntimeError as err:
        multinomial = f"fails: {str(err).splitlines()[0]}"
    t0 = time.perf_counter()
    draws = list(ImportanceWeightedSampler(w, num_samples=1_000_000, seed=0))
    seconds = time.perf_counter() - t0
    assert max(draws) < n
    print(f"2^24+1 weights: ImportanceWeightedSampler 10^6 draws in {seconds:.2f} s; torch.multinomial {multinomial}")
    return [{"n": n, "stage": f"10⁶ sampler draws from 2²⁴+1 weights (torch.multinomial {multinomial})",
             "seconds": round(seconds, 2), "peak_rss_mb": round(_peak_mb())}]  # fmt: skip


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="100000,1000000,10000000")
    p.add_argument("--data-dir", type=Path, default=Path("runs/scale/data"), help="where the .npy files go")
    p.add_argument("--out", type=Path, default=Path("runs/scale"))
    p.add_argument("--skip-multinomial", action="store_true", help="skip the 2²⁴+1 row")
    p.add_argument("--estimator", default="paper", help="'paper' (fit and one pass timed apart) or any estimator "
                   "name make_estimator reads, e.g. 'auto', timed as one fit")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if a.estimator != "paper":
        from lightning_iswbc.estimators import make_estimator

        try:
            make_estimator(a.estimator)
        except (TypeError, ValueError) as err:
            p.error(str(err))
    rows = [r for n in (int(s) for s in a.sizes.split(",")) for r in measure(n, a.data_dir, a.estimator)]
    if not a.skip_multinomial:
        rows += beyond_multinomial()
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    md = ["| n | stage | seconds | peak RSS (MB) |", "|---|---|---|---|"]
    md += [f"| {r['n']:,} | {r['stage']} | {r['seconds']} | {r['peak_rss_mb']} |" for r in rows]
    (a.out / "results.md").write_text("\n".join(md) + "\n")
    print("\n".join(md) + f"\n\nwritten: {a.out / 'results.csv'}, {a.out / 'results.md'}")
    return rows


if __name__ == "__main__":
    main()
