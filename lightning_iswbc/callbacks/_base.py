"""Machinery shared by the weighting callbacks (ISW-BC, DemoDICE, DWBC).

A weighting callback owns an expert data source and the union, puts a gradient-free
``weight`` into each union batch (or pushes weights to an :class:`ImportanceWeightedSampler`),
and logs weight metrics every epoch. Subclasses supply the weighting rule; this class keeps
everything that must be the same for all of them: expert batches, DDP, metrics, resume.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Literal

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor
from torch.utils.data import DataLoader, Dataset
from torchmetrics.functional.classification import binary_auroc
from typing_extensions import override

from lightning_iswbc.data import TensorDictDataset, UnionDataset, fetch_batch, tensor_bytes
from lightning_iswbc.discriminator import TargetEmbedding, make_target_embedding
from lightning_iswbc.functional.weights import effective_sample_size, rank_auc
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
    """Base class: expert source, union, batch weights, sampler updates, metrics, DDP.

    A weighting rule is a thin subclass: it builds its networks in ``setup`` (the estimators it
    composes, e.g. :class:`~lightning_iswbc.InSampleDiscriminator`) and then calls
    :meth:`_apply_pending_state`, implements :meth:`batch_weights` (and, if it keeps a weight per
    union sample, :meth:`weights_epoch_end`), and ``state_dict`` / ``_load`` around
    :meth:`_base_state` / :meth:`_load_base_state`.

    Args:
        expert: trusted samples (a dict of tensors or a map-style dataset of dicts).
        union: the union dataset the learner trains on (from :func:`make_union`).
        input_key: batch key of the input ``x`` (state, image, features).
        target_key: batch key of the target ``y`` (action, label).
        batch_size: expert (and union) samples per weighting-network step.
        sampler: when given, weights are applied by resampling: the callback pushes the
            union weights to this sampler and every batch gets weight 1. Otherwise they
            are applied by loss weighting (``batch["weight"]``).
        seed: seed of the callback's own draws (expert batches, penalties, init).
        name: tells two instances of the same callback apart in checkpoints.
    """

    def __init__(
        self,
        expert: Dataset[Any] | Mapping[str, Tensor],
        union: UnionDataset,
        *,
        input_key: str = "obs",
        target_key: str = "action",
        batch_size: int = 256,
        sampler: ImportanceWeightedSampler | None = None,
        seed: int = 0,
        name: str = "",
    ) -> None:
        if not isinstance(union, UnionDataset):
            raise TypeError(
                f"`union` should be a UnionDataset built by make_union(expert, supplementary), got {type(union).__name__}"
            )
        self.expert = TensorDictDataset(expert) if isinstance(expert, Mapping) else expert
        if len(self.expert) == 0:  # type: ignore[arg-type]
            raise ValueError("the expert dataset is empty: ISW-BC needs at least one trusted sample")
        if batch_size < 1:
            raise ValueError(f"`batch_size` should be >= 1, got {batch_size}")
        if sampler is not None and len(sampler.weights) != len(union):
            raise ValueError(
                f"the sampler has {len(sampler.weights)} weights but the union has {len(union)} samples; "
                "build it as ImportanceWeightedSampler(torch.ones(len(union)), num_samples=...)"
            )
        sample = self.expert[0]
        for key in (input_key, target_key):
            if key not in sample:
                raise KeyError(f"expert samples have no key {key!r} (keys: {sorted(sample)}); set `input_key`/`target_key`")
        self.input_key, self.target_key = input_key, target_key
        self.shared_backbone = False  # subclasses that read the learner's features set it
        self.union = union
        self.batch_size = batch_size
        self.sampler = sampler
        self.seed = seed
        self.name = name
        self._weights: Tensor | None = None  # [len(union)] on the root device, or None
        self._device = torch.device("cpu")
        self._world_size = 1
        self._rank = 0
        # The subclass's weighting networks are built once the module is known (_apply_pending_state
        # then sets _built); a checkpoint restored before then waits in _pending_state.
        self._built = False
        self._pending_state: dict[str, Any] | None = None
        # Checked once per fit: the loader draws from `sampler`; training_step reads the weight.
        self._sampler_checked = False
        self._weight_read_checked = False
        self._attached = False
        self._fingerprint: dict[str, Any] | None = None
        self._swap_warned = False  # the swapped-arguments warning, at most once per fit

    @property
    def state_key(self) -> str:
        return self._generate_state_key(input_key=self.input_key, target_key=self.target_key, name=self.name)

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if not self._built:  # the networks do not exist yet: apply once they do
            self._pending_state = state_dict
        else:
            self._load(state_dict)

    def _apply_pending_state(self) -> None:
        """Call once the networks and their optimisers exist."""
        self._built = True
        if self._pending_state is not None:
            self._load(self._pending_state)
            self._pending_state = None

    def _load(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    @property
    def apply(self) -> ApplyMode:
        """How weights reach the learner: ``"sampler"`` (resampling) or ``"loss"``."""
        return "sampler" if self.sampler is not None else "loss"

    @property
    def weights(self) -> Tensor | None:
        """The current weight of every union sample (CPU, float), or ``None`` before any."""
        return None if self._weights is None else self._weights.detach().cpu()

    # ----------------------------------------------------------------- Lightning hooks
    @override
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self._attached = True
        self._sampler_checked = self._weight_read_checked = self._swap_warned = False
        self._device = trainer.strategy.root_device
        self._world_size = trainer.world_size
        self._rank = trainer.global_rank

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

    @override
    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.weights_epoch_end(trainer, pl_module)
        if self._weights is not None:
            pl_module.log_dict(self.weight_metrics(), on_step=False, on_epoch=True, batch_size=1)

    # ----------------------------------------------------------------- the rule's hooks
    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        """The weights of this training batch (one per sample), before ``training_step``; ``index`` is
        the batch's union positions. A rule may extend the batch in place (DWBC appends expert samples)
        and then returns one weight per sample of the extended batch. Under ``sampler=`` the batch gets
        weight 1 instead (the draws applied them). Every weighting rule implements this."""
        raise NotImplementedError

    def weights_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """At each training epoch's end, before the ``weights/...`` metrics are logged: refresh the
        union weights (:meth:`_set_union_weights`) if the rule keeps any (default: nothing)."""

    # ----------------------------------------------------------------- shared pieces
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

    def _encode(self, pl_module: pl.LightningModule, x: Tensor) -> Tensor:
        """``x``, or ``pl_module.features(x)`` with the gradient stopped under ``shared_backbone``:
        the weighting networks never train the learner's backbone."""
        if not self.shared_backbone:
            return x
        with torch.no_grad():
            return pl_module.features(x).detach()  # type: ignore[operator]

    def _encoded_dim(self, pl_module: pl.LightningModule) -> int:
        """Features per sample that the weighting networks see: ``x`` flattened, or
        ``pl_module.features(x)`` under ``shared_backbone``."""
        x = torch.as_tensor(self.expert[0][self.input_key]).unsqueeze(0)
        if self.shared_backbone:
            with torch.no_grad():
                x = pl_module.features(x.to(pl_module.device))  # type: ignore[operator]
        return int(x.reshape(1, -1).shape[1])

    @staticmethod
    def _log_due(trainer: pl.Trainer) -> bool:
        """Whether this step's metrics would reach the logger (``Trainer(log_every_n_steps=...)``):
        step metrics are only computed and logged then, which keeps per-step overhead low."""
        return trainer.global_step % max(1, int(getattr(trainer, "log_every_n_steps", 50))) == 0

    def _make_target_embedding(
        self, spec: str | TargetEmbedding, num_classes: int | None, embedding_dim: int | None
    ) -> TargetEmbedding:
        """The target embedding named by ``spec`` (a module is returned as is)."""
        if not isinstance(spec, str):
            return spec
        y0 = torch.as_tensor(self.expert[0][self.target_key])
        if spec == "identity" and not (y0.is_floating_point() or y0.is_complex()):
            raise ValueError(
                f"the targets `{self.target_key}` are integers ({y0.dtype}), class labels or discrete actions, but "
                "target_embedding='identity' (the default) would feed them to the discriminator as one continuous "
                "number; pass target_embedding='onehot' (or 'random_projection' for many classes). If they are "
                "continuous values, store them as floats"
            )
        if spec != "identity" and y0.dim() > 0:
            raise ValueError(
                f"target_embedding={spec!r} needs class indices (one integer per sample), but `{self.target_key}` "
                f"has per-sample shape {tuple(y0.shape)}; convert one-hot or probability labels with labels.argmax(-1)"
            )
        if spec != "identity" and num_classes is None:
            num_classes = self._infer_num_classes()
        dim = max(1, y0.numel()) if spec == "identity" else embedding_dim
        return make_target_embedding(spec, dim=dim, num_classes=num_classes, seed=self.seed)

    def _infer_num_classes(self) -> int:
        """1 + the largest target in the union (one tensor op for tensor unions)."""
        tensors = getattr(self.union, "tensors", None)
        if tensors is not None:
            y = tensors[self.target_key]
        else:  # in chunks, whole batches at a time where the union can
            n = len(self.union)
            y = torch.cat([torch.as_tensor(fetch_batch(self.union, torch.arange(lo, min(n, lo + 65536)))[self.target_key])
                           for lo in range(0, n, 65536)])  # fmt: skip
        bad = ~torch.isfinite(y.double()) | (y.double() < 0) | (y.double() != y.double().round())
        if bool(bad.any()):
            i = int(bad.reshape(-1).nonzero()[0])
            raise ValueError(
                f"class labels `{self.target_key}` should be non-negative integers, but union sample {i} has "
                f"{y.reshape(-1)[i].item()}: drop or fix that sample (or pass `num_classes` and integer labels)"
            )
        return int(y.max()) + 1

    def _step_generator(self, *tags: int) -> torch.Generator:
        """A generator that is a pure function of (seed, rank, tags): resume needs no RNG state."""
        state = np.random.SeedSequence([self.seed, self._rank, *tags]).generate_state(2, dtype=np.uint32)
        return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))

    def _draw(self, dataset: Dataset[Any], n: int, g: torch.Generator) -> dict[str, Any]:
        idx = torch.randint(len(dataset), (n,), generator=g)  # type: ignore[arg-type]
        return self._to_device(fetch_batch(dataset, idx))

    def _to_device(self, batch: dict[str, Any]) -> dict[str, Any]:
        return {k: v.to(self._device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}

    def _all_reduce_grads(self, params: Iterable[torch.nn.Parameter]) -> None:
        """Average gradients across DDP ranks so every rank's network stays identical."""
        if self._world_size == 1:
            return
        grads = [p.grad for p in params if p.grad is not None]
        flat = torch.cat([g.flatten() for g in grads])
        torch.distributed.all_reduce(flat)
        flat /= self._world_size
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def _over_union(self, fn: Callable[[dict[str, Any]], Tensor], chunk: int, width: int = 1) -> Tensor:
        """``fn`` on every union sample in batches; under DDP each rank does a contiguous
        shard and the shards are all-gathered, so every rank ends with the same tensor.
        ``fn`` gives ``width`` values per sample: the result is ``[n]`` (width 1) or ``[n, width]``."""
        n = len(self.union)
        per_rank = -(-n // self._world_size)
        start, stop = self._rank * per_rank, min(n, (self._rank + 1) * per_rank)
        parts = [torch.empty(0, width, device=self._device)]
        with torch.no_grad():
            for lo in range(start, stop, chunk):
                idx = torch.arange(lo, min(stop, lo + chunk))
                parts.append(fn(self._to_device(fetch_batch(self.union, idx))).float().reshape(len(idx), width))
        mine = torch.cat(parts)
        if self._world_size > 1:
            padded = torch.zeros(per_rank, width, device=self._device)
            padded[: len(mine)] = mine
            gathered = [torch.empty_like(padded) for _ in range(self._world_size)]
            torch.distributed.all_gather(gathered, padded)
            mine = torch.cat(gathered)[:n]
        return mine.squeeze(1) if width == 1 else mine

    def _set_union_weights(self, w: Tensor, *, check_ranking: bool = False) -> None:
        """Keep ``w`` as every union sample's weight. ``check_ranking``: ``w`` comes from a network
        just fitted in sample on :attr:`expert` (label 1) against the union, so the union's own
        trusted part should rank high; see :meth:`_warn_if_trusted_ranked_low`."""
        self._weights = w.detach().to(self._device)
        if self.sampler is not None:
            self.sampler.set_weights(self._weights.cpu())
        if check_ranking and not self._swap_warned:
            self._warn_if_trusted_ranked_low()

    # A ranking this far below chance (AUC < 0.4, z < -3) is neither noise (chance stays within
    # |z| ~ 1) nor estimation error: fitted in sample, correct runs rank the trusted part far above
    # (paper's discriminator 0.98-1.00 and DemoDICE 0.77-1.00 on MuJoCo with 50 trusted transitions,
    # 1.00 on the vision stand-in, 0.65-0.86 on the digits job's data), swapped ones 0.13-0.39.
    _SWAP_AUC, _SWAP_Z = 0.4, -3.0

    def _warn_if_trusted_ranked_low(self) -> None:
        """Warn (once per fit) when the weights rank the union's trusted part clearly *below* its
        supplementary part. The network was fitted to score :attr:`expert` high, so that happens
        when the union's trusted part is not that set: ``make_union(supplementary, trusted)``,
        or the callback given the supplementary set as ``expert``."""
        assert self._weights is not None
        is_e = self.union.is_expert
        if bool(is_e.all()):
            return
        auc, z = rank_auc(self._weights, is_e)
        if not (auc < self._SWAP_AUC and z < self._SWAP_Z):
            return
        self._swap_warned = True
        w = self._weights.detach().float().cpu()
        n_e = len(self.expert)  # type: ignore[arg-type]
        rank_zero_warn(
            f"After fitting, {type(self).__name__}'s weights rank the union's trusted samples below its "
            f"supplementary ones (AUC trusted vs supplementary {float(auc):.2f}, z = {float(z):.1f}; mean weight "
            f"{float(w[is_e].mean()):.3g} on the union's {int(is_e.sum())} trusted samples, {float(w[~is_e].mean()):.3g} "
            f"on its {int((~is_e).sum())} supplementary ones). The weighting network was fitted to score the callback's "
            f"`expert` set ({n_e} samples) high, so the union's trusted part is probably not that set: the trusted and "
            "supplementary sets look swapped. Build the union as make_union(trusted, supplementary) and pass the same "
            "trusted set first to the callback: "
            f"{type(self).__name__}(trusted, union, ...)",
            category=UserWarning,
        )

    def weight_metrics(self) -> dict[str, float]:
        """Metrics of the current union weights (``weights/...``); empty before the first fit
        has any (raises on a callback never attached to a Trainer).

        ``weights/ess`` is Kish's effective sample size as a fraction of the union size;
        ``weights/auc_expert_vs_supplementary`` is how well the weights rank expert above
        supplementary samples; with known corruption, ``weights/auc_clean_vs_corrupted`` is
        how well they rank clean supplementary samples above corrupted ones.
        """
        if self._weights is None:
            if not self._attached:
                raise RuntimeError(
                    f"{type(self).__name__}.weight_metrics(): this callback has not been attached to a fit yet, "
                    "so it has no weights; pass it to Trainer(callbacks=[...]) and call trainer.fit first"
                )
            return {}
        w = self._weights.detach().float().cpu()
        is_e = self.union.is_expert
        out = {
            "weights/ess": float(effective_sample_size(w)) / len(w),
            "weights/mean_expert": float(w[is_e].mean()),
            "weights/max": float(w.max()),
            "weights/frac_zero": float((w == 0).float().mean()),
        }
        if (~is_e).any():
            out["weights/mean_supplementary"] = float(w[~is_e].mean())
            out["weights/auc_expert_vs_supplementary"] = float(binary_auroc(w, is_e.long()))
        bad = self.union.is_corrupted
        if bad is not None:
            supp = ~is_e
            if bad[supp].any() and (~bad[supp]).any():
                out["weights/mean_clean"] = float(w[supp & ~bad].mean())
                out["weights/mean_corrupted"] = float(w[bad].mean())
                out["weights/auc_clean_vs_corrupted"] = float(binary_auroc(w[supp], (~bad[supp]).long()))
        return out

    def _base_state(self) -> dict[str, Any]:
        return {"weights": self.weights, "data": self._data_fingerprint()}

    def _load_base_state(self, state: dict[str, Any]) -> None:
        self._check_data(state)
        if state.get("weights") is not None:
            self._set_union_weights(state["weights"])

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
