"""Machinery shared by the weighting callbacks (ISW-BC, DemoDICE, DWBC).

A weighting callback owns the trusted ("expert") set and the union, puts a gradient-free
``weight`` into each union batch (or pushes weights to an :class:`ImportanceWeightedSampler`),
and logs weight metrics every epoch. Its rule (an estimator, DemoDICE, DWBC) is a component
fitted in a :class:`~lightning_iswbc.estimators.FitContext` that this class builds from the
Trainer: rank, world size, device and, under a shared backbone, the learner's features.

Extension points (a new weighting rule is a subclass that implements the first two):

- :meth:`WeightingCallback.batch_weights`: the weights of one training batch;
- :meth:`WeightingCallback.build`: build the rule's networks for the data (at setup, before a
  checkpoint's state is applied);
- :meth:`WeightingCallback.weights_epoch_end`: refresh the union weights at an epoch's end;
- :meth:`WeightingCallback.rule_state` / :meth:`WeightingCallback.load_rule_state`: the rule's
  part of a checkpoint;
- helpers: :meth:`WeightingCallback.context`, :meth:`WeightingCallback.set_union_weights`,
  :attr:`WeightingCallback.weights`, :meth:`WeightingCallback.weight_metrics`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback
from torch import Tensor
from torch.utils.data import DataLoader, Dataset
from typing_extensions import override

from lightning_iswbc.data import TensorDictDataset, UnionDataset, fetch_batch, tensor_bytes
from lightning_iswbc.discriminator import TargetEmbedding
from lightning_iswbc.estimators.base import FitContext, resolve_target_embedding
from lightning_iswbc.fit import warn_if_swapped, weight_metrics
from lightning_iswbc.module import HasFeatures, require_method
from lightning_iswbc.sampler import ImportanceWeightedSampler

__all__ = ["WeightingCallback"]


class _ReadMarker(Tensor):
    """A weight tensor that records whether any torch operation read it (results are plain tensors)."""

    was_read: bool

    @staticmethod
    def wrap(t: Tensor) -> _ReadMarker:
        m = t.as_subclass(_ReadMarker)
        m.was_read = False
        return m

    @classmethod
    def __torch_function__(cls, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        for a in (*args, *(kwargs or {}).values()):
            if isinstance(a, _ReadMarker):
                a.was_read = True
        with torch._C.DisableTorchFunctionSubclass():
            return func(*args, **(kwargs or {}))


def fingerprint(dataset: Dataset[Any], probes: int = 256) -> dict[str, Any]:
    """``{"n": len, "hash": sha1}`` of a dataset: its length and the bytes of every sample of a
    tensor dataset up to 256 MB, else of ``probes`` evenly spaced samples, key by key."""
    n = len(dataset)  # type: ignore[arg-type]
    h = hashlib.sha1(str(n).encode())
    if isinstance(dataset, TensorDictDataset) and tensor_bytes(dataset) <= 2**28:
        items = sorted(dataset.tensors.items())
    else:
        idx = torch.linspace(0, max(n - 1, 0), steps=min(n, probes)).round().long().unique()
        items = sorted(fetch_batch(dataset, idx).items()) if n else []
    for k, v in items:
        h.update(str(k).encode())
        if isinstance(v, Tensor):
            h.update(str(v.dtype).encode() + str(tuple(v.shape)).encode())
            h.update(v.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().data)
        else:
            h.update(repr(v).encode())
    return {"n": n, "hash": h.hexdigest()}


def _samplers_of(dl: DataLoader[Any]) -> list[Any]:
    """A loader's sampler and batch sampler's sampler, with the samplers they wrap (Lightning's
    DistributedSamplerWrapper and similar keep theirs in ``sampler``, ``_sampler`` or ``dataset``)."""
    chain: list[Any] = [dl.sampler, getattr(dl.batch_sampler, "sampler", None)]
    seen: list[Any] = []
    while chain and len(seen) <= 16:
        s = chain.pop()
        if s is None or any(s is t for t in seen):
            continue
        seen.append(s)
        chain += [getattr(s, "sampler", None), getattr(s, "_sampler", None), getattr(s, "dataset", None)]
    return seen


def _flatten(obj: Any) -> list[Any]:
    """The leaves of a train_dataloader (a loader, or lists/dicts of loaders, or a CombinedLoader)."""
    obj = getattr(obj, "iterables", obj)
    if isinstance(obj, Mapping):
        return [x for v in obj.values() for x in _flatten(v)]
    if isinstance(obj, (list, tuple)):
        return [x for v in obj for x in _flatten(v)]
    return [obj]

ApplyMode = Literal["loss", "sampler"]


class WeightingCallback(Callback):
    """Base class: trusted set, union, batch weights, sampler updates, metrics, DDP, resume.

    Args:
        expert: trusted samples (a dict of tensors or a map-style dataset of dicts).
        union: the union dataset the learner trains on (from :func:`make_union`).
        input_key: batch key of the input ``x`` (state, image, features).
        target_key: batch key of the target ``y`` (action, label).
        target_embedding: ``"identity"`` (continuous targets), ``"onehot"``, ``"random_projection"``
            (class labels or discrete actions; the number of classes is inferred from the union) or a
            :class:`~lightning_iswbc.TargetEmbedding` module (e.g. ``OneHotEmbedding(num_classes)``).
        shared_backbone: the rule's networks see ``pl_module.features(x)`` with the gradient stopped
            instead of ``x`` (the paper's Atari discriminator); they never train the backbone.
        sampler: when given, weights are applied by resampling: the callback pushes the union
            weights to this sampler and every batch gets weight 1. Otherwise they are applied by
            loss weighting (``batch["weight"]``).
        seed: seed of the rule's initialisation and of every draw.
        name: tells two instances of the same callback apart in checkpoints.
        inference_batch_size: batch size of the passes over the whole union.
    """

    #: Build the rule in ``on_train_start`` instead of ``setup`` (when it needs the module on its device).
    build_on_train_start: bool = False

    def __init__(
        self,
        expert: Dataset[Any] | Mapping[str, Tensor],
        union: UnionDataset,
        *,
        input_key: str = "obs",
        target_key: str = "action",
        target_embedding: str | TargetEmbedding = "identity",
        shared_backbone: bool = False,
        sampler: ImportanceWeightedSampler | None = None,
        seed: int = 0,
        name: str = "",
        inference_batch_size: int = 4096,
    ) -> None:
        if not isinstance(union, UnionDataset):
            raise TypeError(
                f"`union` should be a UnionDataset built by make_union(expert, supplementary), got {type(union).__name__}"
            )
        self.expert = TensorDictDataset(expert) if isinstance(expert, Mapping) else expert
        if len(self.expert) == 0:  # type: ignore[arg-type]
            raise ValueError("the expert dataset is empty: ISW-BC needs at least one trusted sample")
        if sampler is not None and len(sampler.weights) != len(union):
            raise ValueError(
                f"the sampler has {len(sampler.weights)} weights but the union has {len(union)} samples; "
                "build it as ImportanceWeightedSampler(torch.ones(len(union)), num_samples=...)"
            )
        if inference_batch_size < 1:
            raise ValueError(f"`inference_batch_size` should be >= 1, got {inference_batch_size}")
        if not isinstance(target_embedding, (str, TargetEmbedding)):
            raise TypeError(f"`target_embedding` should be a name or a TargetEmbedding, got {type(target_embedding).__name__}")
        sample = self.expert[0]
        for key in (input_key, target_key):
            if key not in sample:
                raise KeyError(f"expert samples have no key {key!r} (keys: {sorted(sample)}); set `input_key`/`target_key`")
        self.input_key, self.target_key = input_key, target_key
        self.target_embedding = target_embedding
        self.shared_backbone = shared_backbone
        self.union = union
        self.sampler = sampler
        self.seed = seed
        self.name = name
        self.inference_batch_size = inference_batch_size
        self._weights: Tensor | None = None  # [len(union)] on the root device, or None
        self._device = torch.device("cpu")
        self._world_size = 1
        self._rank = 0
        self._embedding: TargetEmbedding | None = None
        # The rule's networks are built at setup (then _built); a checkpoint restored before then
        # waits in _pending_state.
        self._built = False
        self._pending_state: dict[str, Any] | None = None
        # Checked once per fit: the loader draws from `sampler`; training_step reads the weight.
        self._sampler_checked = False
        self._weight_read_checked = False
        self._attached = False
        self._fingerprint: dict[str, Any] | None = None
        self._swap_warned = False  # the swapped-arguments warning, at most once per fit
        self._ctx: FitContext | None = None

    @property
    def state_key(self) -> str:
        return self._generate_state_key(input_key=self.input_key, target_key=self.target_key, name=self.name)

    @property
    def apply(self) -> ApplyMode:
        """How weights reach the learner: ``"sampler"`` (resampling) or ``"loss"``."""
        return "sampler" if self.sampler is not None else "loss"

    @property
    def weights(self) -> Tensor | None:
        """The current weight of every union sample (CPU, float), or ``None`` before any."""
        return None if self._weights is None else self._weights.detach().cpu()

    # ----------------------------------------------------------------- the rule's hooks
    def build(self, ctx: FitContext) -> None:
        """Build the rule's networks for ``ctx``'s data (at setup, before a checkpoint's state is
        applied; default: nothing)."""

    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        """The weights of this training batch (one per sample), before ``training_step``; ``index`` is
        the batch's union positions. A rule may extend the batch in place (DWBC appends trusted
        samples) and then returns one weight per sample of the extended batch. Under ``sampler=`` the
        batch gets weight 1 instead (the draws applied them). Every weighting rule implements this."""
        raise NotImplementedError(f"{type(self).__name__} does not implement batch_weights")

    def weights_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """At each training epoch's end, before the ``weights/...`` metrics are logged: refresh the
        union weights (:meth:`set_union_weights`) if the rule keeps any (default: nothing)."""

    def rule_state(self) -> dict[str, Any]:
        """The rule's part of a checkpoint (default: nothing)."""
        return {}

    def load_rule_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`rule_state` (called once :meth:`build` has run)."""

    # ----------------------------------------------------------------- helpers for rules
    def context(self, pl_module: pl.LightningModule | None = None, fit_index: int = 0,
                postprocess: Callable[[Tensor], Tensor] | None = None) -> FitContext:
        """A :class:`~lightning_iswbc.estimators.FitContext` for this process: the Trainer's device,
        rank and world size, the fit's seed (``seed + 1000 · fit_index``; draws from ``seed``),
        under ``shared_backbone`` ``pl_module.features`` with the gradient stopped as ``encode``, and
        ``postprocess`` (log-ratio → the weights the learner meets)."""
        if self._embedding is None:
            self._embedding = resolve_target_embedding(self.target_embedding, self.union, self.target_key, seed=self.seed)
        encode = None
        if self.shared_backbone:
            assert pl_module is not None, "a shared backbone needs the module"

            def encode(x: Tensor) -> Tensor:
                with torch.no_grad():
                    return pl_module.features(x).detach()  # type: ignore[operator]

        return FitContext(self.union, expert=self.expert, input_key=self.input_key, target_key=self.target_key,
                          target_embedding=self._embedding, encode=encode, device=self._device,
                          seed=self.seed + 1000 * fit_index, draw_seed=self.seed, rank=self._rank,
                          world_size=self._world_size, inference_batch_size=self.inference_batch_size,
                          postprocess=postprocess)  # fmt: skip

    def set_union_weights(self, w: Tensor, *, check_ranking: bool = False) -> None:
        """Keep ``w`` as every union sample's weight (and push it to the sampler). ``check_ranking``:
        ``w`` comes from a network just fitted in sample on :attr:`expert` (label 1) against the
        union, so the union's own trusted part should rank high; once per fit, a warning says when
        it ranks clearly below (the trusted and supplementary sets look swapped)."""
        self._weights = w.detach().to(self._device)
        if self.sampler is not None:
            self.sampler.set_weights(self._weights.cpu())
        if check_ranking and not self._swap_warned:
            self._swap_warned = warn_if_swapped(self._weights.cpu(), self.union.is_expert, len(self.expert),  # type: ignore[arg-type]
                                                type(self).__name__)  # fmt: skip

    def weight_metrics(self) -> dict[str, float]:
        """:func:`~lightning_iswbc.weight_metrics` of the current union weights; empty before the first
        fit has any (raises on a callback never attached to a Trainer)."""
        if self._weights is None:
            if not self._attached:
                raise RuntimeError(
                    f"{type(self).__name__}.weight_metrics(): this callback has not been attached to a fit yet, "
                    "so it has no weights; pass it to Trainer(callbacks=[...]) and call trainer.fit first"
                )
            return {}
        return weight_metrics(self._weights, self.union.is_expert, self.union.is_corrupted)

    @staticmethod
    def log_due(trainer: pl.Trainer) -> bool:
        """Whether this step's metrics would reach the logger (``Trainer(log_every_n_steps=...)``)."""
        return trainer.global_step % max(1, int(getattr(trainer, "log_every_n_steps", 50))) == 0

    # ----------------------------------------------------------------- Lightning hooks
    @override
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self._attached = True
        self._sampler_checked = self._weight_read_checked = self._swap_warned = False
        self._device = trainer.strategy.root_device
        self._world_size = trainer.world_size
        self._rank = trainer.global_rank
        if self.shared_backbone:
            require_method(pl_module, HasFeatures, "shared_backbone=True")
        self._ctx = self.context(pl_module)
        if not self.build_on_train_start:
            self._build_now()

    def _build_now(self) -> None:
        """:meth:`build`, then the checkpoint state that waited for it."""
        assert self._ctx is not None
        if not self._built:
            self.build(self._ctx)
            self._built = True
        if self._pending_state is not None:
            self._load(self._pending_state)
            self._pending_state = None

    @override
    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.sampler is not None and not self._sampler_checked:
            self._check_loader_uses_sampler(trainer)
            self._sampler_checked = True

    @override
    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int) -> None:
        index = self._check_batch(batch)
        w = self.batch_weights(trainer, pl_module, batch, index)
        if self.apply == "sampler":
            # Resampling already applied the weights; a loss weight too would square them.
            w = torch.ones_like(w)
        self._put_weight(batch, w)

    @override
    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:  # fmt: skip
        marker = batch.get("weight") if isinstance(batch, dict) else None
        if isinstance(marker, _ReadMarker):
            self._weight_read_checked = True
            if not marker.was_read:
                raise RuntimeError(
                    f"{type(pl_module).__name__}.training_step never read batch['weight'], so "
                    f"{type(self).__name__}'s weights are not applied and the run trains unweighted (NBCU). "
                    "Reduce the per-sample loss with lightning_iswbc.weighted_mean(loss, batch), or pass "
                    "`sampler=ImportanceWeightedSampler(...)` to the callback and the DataLoader to apply them by resampling"
                )

    @override
    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.weights_epoch_end(trainer, pl_module)
        if self._weights is not None:
            pl_module.log_dict(self.weight_metrics(), on_step=False, on_epoch=True, batch_size=1)

    @override
    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.weights, "data": self._data_fingerprint(), **self.rule_state()}

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if not self._built:  # the networks do not exist yet: apply once they do
            self._pending_state = state_dict
        else:
            self._load(state_dict)

    def _load(self, state: dict[str, Any]) -> None:
        self._check_data(state)
        self.load_rule_state(state)
        if state.get("weights") is not None:
            self.set_union_weights(state["weights"])

    # ----------------------------------------------------------------- checks
    def _put_weight(self, batch: dict[str, Any], w: Tensor) -> None:
        """``batch["weight"] = w``; on the first loss-weighted batch of a fit, wrapped so that
        :meth:`on_train_batch_end` can tell whether ``training_step`` read it."""
        w = w.detach()
        if self.apply == "loss" and not self._weight_read_checked:
            w = _ReadMarker.wrap(w)
        batch["weight"] = w

    def _check_loader_uses_sampler(self, trainer: pl.Trainer) -> None:
        loaders = [dl for dl in _flatten(trainer.train_dataloader) if isinstance(dl, DataLoader)]
        if not loaders:
            return  # not a DataLoader (a custom iterable): nothing to inspect
        if not any(any(s is self.sampler for s in _samplers_of(dl)) for dl in loaders):
            kind = type(loaders[0].sampler).__name__
            raise ValueError(
                f"{type(self).__name__} was given `sampler=` but the training DataLoader draws with {kind}, not with "
                "that ImportanceWeightedSampler: every batch would get weight 1 and uniform draws (NBCU). Build the "
                "loader as DataLoader(union, sampler=the_same_sampler, batch_size=..., collate_fn=batch_collate), "
                "without shuffle=True"
            )

    def _check_batch(self, batch: Any) -> Tensor:
        if not isinstance(batch, dict):
            raise TypeError(
                f"{type(self).__name__} needs dict batches (e.g. from make_union), got {type(batch).__name__}"
            )
        if "index" not in batch:
            raise KeyError(
                f"{type(self).__name__} needs union batches that carry `index` (each sample's position in "
                "the union); build the training data with make_union(expert, supplementary)"
            )
        index = torch.as_tensor(batch["index"]).reshape(-1)
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= len(self.union)):
            raise IndexError(
                f"batch `index` values should lie in [0, {len(self.union)}) (the union passed to the "
                f"callback), got [{int(index.min())}, {int(index.max())}]: is the loader reading another dataset?"
            )
        return index

    def _data_fingerprint(self) -> dict[str, Any]:
        """Sizes and content hashes of the union and the trusted set (computed once)."""
        if self._fingerprint is None:
            self._fingerprint = {"union": fingerprint(self.union), "expert": fingerprint(self.expert)}
        return self._fingerprint

    def _check_data(self, state: dict[str, Any]) -> None:
        """Refuse a checkpoint whose weights belong to other data (older checkpoints carry no fingerprint)."""
        saved = state.get("data")
        if not saved:
            return
        mine = self._data_fingerprint()
        for part in ("expert", "union"):
            if saved.get(part) != mine[part]:
                raise ValueError(
                    f"this checkpoint of {type(self).__name__} was written for another {part} "
                    f"({saved[part]['n']} samples, content hash {saved[part]['hash'][:12]}) than the one given now "
                    f"({mine[part]['n']} samples, hash {mine[part]['hash'][:12]}): its weights would index the wrong "
                    "samples. Resume with the same data, or start a new run (no ckpt_path)"
                )
