"""Losses and gradient penalties against NumPy references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lightning_iswbc import functional as F


def np_softplus(x: np.ndarray) -> np.ndarray:
    return np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0)


def test_discriminator_loss_is_bce_expert_one_union_zero() -> None:
    rng = np.random.default_rng(0)
    le, lu = rng.normal(size=7), rng.normal(size=11)
    ref = -np.mean(np.log(1 / (1 + np.exp(-le)))) - np.mean(np.log(1 - 1 / (1 + np.exp(-lu))))
    np.testing.assert_allclose(F.discriminator_loss(torch.tensor(le), torch.tensor(lu)).item(), ref, rtol=1e-10)
    np.testing.assert_allclose(ref, np_softplus(-le).mean() + np_softplus(lu).mean(), rtol=1e-10)


def test_discriminator_loss_needs_both_sides() -> None:
    with pytest.raises(ValueError, match="at least one expert and one union"):
        F.discriminator_loss(torch.zeros(0), torch.zeros(3))


def test_optimal_discriminator_recovers_density_ratio() -> None:
    # Tabular check of Eq. 5: minimising the loss over free logits gives c = d_E / (d_E + d_U).
    d_e = torch.tensor([0.7, 0.2, 0.1], dtype=torch.float64)
    d_u = torch.tensor([0.3, 0.3, 0.4], dtype=torch.float64)
    logits = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([logits], max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = (d_e * torch.nn.functional.softplus(-logits)).sum() + (d_u * torch.nn.functional.softplus(logits)).sum()
        loss.backward()
        return loss

    opt.step(closure)
    np.testing.assert_allclose(F.density_ratio_from_logits(logits.detach()).numpy(), (d_e / d_u).numpy(), rtol=1e-5)


def test_gradient_penalty_points_linear_head_reference() -> None:
    # For a linear head x -> x @ a the gradient is a at every point: penalty (|a| - 1)^2.
    a = torch.tensor([3.0, 4.0], dtype=torch.float64)
    pen = F.gradient_penalty_points(lambda x: x @ a, torch.randn(5, 2, dtype=torch.float64))
    np.testing.assert_allclose(pen.item(), (5.0 - 1.0) ** 2)


def test_gradient_penalty_interpolates_reference() -> None:
    # Quadratic head f(x) = 0.5 |x|^2 has gradient x: compute the published interpolates by hand.
    g = torch.Generator().manual_seed(3)
    e, u = torch.randn(6, 3, dtype=torch.float64), torch.randn(6, 3, dtype=torch.float64)
    got = F.gradient_penalty_interpolates(lambda x: 0.5 * (x * x).sum(1), e, u, generator=g)
    g = torch.Generator().manual_seed(3)
    mix = torch.rand(6, 1, generator=g).double()
    perm = torch.randperm(6, generator=g)
    x = np.concatenate([(mix * e + (1 - mix) * u).numpy(), (mix * u[perm] + (1 - mix) * u).numpy()])
    ref = np.mean((np.linalg.norm(x, axis=1) - 1) ** 2)
    np.testing.assert_allclose(got.item(), ref, rtol=1e-10)


def test_gradient_penalty_is_differentiable_wrt_head_params() -> None:
    w = torch.tensor([2.0, 0.0], requires_grad=True)
    pen = F.gradient_penalty_interpolates(lambda x: x @ w, torch.randn(4, 2), torch.randn(4, 2))
    pen.backward()
    assert w.grad is not None and w.grad[0] > 0


def test_gradient_penalty_interpolates_needs_equal_batches() -> None:
    with pytest.raises(ValueError, match="same shape"):
        F.gradient_penalty_interpolates(lambda x: x.sum(1), torch.randn(4, 2), torch.randn(5, 2))


def test_weighted_nll_reference_and_shape_check() -> None:
    lp, w = np.array([-1.0, -2.0, -0.5]), np.array([0.0, 2.0, 1.0])
    np.testing.assert_allclose(F.weighted_nll(torch.tensor(lp), torch.tensor(w)).item(), -np.mean(w * lp))
    np.testing.assert_allclose(F.weighted_nll(torch.tensor(lp)).item(), -lp.mean())
    with pytest.raises(ValueError, match="per-sample shape"):
        F.weighted_nll(torch.zeros(3), torch.zeros(3, 1))
