"""``ImportanceWeightedSampler``: draw union indices with probability proportional to w."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Sampler

__all__ = ["ImportanceWeightedSampler", "SeededShuffleSampler"]


class ImportanceWeightedSampler(Sampler[int]):
    """Draws indices ``i`` with probability ``w_i / sum(w)``, with replacement.

    Resampling by the importance weights has the same expectation as weighting the loss
    by them (Eq. 3), with a lower-variance gradient when the weights are skewed.

    The draw of an epoch is a pure function of ``(seed, epoch, weights)``. That is what
    makes it right under DDP: Lightning wraps a custom sampler so that every rank calls
    ``list(sampler)`` and keeps its own shard; since every rank holds the same weights
    (the callbacks all-gather them) and Lightning forwards ``set_epoch``, every rank draws
    the same sequence and the shards are disjoint pieces of one global draw. It also makes
    resume exact: nothing but ``epoch`` and the weights needs saving.

    Args:
        weights: 1-D non-negative finite weights, one per dataset index (need not sum to 1).
        num_samples: indices drawn per epoch. ``None`` draws forever (for step-based
            training on one process); such a sampler has no length and cannot be sharded
            under DDP.
        seed: base seed of the draws.

    Raises:
        ValueError: on weights that are not 1-D, negative, non-finite or all zero, or a
            ``num_samples`` that is not a positive integer.

    Example:
        >>> s = ImportanceWeightedSampler(torch.tensor([0.0, 1.0, 3.0]), num_samples=8, seed=0)
        >>> draw = list(s)
        >>> len(draw), 0 in draw, draw == list(s)
        (8, False, True)
        >>> s.set_epoch(1)
        >>> list(s) == draw
        False
    """

    def __init__(self, weights: Tensor | Sequence[float], num_samples: int | None, seed: int = 0) -> None:
        if num_samples is not None and (not isinstance(num_samples, int) or isinstance(num_samples, bool) or num_samples <= 0):
            raise ValueError(f"`num_samples` should be a positive integer or None, got {num_samples!r}")
        self.num_samples = num_samples
        self.seed = int(seed)
        self.epoch = 0
        self._cdf = torch.empty(0, dtype=torch.float64)
        self.weights = torch.empty(0, dtype=torch.float64)
        self.set_weights(weights)

    def set_weights(self, weights: Tensor | Sequence[float]) -> None:
        """Replace the weights (between epochs); the length may not change."""
        w = torch.as_tensor(weights, dtype=torch.float64).detach().cpu()
        if w.ndim != 1:
            raise ValueError(f"weights should be 1-D, got shape {tuple(w.shape)}")
        if len(self.weights) and len(w) != len(self.weights):
            raise ValueError(f"expected {len(self.weights)} weights (one per index), got {len(w)}")
        if not torch.isfinite(w).all():
            raise ValueError("weights contain NaN or inf")
        if (w < 0).any():
            raise ValueError("weights should be non-negative")
        if not (w > 0).any():
            raise ValueError(
                "every weight is zero: the sampler would have nothing to draw; lower the "
                "clipping threshold (`clip_min`/`delta`) that zeroed them"
            )
        self.weights = w
        self._cdf = torch.cumsum(w, 0)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's draw (Lightning calls this before each epoch)."""
        self.epoch = int(epoch)

    def _generator(self, chunk: int = 0) -> torch.Generator:
        # A hash of (seed, epoch, chunk), so that seed 0 epoch 1 differs from seed 1 epoch 0.
        state = np.random.SeedSequence([self.seed, self.epoch, chunk]).generate_state(2, dtype=np.uint32)
        return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))

    def _draw(self, n: int, g: torch.Generator) -> Tensor:
        # Inverse-CDF sampling: exact for any number of categories (torch.multinomial
        # is limited to 2**24 of them).
        u = torch.rand(n, generator=g, dtype=torch.float64) * self._cdf[-1]
        return torch.searchsorted(self._cdf, u, right=True).clamp_(max=len(self._cdf) - 1)

    def __iter__(self) -> Iterator[int]:
        if self.num_samples is not None:
            yield from self._draw(self.num_samples, self._generator()).tolist()
            return
        chunk = 0
        while True:
            yield from self._draw(65536, self._generator(chunk)).tolist()
            chunk += 1

    def __len__(self) -> int:
        if self.num_samples is None:
            raise TypeError(
                "ImportanceWeightedSampler(num_samples=None) draws forever and has no length; "
                "under DDP each rank must shard a finite draw: pass num_samples=<draws per epoch>"
            )
        return self.num_samples

    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.weights.clone(), "epoch": self.epoch, "seed": self.seed, "num_samples": self.num_samples}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.seed, self.num_samples = int(state["seed"]), state["num_samples"]
        self.weights = torch.empty(0, dtype=torch.float64)
        self.set_weights(state["weights"])
        self.set_epoch(state["epoch"])


class SeededShuffleSampler(Sampler[int]):
    """A fresh permutation of ``range(n)`` every epoch, a pure function of ``(seed, epoch)``.

    Use it instead of ``shuffle=True`` when a resumed run must reproduce the uninterrupted one:
    Lightning's default ``RandomSampler`` draws from the global RNG, whose state a checkpoint
    does not restore, so after a resume the batches (and with them the joint schedule's weights
    and the learner's parameters) differ. Lightning calls :meth:`set_epoch` before each epoch;
    under DDP it wraps the sampler so that every rank shards the same permutation.

    Args:
        n: dataset length.
        seed: base seed.

    Example:
        >>> s = SeededShuffleSampler(5, seed=0)
        >>> sorted(s) == list(range(5)), list(s) == list(s)
        (True, True)
    """

    def __init__(self, n: int, seed: int = 0) -> None:
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"`n` should be a positive integer (the dataset length), got {n!r}")
        self.n, self.seed, self.epoch = n, int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[int]:
        state = np.random.SeedSequence([self.seed, self.epoch, 1]).generate_state(2, dtype=np.uint32)
        g = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
        yield from torch.randperm(self.n, generator=g).tolist()

    def __len__(self) -> int:
        return self.n
