"""Union tagging, whole-batch datasets and their input checks."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from lightning_iswbc import TensorDictDataset, UnionDataset, batch_collate, fetch_batch, make_union


class DictDataset(Dataset):
    def __init__(self, x: torch.Tensor, y: torch.Tensor) -> None:
        self.x, self.y = x, y

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"obs": self.x[i], "action": self.y[i]}


def test_tensor_union_tags_index_and_expert() -> None:
    u = make_union({"obs": torch.zeros(3, 2), "action": torch.zeros(3)}, {"obs": torch.ones(5, 2), "action": torch.ones(5)})
    assert isinstance(u, TensorDictDataset) and isinstance(u, UnionDataset)
    batch = next(iter(DataLoader(u, batch_size=8, collate_fn=batch_collate)))
    assert batch["index"].tolist() == list(range(8))
    assert batch["is_expert"].tolist() == [True] * 3 + [False] * 5
    assert torch.equal(batch["obs"][3:], torch.ones(5, 2))


def test_map_style_union_matches_tensor_union() -> None:
    x, y = torch.randn(10, 3), torch.arange(10)
    generic = make_union(DictDataset(x[:4], y[:4]), DictDataset(x[4:], y[4:]))
    fast = make_union({"obs": x[:4], "action": y[:4]}, {"obs": x[4:], "action": y[4:]})
    assert not isinstance(generic, TensorDictDataset)
    idx = torch.tensor([7, 0, 5])
    a, b = fetch_batch(generic, idx), fetch_batch(fast, idx)
    for k in ("obs", "action", "index", "is_expert"):
        assert torch.equal(a[k], b[k]), k


def test_corruption_flags_stay_off_the_batch() -> None:
    u = make_union({"obs": torch.zeros(2, 1)}, {"obs": torch.ones(3, 1)}, is_corrupted=[True, False, True])
    assert u.is_corrupted is not None and u.is_corrupted.tolist() == [False, False, True, False, True]
    assert "is_corrupted" not in u[4]
    with pytest.raises(ValueError, match="should flag each of the 3"):
        make_union({"obs": torch.zeros(2, 1)}, {"obs": torch.ones(3, 1)}, is_corrupted=[True])


def test_empty_expert_set_is_rejected() -> None:
    with pytest.raises(ValueError, match="expert dataset is empty"):
        make_union(DictDataset(torch.zeros(0, 2), torch.zeros(0)), DictDataset(torch.ones(3, 2), torch.ones(3)))


def test_mismatched_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match=r"`obs` has per-sample shape \(2,\) in the expert data but \(3,\)"):
        make_union({"obs": torch.zeros(2, 2)}, {"obs": torch.zeros(4, 3)})
    with pytest.raises(ValueError, match="same keys"):
        make_union({"obs": torch.zeros(2, 2)}, {"state": torch.zeros(4, 2)})


def test_non_finite_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="`obs` holds NaN or inf"):
        make_union({"obs": torch.zeros(2, 2)}, {"obs": torch.tensor([[0.0, float("inf")]])})


def test_reserved_keys_and_unequal_lengths() -> None:
    with pytest.raises(ValueError, match="reserved"):
        make_union({"index": torch.zeros(2)}, {"index": torch.zeros(2)})
    with pytest.raises(ValueError, match="same length"):
        TensorDictDataset({"a": torch.zeros(2), "b": torch.zeros(3)})


def test_a_large_union_indexes_its_sources_in_place(monkeypatch: pytest.MonkeyPatch) -> None:
    import lightning_iswbc.data as data

    monkeypatch.setattr(data, "_CONCAT_BYTES", 0)  # every tensor union counts as large
    e = {"x": torch.arange(6.0).reshape(3, 2), "y": torch.tensor([0, 1, 2])}
    s = {"x": torch.arange(10.0, 20.0).reshape(5, 2), "y": torch.tensor([3, 4, 5, 6, 7])}
    u = make_union(e, s)
    assert not hasattr(u, "tensors")  # not concatenated
    b = u.__getitems__([4, 0, 7, 2])
    assert b["y"].tolist() == [4, 0, 7, 2] and b["is_expert"].tolist() == [False, True, False, True]
    assert b["index"].tolist() == [4, 0, 7, 2]
    assert torch.equal(b["x"][0], s["x"][1])
    loader = torch.utils.data.DataLoader(u, batch_size=4, collate_fn=batch_collate)
    assert [bb["index"].tolist() for bb in loader] == [[0, 1, 2, 3], [4, 5, 6, 7]]


def test_read_field_reads_every_sample_in_order_or_says_none(monkeypatch: pytest.MonkeyPatch) -> None:
    import lightning_iswbc.data as data

    e = {"x": torch.arange(6.0).reshape(3, 2), "y": torch.tensor([0, 1, 2])}
    s = {"x": torch.arange(10.0, 20.0).reshape(5, 2), "y": torch.tensor([3, 4, 5, 6, 7])}
    assert data.read_field(make_union(e, s), "y").tolist() == list(range(8))  # one tensor op
    monkeypatch.setattr(data, "_CONCAT_BYTES", 0)  # a union indexed in place: read in batches
    large = make_union(e, s)
    assert data.read_field(large, "y", chunk=3).tolist() == list(range(8))
    assert data.read_field(large, "missing") is None and data.read_field(make_union(e, s), "missing") is None
    plain = DictDataset(torch.zeros(5, 2), torch.arange(5))
    assert data.read_field(plain, "action", chunk=2).tolist() == [0, 1, 2, 3, 4]
