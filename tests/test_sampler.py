"""ImportanceWeightedSampler: distribution, determinism, validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lightning_iswbc import ImportanceWeightedSampler


def test_draws_follow_weights() -> None:
    w = torch.tensor([0.0, 1.0, 2.0, 7.0])
    draws = np.array(list(ImportanceWeightedSampler(w, num_samples=200_000, seed=1)))
    freq = np.bincount(draws, minlength=4) / len(draws)
    np.testing.assert_allclose(freq, (w / w.sum()).numpy(), atol=4e-3)
    assert freq[0] == 0


def test_deterministic_in_seed_and_epoch() -> None:
    w = torch.rand(50) + 0.1
    a, b = ImportanceWeightedSampler(w, 30, seed=5), ImportanceWeightedSampler(w, 30, seed=5)
    assert list(a) == list(b)
    a.set_epoch(3)
    b.set_epoch(3)
    assert list(a) == list(b)
    e0 = list(ImportanceWeightedSampler(w, 30, seed=5))
    assert list(a) != e0
    # (seed 0, epoch 1) is not (seed 1, epoch 0): the seed is hashed with the epoch.
    s0 = ImportanceWeightedSampler(w, 30, seed=0)
    s0.set_epoch(1)
    assert list(s0) != list(ImportanceWeightedSampler(w, 30, seed=1))


def test_weights_updatable_between_epochs() -> None:
    s = ImportanceWeightedSampler(torch.ones(4), 100, seed=0)
    s.set_weights(torch.tensor([0.0, 0.0, 1.0, 0.0]))
    assert set(s) == {2}
    with pytest.raises(ValueError, match="expected 4 weights"):
        s.set_weights(torch.ones(5))


@pytest.mark.parametrize(
    ("weights", "match"),
    [
        (torch.ones(2, 2), "1-D"),
        (torch.tensor([1.0, float("nan")]), "NaN or inf"),
        (torch.tensor([1.0, -1.0]), "non-negative"),
        (torch.zeros(3), "every weight is zero"),
    ],
)
def test_rejects_bad_weights(weights: torch.Tensor, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ImportanceWeightedSampler(weights, 10)


def test_rejects_bad_num_samples() -> None:
    with pytest.raises(ValueError, match="positive integer"):
        ImportanceWeightedSampler(torch.ones(3), 0)


def test_infinite_sampler_has_no_length_and_says_why() -> None:
    s = ImportanceWeightedSampler(torch.tensor([1.0, 3.0]), None, seed=0)
    it = iter(s)
    assert len([next(it) for _ in range(70_000)]) == 70_000
    with pytest.raises(TypeError, match="under DDP each rank must shard a finite draw"):
        len(s)


def test_state_dict_round_trip() -> None:
    s = ImportanceWeightedSampler(torch.rand(20) + 0.1, 15, seed=9)
    s.set_epoch(4)
    t = ImportanceWeightedSampler(torch.ones(20), 15, seed=0)
    t.load_state_dict(s.state_dict())
    assert list(t) == list(s)
