"""The estimator protocol and the context an estimator is fitted in.

An estimator returns one **log-ratio per union sample** (``log w``, trusted is high): the
post-processing (clip, δ, normalise; :class:`~lightning_iswbc.WeightPostprocess`) turns it into
weights, as it does a discriminator's logits, since ``w = exp(logit)`` at a discriminator's
optimum. The weight contract is described in ``docs/design.md``.

:class:`FitContext` is everything a fit needs and nothing of Lightning: the data, the keys, the
target embedding, the device, the seeds, the rank and world size (DDP: gradients all-reduced,
union passes sharded and all-gathered). :func:`~lightning_iswbc.fit_weights` builds one for a single
process; the callbacks build one per fit with the Trainer's rank and, under a shared backbone, the
learner's ``features`` as ``encode``.

:class:`RatioEstimator` follows scikit-learn's conventions: the constructor only stores its
arguments, under their own names (:meth:`~RatioEstimator.get_params`,
:meth:`~RatioEstimator.set_params`, :meth:`~RatioEstimator.clone`); what a fit learns is apart
from them and round-trips through :meth:`~RatioEstimator.state_dict`.
"""

from __future__ import annotations

import copy
import inspect
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from lightning_iswbc.data import TensorDictDataset, UnionDataset, fetch_batch
from lightning_iswbc.discriminator import TargetEmbedding, make_target_embedding

__all__ = ["FitContext", "RatioEstimator", "encoded_batch", "encoded_xy", "trusted_folds"]


class FitContext:
    """What an estimator is fitted on and with.

    Args:
        union: the union (:func:`~lightning_iswbc.make_union`); its ``is_expert`` marks the trusted samples.
        expert: the trusted samples an in-sample estimator draws (default: the union's trusted part).
        input_key, target_key: batch keys of ``x`` and ``y``.
        target_embedding: ``"identity"`` (continuous targets), ``"onehot"``, ``"random_projection"``
            (class labels, discrete actions; classes inferred from the union) or a
            :class:`~lightning_iswbc.TargetEmbedding` module.
        encode: ``x -> features`` applied before every estimator network (default: identity). The
            callbacks pass the learner's ``features`` with the gradient stopped under a shared backbone.
        device: where the networks live.
        seed: the fit's seed (network initialisations, folds).
        draw_seed: the seed of :meth:`generator`'s draws (default ``seed``).
        rank, world_size: this process's DDP rank and the number of processes.
        inference_batch_size: chunk size of the union-wide passes.
        table_limit: the encoded ``x`` and ``y`` of the whole union are computed once per fit and the
            fit's batches read from that table when it holds at most this many numbers (default 2²⁵,
            128 MB in float32); larger unions are fetched and encoded batch by batch.
        postprocess: log-ratio ``[n]`` → the weights the learner will meet (the callback's or
            ``fit_weights``' clip and δ; default ``exp``). Only a selection among weightings reads it,
            to score each candidate as it will be used.
    """

    def __init__(self, union: UnionDataset, *, expert: Dataset[Any] | Mapping[str, Tensor] | None = None,
                 input_key: str = "obs", target_key: str = "action", target_embedding: str | TargetEmbedding = "identity",
                 encode: Callable[[Tensor], Tensor] | None = None, device: torch.device | str = "cpu", seed: int = 0,
                 draw_seed: int | None = None, rank: int = 0, world_size: int = 1, inference_batch_size: int = 4096,
                 table_limit: int = 2**25, postprocess: Callable[[Tensor], Tensor] | None = None) -> None:  # fmt: skip
        if not isinstance(union, UnionDataset):
            raise TypeError(f"`union` should be a UnionDataset from make_union(trusted, supplementary), "
                            f"got {type(union).__name__}")
        if inference_batch_size < 1:
            raise ValueError(f"`inference_batch_size` should be >= 1, got {inference_batch_size}")
        self.union = union
        if expert is None:
            expert = _Subset(union, torch.arange(union.num_expert))
        self.expert = TensorDictDataset(expert) if isinstance(expert, Mapping) else expert
        self.input_key, self.target_key = input_key, target_key
        sample = fetch_batch(union, torch.arange(1))
        for key in (input_key, target_key):
            if key not in sample:
                raise KeyError(f"union samples have no key {key!r} (keys: {sorted(sample)}); set `input_key`/`target_key`")
        self.encode = encode if encode is not None else (lambda x: x)
        self.device = torch.device(device)
        self.seed = seed
        self.draw_seed = seed if draw_seed is None else draw_seed
        self.rank, self.world_size = rank, world_size
        self.inference_batch_size, self.table_limit = inference_batch_size, table_limit
        self.postprocess: Callable[[Tensor], Tensor] = postprocess or (lambda log_ratio: log_ratio.clamp(max=30).exp())
        self.target_embedding = resolve_target_embedding(target_embedding, union, target_key, seed=self.draw_seed)
        self.target_embedding.to(self.device)
        self.num_classes: int | None = getattr(self.target_embedding, "num_classes", None)
        self._table: tuple[Tensor, Tensor] | None = None
        self._table_checked = False

    # ----------------------------------------------------------------- draws
    def generator(self, *tags: int) -> torch.Generator:
        """A ``torch.Generator`` that is a pure function of (``draw_seed``, rank, tags): a resumed or
        rerun fit draws the same, with no RNG state to save."""
        state = np.random.SeedSequence([self.draw_seed, self.rank, *tags]).generate_state(2, dtype=np.uint32)
        return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))

    def draw(self, dataset: Dataset[Any], n: int, g: torch.Generator) -> dict[str, Any]:
        """``n`` samples of ``dataset`` drawn uniformly with ``g``, on the device."""
        idx = torch.randint(len(dataset), (n,), generator=g)  # type: ignore[arg-type]
        return self.to_device(fetch_batch(dataset, idx))

    def to_device(self, batch: dict[str, Any]) -> dict[str, Any]:
        return {k: v.to(self.device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}

    def x(self, batch: Mapping[str, Any]) -> Tensor:
        """A batch's encoded input."""
        return self.encode(batch[self.input_key].to(self.device))

    # ----------------------------------------------------------------- DDP
    def all_reduce_grads(self, params: Iterable[nn.Parameter]) -> None:
        """Average gradients across DDP ranks so every rank's network stays identical (no-op on one process)."""
        if self.world_size == 1:
            return
        grads = [p.grad for p in params if p.grad is not None]
        flat = torch.cat([g.flatten() for g in grads])
        torch.distributed.all_reduce(flat)
        flat /= self.world_size
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def over_union(self, fn: Callable[[dict[str, Any]], Tensor], chunk: int | None = None, width: int = 1) -> Tensor:
        """``fn`` (``batch -> [B, width]``) on every union sample, in batches of ``chunk``; under DDP each
        rank does a contiguous shard and the shards are all-gathered, so every rank ends with the same
        tensor: ``[n]`` (width 1) or ``[n, width]``."""
        chunk = chunk or self.inference_batch_size
        n = len(self.union)
        per_rank = -(-n // self.world_size)
        start, stop = self.rank * per_rank, min(n, (self.rank + 1) * per_rank)
        parts = [torch.empty(0, width, device=self.device)]
        with torch.no_grad():
            for lo in range(start, stop, chunk):
                idx = torch.arange(lo, min(stop, lo + chunk))
                parts.append(fn(self.to_device(fetch_batch(self.union, idx))).float().reshape(len(idx), width))
        mine = torch.cat(parts)
        if self.world_size > 1:
            padded = torch.zeros(per_rank, width, device=self.device)
            padded[: len(mine)] = mine
            gathered = [torch.empty_like(padded) for _ in range(self.world_size)]
            torch.distributed.all_gather(gathered, padded)
            mine = torch.cat(gathered)[:n]
        return mine.squeeze(1) if width == 1 else mine

    def table(self) -> tuple[Tensor, Tensor] | None:
        """The union's encoded ``x`` ``[n, d]`` and raw ``y`` ``[n, ...]`` on the device, built on first
        use; ``None`` when they would hold more than ``table_limit`` numbers."""
        if not self._table_checked:
            self._table_checked = True
            x0, y0 = encoded_xy(self, fetch_batch(self.union, torch.arange(1)))
            dx, y_shape = x0.shape[1], y0.shape[1:]
            dy = math.prod(y_shape)
            if len(self.union) * (dx + dy) <= self.table_limit:
                def row(b: dict[str, Any]) -> Tensor:
                    x, y = encoded_xy(self, b)
                    return torch.cat([x, y.reshape(len(x), -1).float()], -1)

                flat = self.over_union(row, self.inference_batch_size, dx + dy).to(self.device)
                y = flat[:, dx:].reshape(len(flat), *y_shape)
                self._table = (flat[:, :dx], y.round().to(y0.dtype) if not y0.is_floating_point() else y.to(y0.dtype))
        return self._table

    def input_dim(self) -> int:
        """Features per sample the estimator networks see (``encode(x)`` flattened)."""
        x = torch.as_tensor(fetch_batch(self.union, torch.arange(1))[self.input_key]).to(self.device)
        with torch.no_grad():
            return int(self.encode(x).reshape(1, -1).shape[1])


class _Subset(Dataset[dict[str, Any]]):
    """The first rows of a union, as a dataset (the trusted part when no expert set is given)."""

    def __init__(self, union: UnionDataset, idx: Tensor) -> None:
        self.union, self.idx = union, idx

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.union[int(self.idx[i])]

    def __getitems__(self, indices: list[int]) -> dict[str, Any]:
        return fetch_batch(self.union, self.idx[torch.as_tensor(indices, dtype=torch.long)])


def resolve_target_embedding(spec: str | TargetEmbedding, union: UnionDataset, target_key: str, seed: int = 0) -> TargetEmbedding:
    """The target embedding named by ``spec`` for the union's targets (a module is returned as is);
    the number of classes is 1 + the largest target in the union."""
    if not isinstance(spec, str):
        if not isinstance(spec, TargetEmbedding):
            raise TypeError(f"`target_embedding` should be a name or a TargetEmbedding module, got {type(spec).__name__}")
        return spec
    y0 = torch.as_tensor(fetch_batch(union, torch.arange(1))[target_key])[0]
    if spec == "identity" and not (y0.is_floating_point() or y0.is_complex()):
        raise ValueError(
            f"the targets `{target_key}` are integers ({y0.dtype}), class labels or discrete actions, but "
            "target_embedding='identity' (the default) would feed them to the estimator as one continuous "
            "number; pass target_embedding='onehot' (or 'random_projection' for many classes). If they are "
            "continuous values, store them as floats"
        )
    if spec == "identity":
        return make_target_embedding(spec, dim=max(1, y0.numel()))
    if spec not in ("onehot", "random_projection"):
        return make_target_embedding(spec)  # raises with the valid names
    if y0.dim() > 0:
        raise ValueError(
            f"target_embedding={spec!r} needs class indices (one integer per sample), but `{target_key}` "
            f"has per-sample shape {tuple(y0.shape)}; convert one-hot or probability labels with labels.argmax(-1)"
        )
    return make_target_embedding(spec, num_classes=infer_num_classes(union, target_key), seed=seed)


def infer_num_classes(union: UnionDataset, target_key: str) -> int:
    """1 + the largest target in the union (one tensor op for tensor unions)."""
    tensors = getattr(union, "tensors", None)
    if tensors is not None:
        y = tensors[target_key]
    else:
        n = len(union)
        y = torch.cat([torch.as_tensor(fetch_batch(union, torch.arange(lo, min(n, lo + 65536)))[target_key])
                       for lo in range(0, n, 65536)])  # fmt: skip
    bad = ~torch.isfinite(y.double()) | (y.double() < 0) | (y.double() != y.double().round())
    if bool(bad.any()):
        i = int(bad.reshape(-1).nonzero()[0])
        raise ValueError(
            f"class labels `{target_key}` should be non-negative integers, but union sample {i} has "
            f"{y.reshape(-1)[i].item()}: drop or fix that sample (or pass a OneHotEmbedding(num_classes) and integer labels)"
        )
    return int(y.max()) + 1


class RatioEstimator:
    """Base class of every estimator: ``fit(ctx)`` returns ``log d_E/d_U`` for every union sample.

    Subclasses implement :meth:`fit`, store their constructor arguments under the same names, and
    record what a fit learnt about itself in :attr:`diagnostics` (``disc/...`` metrics: held-out
    log-loss, the memorisation gauge). In-sample estimators (``in_sample = True``, the paper's) are
    fitted on the very samples they weight and can also step along with the learner
    (``steps_with_learner = True``: :meth:`prepare`, ``step``, ``logits``); cross-fitted ones weight
    every sample by a model that never saw it.

    :meth:`state_dict` holds the learned state (fit count, diagnostics and whatever a subclass adds,
    networks included where the schedule needs them); the parameters are not in it.
    """

    name: str = "estimator"
    #: Fitted on the samples it weights (a swapped trusted/supplementary pair shows in its ranking).
    in_sample: bool = False
    #: Can take one step per training batch (the callback's ``joint`` schedule).
    steps_with_learner: bool = False

    def __init__(self) -> None:
        self.diagnostics: dict[str, float] = {}
        self._fits = 0

    def fit(self, ctx: FitContext) -> Tensor:
        """Fit on the union (trusted = ``ctx.union.is_expert``); the log-ratio ``[len(union)]``."""
        raise NotImplementedError(f"{type(self).__name__} does not implement fit(ctx)")

    def prepare(self, ctx: FitContext) -> None:
        """Build what must exist before a checkpoint's state is loaded (default: nothing)."""

    def check_schedule(self, schedule: str) -> None:
        """Raise when this estimator cannot run under the callback's ``schedule`` or has an option that
        the schedule would not read (default: ``joint`` needs :attr:`steps_with_learner`)."""
        if schedule == "joint" and not self.steps_with_learner:
            raise ValueError(f"schedule='joint' steps the estimator with the learner, which only the paper's "
                             f"in-sample discriminator does; {self.name!r} is fitted before training: use "
                             "schedule='pretrain' or 'refresh', or estimator='paper'")  # fmt: skip

    # ----------------------------------------------------------------- scikit-learn conventions
    @classmethod
    def param_names(cls) -> list[str]:
        """The constructor's parameter names (``*parts`` included)."""
        sig = inspect.signature(cls.__init__)
        return [p for p, v in sig.parameters.items() if p != "self" and v.kind is not inspect.Parameter.VAR_KEYWORD]

    def get_params(self) -> dict[str, Any]:
        """The constructor's arguments, as stored: ``type(est)(**est.get_params())`` is an unfitted copy."""
        return {p: getattr(self, p) for p in self.param_names()}

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> RatioEstimator:
        """An unfitted estimator from :meth:`get_params`' dict."""
        return cls(**params)

    def set_params(self, **params: Any) -> RatioEstimator:
        """Set constructor arguments by name; returns self. Unknown names raise with the valid ones
        listed, and the values are checked as the constructor checks them. Parts built from the
        parameters (a composed estimator's inner ones) are rebuilt, their learned state kept."""
        valid = self.param_names()
        for k in params:
            if k not in valid:
                raise ValueError(f"{type(self).__name__} has no parameter {k!r}; its parameters are {valid}")
        fresh = self.from_params({**self.get_params(), **params})  # the constructor's checks
        for k in params:
            setattr(self, k, getattr(fresh, k))
        self._adopt_parts(fresh)
        return self

    def _adopt_parts(self, fresh: RatioEstimator) -> None:
        """Take ``fresh``'s parts built from the parameters, keeping this estimator's learned state in
        them (default: no parts)."""

    def clone(self) -> RatioEstimator:
        """An unfitted estimator with the same parameters."""
        return type(self)(**copy.deepcopy(self.get_params()))

    def __repr__(self) -> str:
        init = inspect.signature(type(self).__init__).parameters
        shown = [f"{k}={v!r}" for k, v in self.get_params().items()
                 if init[k].default is inspect.Parameter.empty or not _same(init[k].default, v)]  # fmt: skip
        return f"{type(self).__name__}({', '.join(shown)})"

    # ----------------------------------------------------------------- learned state
    def state_dict(self) -> dict[str, Any]:
        return {"fits": self._fits, "diagnostics": dict(self.diagnostics)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._fits = int(state.get("fits", 0))
        self.diagnostics = dict(state.get("diagnostics", {}))


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(a == b) if not isinstance(a, Tensor) else a is b
    except Exception:  # noqa: BLE001 - any value that does not compare is shown
        return False


def trusted_folds(ctx: FitContext, folds: int) -> int:
    """``folds``, capped at the number of trusted samples (raises below 2)."""
    n_e = int(ctx.union.is_expert.sum())
    if n_e < 2:
        raise ValueError(f"cross-fitted estimators need at least 2 trusted samples, got {n_e}; use estimator='paper'")
    return min(folds, n_e)


def encoded_xy(ctx: FitContext, b: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
    """A union batch's encoded, flattened ``x`` ``[B, d]`` and raw ``y`` ``[B, ...]`` on the device."""
    x = ctx.encode(b[ctx.input_key].to(ctx.device)).float()
    return x.reshape(len(x), -1), torch.as_tensor(b[ctx.target_key]).to(ctx.device)


def encoded_batch(ctx: FitContext, idx: Tensor) -> tuple[Tensor, Tensor]:
    """Encoded ``x`` ``[M, B, d]`` and raw ``y`` ``[M, B, ...]`` at union indices ``idx`` ``[M, B]``."""
    table = ctx.table()
    if table is not None:
        flat = idx.reshape(-1).to(table[0].device)
        x, y = table[0][flat], table[1][flat]
    else:
        x, y = encoded_xy(ctx, fetch_batch(ctx.union, idx.reshape(-1)))
    return x.reshape(*idx.shape, -1), y.reshape(*idx.shape, *y.shape[1:])
