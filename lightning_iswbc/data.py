"""Expert/union tagging and the datasets the callbacks and learners read.

Contract: every sample is a dict. Union samples carry ``index`` (position in the union)
and ``is_expert`` (bool); the callbacks add ``weight``. The union is the expert samples
first (indices ``0 .. n_E - 1``), then the supplementary ones.

Two kinds of dataset:

- :class:`TensorDictDataset` holds a dict of equal-length tensors and answers a whole
  batch of indices with one indexing operation per key (``__getitems__``), which is what
  PyTorch's ``DataLoader`` asks for when a dataset defines it. Use it with
  ``collate_fn=batch_collate``; for MLP-sized models it is many times faster than
  collating sample by sample.
- Any map-style dataset returning dicts (images on disk, ...) works too, through
  :class:`UnionDataset`.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, default_collate

__all__ = [
    "TensorDictDataset",
    "UnionDataset",
    "batch_collate",
    "fetch_batch",
    "make_union",
]

Sample = dict[str, Any]


class _Batch(dict):
    """A batch from ``__getitems__``: a dict that says how to collate it when asked for sample 0."""

    def __missing__(self, key: Any) -> Any:
        if isinstance(key, int):
            raise KeyError(
                f"{key}: this batch is already collated (a TensorDictDataset or make_union answers a whole batch "
                "at once), but the DataLoader's collate_fn treats it as a list of samples. Build the loader with "
                "DataLoader(..., collate_fn=lightning_iswbc.batch_collate)"
            )
        raise KeyError(key)


class TensorDictDataset(Dataset[Sample]):
    """A dict of tensors with a shared first dimension, indexed a whole batch at a time.

    Args:
        tensors: a mapping from key to tensor; every tensor has the same length.

    Raises:
        ValueError: if there is no tensor or their lengths differ.

    Example:
        >>> ds = TensorDictDataset({"x": torch.arange(6.0).reshape(3, 2), "y": torch.tensor([0, 1, 0])})
        >>> ds.__getitems__([2, 0])["y"]
        tensor([0, 0])
        >>> loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=batch_collate)
        >>> next(iter(loader))["x"]
        tensor([[0., 1.],
                [2., 3.]])
    """

    def __init__(self, tensors: Mapping[str, Tensor]) -> None:
        if not tensors:
            raise ValueError("TensorDictDataset needs at least one tensor")
        lengths = {k: len(v) for k, v in tensors.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"all tensors should have the same length, got {lengths}")
        # NumPy's float64 becomes torch's default dtype (float32), as it would in a float32 module.
        self.tensors = {k: _as_tensor(v) for k, v in tensors.items()}
        for k, v in self.tensors.items():
            # In chunks of rows: a whole-tensor check would allocate a mask as large as the data.
            if v.is_floating_point() and any(not torch.isfinite(c).all() for c in v.split(1 << 18)):
                raise ValueError(f"`{k}` holds NaN or inf values; clean or drop those samples first")
        self._len = next(iter(lengths.values()))

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index: int) -> Sample:
        return {k: v[index] for k, v in self.tensors.items()}

    def __getitems__(self, indices: Sequence[int] | Tensor) -> Sample:
        idx = torch.as_tensor(indices, dtype=torch.long)
        return _Batch({k: v[idx] for k, v in self.tensors.items()})


def _as_tensor(v: Any) -> Tensor:
    if isinstance(v, np.ndarray) and v.dtype == np.float64:
        return torch.as_tensor(v, dtype=torch.get_default_dtype())
    return torch.as_tensor(v)


def batch_collate(batch: Sample | list[Sample]) -> Sample:
    """``collate_fn`` that passes a ready batch (from ``__getitems__``) through unchanged."""
    if isinstance(batch, dict):
        return batch
    return default_collate(batch)


def fetch_batch(dataset: Dataset[Sample], indices: Tensor) -> Sample:
    """One batch from ``dataset`` at ``indices``: one indexing op when the dataset allows it."""
    getitems = getattr(dataset, "__getitems__", None)
    if getitems is not None:
        return batch_collate(getitems(indices.tolist()))
    return default_collate([dataset[int(i)] for i in indices])


def has_field(dataset: Dataset[Sample], key: str) -> bool:
    """Whether the samples of ``dataset`` carry ``key`` (its tensors', or its first sample's)."""
    tensors = getattr(dataset, "tensors", None)
    if tensors is not None:
        return key in tensors
    return len(dataset) > 0 and key in fetch_batch(dataset, torch.arange(1))  # type: ignore[arg-type]


def read_field(dataset: Dataset[Sample], key: str, chunk: int = 4096) -> Tensor | None:
    """``key`` of every sample of ``dataset`` in index order: one tensor op for tensor datasets,
    batches of ``chunk`` otherwise; ``None`` when the samples have no such field."""
    tensors = getattr(dataset, "tensors", None)
    if tensors is not None:
        return tensors.get(key)
    if not has_field(dataset, key):
        return None
    n = len(dataset)  # type: ignore[arg-type]
    return torch.cat([torch.as_tensor(fetch_batch(dataset, torch.arange(lo, min(n, lo + chunk)))[key])
                      for lo in range(0, n, chunk)])  # fmt: skip


class UnionDataset(Dataset[Sample]):
    """Expert samples first, then supplementary ones, each tagged ``index`` and ``is_expert``.

    Build it with :func:`make_union`. Known corruption (``is_corrupted``) is kept on the
    dataset for diagnostics only and never put into a batch, so no learner can train on it.

    Attributes:
        num_expert: number of expert samples (they are the first ``num_expert`` indices).
        is_expert: bool tensor ``[len(self)]``.
        is_corrupted: bool tensor ``[len(self)]`` (False on expert samples), or ``None``
            when the caller does not know which samples are corrupted.
    """

    def __init__(
        self,
        expert: Dataset[Sample],
        supplementary: Dataset[Sample],
        is_corrupted: Tensor | None = None,
    ) -> None:
        n_e, n_s = _length(expert, "expert"), _length(supplementary, "supplementary")
        if n_e == 0:
            raise ValueError("the expert dataset is empty: ISW-BC needs at least one trusted sample")
        self.expert, self.supplementary = expert, supplementary
        self.num_expert = n_e
        self.is_expert = torch.arange(n_e + n_s) < n_e
        self.is_corrupted = None
        if is_corrupted is not None:
            flags = torch.as_tensor(is_corrupted, dtype=torch.bool).reshape(-1)
            if len(flags) != n_s:
                raise ValueError(
                    f"`is_corrupted` should flag each of the {n_s} supplementary samples, got {len(flags)}"
                )
            self.is_corrupted = torch.cat([torch.zeros(n_e, dtype=torch.bool), flags])
        _check_compatible(expert[0], supplementary[0] if n_s else None)
        # Whole batches at once when both sources can (a DataLoader then asks for them; see
        # batch_collate). Not for subclasses that bring their own.
        if "__getitems__" not in type(self).__dict__ and all(
            callable(getattr(d, "__getitems__", None)) for d in (expert, supplementary)
        ):
            self.__getitems__ = self._getitems

    def _getitems(self, indices: Sequence[int] | Tensor) -> Sample:
        idx = torch.as_tensor(indices, dtype=torch.long)
        idx = torch.where(idx < 0, idx + len(self), idx)
        is_e = idx < self.num_expert
        present = [(mask, fetch_batch(source, idx[mask] - offset))
                   for mask, source, offset in ((is_e, self.expert, 0), (~is_e, self.supplementary, self.num_expert))
                   if bool(mask.any())]  # fmt: skip
        out: dict[str, Any] = {}
        for k in present[0][1]:
            first = present[0][1][k]
            if isinstance(first, Tensor):
                out[k] = first.new_empty((len(idx), *first.shape[1:]))
                for mask, b in present:
                    out[k][mask] = b[k]
            else:  # lists (strings, paths) from default_collate
                merged: list[Any] = [None] * len(idx)
                for mask, b in present:
                    for pos, v in zip(mask.nonzero().reshape(-1).tolist(), b[k]):
                        merged[pos] = v
                out[k] = merged
        out["index"], out["is_expert"] = idx, is_e
        return _Batch(out)

    def __len__(self) -> int:
        return len(self.is_expert)

    def __getitem__(self, index: int) -> Sample:
        index = int(index)
        if index < 0:
            index += len(self)
        source = self.expert if index < self.num_expert else self.supplementary
        sample = dict(source[index if index < self.num_expert else index - self.num_expert])
        sample["index"] = torch.tensor(index)
        sample["is_expert"] = torch.tensor(index < self.num_expert)
        return sample


class _TensorUnion(UnionDataset, TensorDictDataset):
    """A union of two tensor datasets, stored concatenated so batches index once per key."""

    def __init__(self, expert: TensorDictDataset, supplementary: TensorDictDataset, is_corrupted: Tensor | None):
        UnionDataset.__init__(self, expert, supplementary, is_corrupted)
        tensors = {k: torch.cat([expert.tensors[k], supplementary.tensors[k]]) for k in expert.tensors}
        tensors["index"] = torch.arange(len(self.is_expert))
        tensors["is_expert"] = self.is_expert.clone()
        TensorDictDataset.__init__(self, tensors)

    __len__ = TensorDictDataset.__len__
    __getitem__ = TensorDictDataset.__getitem__


def make_union(
    expert: Dataset[Sample] | Mapping[str, Tensor],
    supplementary: Dataset[Sample] | Mapping[str, Tensor],
    *,
    is_corrupted: Tensor | Sequence[bool] | None = None,
) -> UnionDataset:
    """The union ``D_U = D_E ∪ D_S``, tagged with ``index`` and ``is_expert``.

    Args:
        expert: trusted samples: a dict of tensors or a map-style dataset of dicts.
        supplementary: imperfect samples, same keys and per-sample shapes.
        is_corrupted: optional flags over the supplementary samples, for diagnostics
            (weights on clean vs corrupted samples) only.

    Returns:
        A :class:`UnionDataset`; a :class:`TensorDictDataset` as well when both inputs
        are tensors (up to 1 GiB together; larger ones, e.g. memory-mapped, are indexed in
        place, never copied), so batches are fetched with one indexing operation.

    Raises:
        ValueError: on an empty expert set, keys or per-sample shapes that differ
            between the two sets, a mis-sized ``is_corrupted``, or a dataset that returns
            float64 tensors (dicts of float64 tensors are converted to float32 with a warning).

    Example:
        >>> u = make_union({"x": torch.zeros(2, 3)}, {"x": torch.ones(4, 3)})
        >>> len(u), u.num_expert, u.__getitems__([1, 2])["is_expert"].tolist()
        (6, 2, [True, False])
    """
    e = TensorDictDataset(_float32(expert, "expert")) if isinstance(expert, Mapping) else expert
    s = (TensorDictDataset(_float32(supplementary, "supplementary")) if isinstance(supplementary, Mapping)
         else supplementary)
    for name, ds in (("expert", e), ("supplementary", s)):
        if not isinstance(ds, TensorDictDataset) and _length(ds, name):
            doubles = [k for k, v in ds[0].items() if isinstance(v, Tensor) and v.dtype == torch.float64]
            if doubles:
                raise ValueError(f"the {name} dataset returns float64 tensors ({', '.join(doubles)}); a float32 "
                                 "module would fail on them (mat1 and mat2 must have the same dtype). Return float32 "
                                 "from its __getitem__ (tensor.float()), or pass a dict of tensors, which make_union "
                                 "converts")  # fmt: skip
    n_e, n_s = _length(e, "expert"), _length(s, "supplementary")
    if n_e > n_s:
        warnings.warn(
            f"make_union(expert, supplementary): the trusted set ({n_e} samples) is larger than the supplementary "
            f"one ({n_s}); ISW-BC expects a little trusted data and a lot of imperfect data. If the arguments "
            "are swapped, the weights come out upside down: call make_union(trusted, imperfect)",
            UserWarning,
            stacklevel=2,
        )
    flags = None if is_corrupted is None else torch.as_tensor(is_corrupted, dtype=torch.bool)
    if (isinstance(e, TensorDictDataset) and isinstance(s, TensorDictDataset)
            and tensor_bytes(e) + tensor_bytes(s) <= _CONCAT_BYTES):  # fmt: skip
        return _TensorUnion(e, s, flags)
    # Large (e.g. memory-mapped) tensors are not copied into one: the union indexes both in place.
    return UnionDataset(e, s, flags)


def _float32(data: Mapping[str, Any], name: str) -> dict[str, Any]:
    """``data`` with its float64 tensors as float32 (a float32 module cannot read float64), warning once."""
    doubles = [k for k, v in data.items() if isinstance(v, Tensor) and v.dtype == torch.float64]
    if doubles:
        warnings.warn(f"make_union: the {name} data's {', '.join(doubles)} are float64; converted to float32, the "
                      "dtype of torch's modules (convert them yourself to silence this)", UserWarning, stacklevel=3)  # fmt: skip
    return {k: v.float() if k in doubles else v for k, v in data.items()}


_CONCAT_BYTES = 1 << 30  # unions up to 1 GiB are stored concatenated (one index op per key)


def tensor_bytes(ds: TensorDictDataset) -> int:
    """Bytes held by a tensor dataset's tensors."""
    return sum(t.numel() * t.element_size() for t in ds.tensors.values())


def _length(ds: Dataset[Sample], name: str) -> int:
    try:
        return len(ds)  # type: ignore[arg-type]
    except TypeError as err:
        raise ValueError(f"the {name} dataset should be map-style with a length") from err


def _check_compatible(expert_sample: Any, supp_sample: Any) -> None:
    if not isinstance(expert_sample, Mapping):
        raise ValueError(
            f"samples should be dicts (e.g. {{'obs': ..., 'action': ...}}), got {type(expert_sample).__name__}"
        )
    reserved = {"index", "is_expert", "weight"} & set(expert_sample)
    if reserved:
        raise ValueError(f"sample keys {sorted(reserved)} are reserved for the union's tags; rename them")
    if supp_sample is None:
        return
    if set(expert_sample) != set(supp_sample):
        raise ValueError(
            f"expert and supplementary samples should have the same keys, got "
            f"{sorted(expert_sample)} and {sorted(supp_sample)}"
        )
    for k in expert_sample:
        se, ss = torch.as_tensor(expert_sample[k]).shape, torch.as_tensor(supp_sample[k]).shape
        if se != ss:
            raise ValueError(
                f"`{k}` has per-sample shape {tuple(se)} in the expert data but {tuple(ss)} in the "
                "supplementary data; they must match"
            )
