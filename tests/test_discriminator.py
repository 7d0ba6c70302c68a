"""Discriminator networks and target embeddings."""

from __future__ import annotations

import copy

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


def test_paper_discriminator_build_step_and_state() -> None:
    from lightning_iswbc import PaperDiscriminator, make_union
    from lightning_iswbc.estimators import FitContext

    g = torch.Generator().manual_seed(0)
    xe, ye = torch.randn(16, 3, generator=g) + 2, torch.randn(16, 2, generator=g)
    xu, yu = torch.randn(16, 3, generator=g), torch.randn(16, 2, generator=g)
    ctx = FitContext(make_union({"obs": xe, "action": ye}, {"obs": xu, "action": yu}), seed=5)
    e, u = {"obs": xe, "action": ye}, {"obs": xu, "action": yu}
    torch.manual_seed(123)
    before = torch.rand(1)
    a = PaperDiscriminator(hidden_sizes=(8,), gradient_penalty="interpolates")
    a.prepare(ctx)
    torch.manual_seed(123)
    assert torch.equal(torch.rand(1), before)  # the seeded build leaves the global RNG alone
    b = PaperDiscriminator(hidden_sizes=(8,), gradient_penalty="interpolates")
    b.prepare(ctx)
    assert all(torch.equal(p, q) for p, q in zip(a.network_.parameters(), b.network_.parameters()))  # type: ignore[union-attr]
    pre = a.logits(ctx, u).detach()
    assert torch.equal(a.step(ctx, e, u), pre)  # the step returns the union logits before its update
    assert not torch.equal(a.logits(ctx, u), pre) and a.num_steps == 1
    for _ in range(200):
        a.step(ctx, e, u)
    assert a.logits(ctx, e).mean() > a.logits(ctx, u).mean() + 0.5  # expert is high
    b.load_state_dict(copy.deepcopy(a.state_dict()))  # as a checkpoint would: no tensor shared with a
    assert b.num_steps == 201 and torch.equal(b.logits(ctx, u), a.logits(ctx, u))
    a.step(ctx, e, u), b.step(ctx, e, u)  # the optimiser state came along too
    assert torch.equal(b.logits(ctx, u), a.logits(ctx, u))
    with pytest.raises(FloatingPointError, match="discriminator loss became"):
        a.step(ctx, {"obs": xe * float("nan"), "action": ye}, u)
    with pytest.raises(ValueError, match="gradient_penalty"):
        PaperDiscriminator(gradient_penalty="both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="a ready `network` was given"):
        PaperDiscriminator(hidden_sizes=(4,), network=a.network_)
    # A given network is copied: the estimator can be cloned and refitted.
    c = PaperDiscriminator(network=a.network_)
    c.prepare(ctx)
    assert c.network_ is not a.network_ and torch.equal(c.logits(ctx, u), a.logits(ctx, u))
