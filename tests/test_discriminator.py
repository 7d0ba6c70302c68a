"""Discriminator networks and target embeddings."""

from __future__ import annotations

import pytest
import torch

from lightning_iswbc import Discriminator, IdentityEmbedding, OneHotEmbedding, RandomProjectionEmbedding
from lightning_iswbc.discriminator import make_target_embedding


def test_random_projection_is_frozen_and_seeded() -> None:
    a, b = RandomProjectionEmbedding(5, dim=16, seed=1), RandomProjectionEmbedding(5, dim=16, seed=1)
    assert torch.equal(a(torch.tensor([0, 4])), b(torch.tensor([0, 4])))
    assert list(a.parameters()) == [] and "projection" in a.state_dict()
    assert torch.equal(a(torch.tensor([3])), a.projection[3:4])


def test_onehot_rejects_out_of_range_and_fractional_labels() -> None:
    with pytest.raises(ValueError, match=r"labels should lie in \[0, 3\)"):
        OneHotEmbedding(3)(torch.tensor([3]))
    with pytest.raises(ValueError, match="integer labels"):
        OneHotEmbedding(3)(torch.tensor([0.5]))


def test_depth_and_width_configurable() -> None:
    emb = IdentityEmbedding(2)
    linear = Discriminator(3, emb, hidden_sizes=())
    deep = Discriminator(3, emb, hidden_sizes=(8, 8))
    assert sum(isinstance(m, torch.nn.Linear) for m in linear.modules()) == 1
    assert sum(isinstance(m, torch.nn.Linear) for m in deep.modules()) == 3
    assert deep(torch.randn(4, 3), torch.randn(4, 2)).shape == (4,)


def test_encoder_and_input_checks() -> None:
    disc = Discriminator(6, OneHotEmbedding(2), hidden_sizes=(4,), encoder=torch.nn.Linear(3, 6))
    assert disc(torch.randn(5, 3), torch.tensor([0, 1, 0, 1, 0])).shape == (5,)
    with pytest.raises(ValueError, match="expects 3 input features per sample, got 4"):
        Discriminator(3, OneHotEmbedding(2))(torch.randn(2, 4), torch.tensor([0, 1]))


def test_make_target_embedding_errors() -> None:
    with pytest.raises(ValueError, match="needs `num_classes`"):
        make_target_embedding("onehot")
    with pytest.raises(ValueError, match="should be 'identity'"):
        make_target_embedding("bogus", dim=2)
    assert make_target_embedding("random_projection", num_classes=4).out_dim == 512
