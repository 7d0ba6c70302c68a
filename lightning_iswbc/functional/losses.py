"""Losses of the discriminator and of the weighted learner, as pure tensor functions."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "discriminator_accuracy",
    "discriminator_loss",
    "gradient_penalty_interpolates",
    "gradient_penalty_points",
    "weighted_nll",
]


def discriminator_loss(logits_expert: Tensor, logits_union: Tensor) -> Tensor:
    """Binary cross-entropy with expert samples labelled 1 and union samples labelled 0.

    The negative of the paper's Eq. 4 objective, each side averaged over its own batch:
    ``mean(softplus(-l_E)) + mean(softplus(l_U))``.

    Args:
        logits_expert: logits of a batch of expert samples, shape ``[n_E]``.
        logits_union: logits of a batch of union samples, shape ``[n_U]``.

    Example:
        >>> round(discriminator_loss(torch.zeros(3), torch.zeros(5)).item(), 4)  # 2 log 2
        1.3863
    """
    if logits_expert.numel() == 0 or logits_union.numel() == 0:
        raise ValueError("discriminator_loss needs at least one expert and one union sample")
    return F.softplus(-logits_expert).mean() + F.softplus(logits_union).mean()


def discriminator_accuracy(logits_expert: Tensor, logits_union: Tensor) -> tuple[Tensor, Tensor]:
    """Fractions of expert samples called expert (logit > 0) and of union samples called union.

    Since the union contains the expert data, ``acc_union`` cannot reach 1 at the optimum.
    """
    return (logits_expert > 0).float().mean(), (logits_union <= 0).float().mean()


def gradient_penalty_points(head: Callable[[Tensor], Tensor], inputs: Tensor) -> Tensor:
    """Gradient penalty at the batch points, as the paper writes it (Appendix H.1.1).

    ``mean_i (||d logit / d x_i|| - 1)^2`` over the rows of ``inputs``.

    Args:
        head: maps a ``[n, d]`` input to ``[n]`` logits; differentiable.
        inputs: the points, ``[n, d]``; they need not require grad.
    """
    x = inputs.detach().requires_grad_(True)
    return _unit_gradient_norm_penalty(head, x)


def gradient_penalty_interpolates(
    head: Callable[[Tensor], Tensor],
    expert: Tensor,
    union: Tensor,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Gradient penalty on expert/union interpolates, as the published ISW-BC code does.

    With ``u ~ U(0, 1)`` per row, ``x1 = u * expert + (1 - u) * union`` and
    ``x2 = u * shuffled(union) + (1 - u) * union``; the penalty is
    ``mean((||d logit / d x|| - 1)^2)`` over the rows of both.

    Args:
        head: maps ``[n, d]`` inputs to ``[n]`` logits; differentiable.
        expert: ``[n, d]`` expert inputs.
        union: ``[n, d]`` union inputs; same shape as ``expert``.
        generator: for ``u`` and the shuffle (deterministic runs).

    Raises:
        ValueError: if the two batches differ in shape.
    """
    if expert.shape != union.shape:
        raise ValueError(
            "the interpolate gradient penalty needs expert and union batches of the same "
            f"shape, got {tuple(expert.shape)} and {tuple(union.shape)}; draw as many expert "
            "as union samples, or use gradient_penalty='points'"
        )
    n = expert.shape[0]
    u = torch.rand(n, 1, generator=generator, device="cpu").to(expert)
    perm = torch.randperm(n, generator=generator, device="cpu").to(expert.device)
    union = union.detach()
    x1 = u * expert.detach() + (1 - u) * union
    x2 = u * union[perm] + (1 - u) * union
    x = torch.cat([x1, x2]).requires_grad_(True)
    return _unit_gradient_norm_penalty(head, x)


def weighted_nll(log_prob: Tensor, weight: Tensor | None = None) -> Tensor:
    """The weighted negative log-likelihood of Eq. 3: ``-mean(w * log pi)``.

    The mean is over the batch (not divided by ``sum w``), as in the published code, so the
    loss scale follows the weights; a batch with all-zero weights gives a zero loss.

    Args:
        log_prob: per-sample log-likelihood, shape ``[n]``.
        weight: per-sample weights, shape ``[n]``; ``None`` means 1 (plain BC / NBCU).

    Example:
        >>> weighted_nll(torch.tensor([-1.0, -3.0]), torch.tensor([2.0, 0.0]))
        tensor(1.)
    """
    if weight is None:
        return -log_prob.mean()
    if weight.shape != log_prob.shape:
        raise ValueError(
            f"`weight` should have the per-sample shape {tuple(log_prob.shape)} of the loss, "
            f"got {tuple(weight.shape)}"
        )
    return -(weight.detach() * log_prob).mean()


def _unit_gradient_norm_penalty(head: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    with torch.enable_grad():
        out = head(x)
        (grad,) = torch.autograd.grad(out.sum(), x, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - 1.0) ** 2).mean()
