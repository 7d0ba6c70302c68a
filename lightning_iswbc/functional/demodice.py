"""DemoDICE's (Kim et al., 2022) reward, advantage, ν loss and policy weights, as pure functions.

DemoDICE trains a cost network ``c(s, a)`` exactly like ISW-BC's discriminator (expert 1,
union 0) and reads a reward from it, ``r = -log(1/σ(D) - 1)``, which is the logit ``D``
itself. A state-value-like network ``ν(s)`` then minimises

    (1 + α) · log Σ_batch exp(adv / (1 + α)) + (1 - γ) · mean ν(s₀),
    adv = r + γ (1 - done) ν(s') - ν(s),

over union transitions (``s₀`` are initial states), and the policy is cloned with the
weights ``w = exp((adv - max adv) / (1 + α))``, divided by their mean.

The published code marks terminal states with an extra "absorbing" input flag; here a
``done`` mask on the bootstrap term plays that role (the two agree when the absorbing
state's value is 0).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["demodice_advantage", "demodice_nu_loss", "demodice_reward", "demodice_weights"]


def demodice_reward(cost_logits: Tensor) -> Tensor:
    """``r = -log(1/σ(D) - 1)`` for cost-network logits ``D``: equal to ``D``, gradient stopped.

    Example:
        >>> demodice_reward(torch.tensor([0.0, 2.0])).tolist()
        [0.0, 2.0]
    """
    return cost_logits.detach().float()


def demodice_advantage(
    reward: Tensor, nu: Tensor, nu_next: Tensor, done: Tensor | None = None, gamma: float = 0.99
) -> Tensor:
    """``adv = r + γ (1 - done) ν(s') - ν(s)``; ``done=None`` means no terminal transitions.

    Example:
        >>> demodice_advantage(torch.tensor([1.0]), torch.tensor([0.5]), torch.tensor([2.0]), gamma=0.5).tolist()
        [1.5]
    """
    if not 0 <= gamma < 1:
        raise ValueError(f"`gamma` should be in [0, 1), got {gamma}")
    if not reward.shape == nu.shape == nu_next.shape:
        raise ValueError(
            f"reward, nu and nu_next should have the same per-sample shape, got "
            f"{tuple(reward.shape)}, {tuple(nu.shape)} and {tuple(nu_next.shape)}"
        )
    not_done = 1.0 if done is None else 1.0 - done.reshape(nu_next.shape).to(nu_next.dtype)
    return reward + gamma * not_done * nu_next - nu


def demodice_nu_loss(adv: Tensor, nu_init: Tensor, alpha: float = 0.0, gamma: float = 0.99) -> Tensor:
    """``(1 + α) · logsumexp(adv / (1 + α)) + (1 - γ) · mean ν(s₀)`` (DemoDICE's ν objective).

    Example:
        >>> round(demodice_nu_loss(torch.zeros(2), torch.tensor([1.0]), gamma=0.9).item(), 4)  # log 2 + 0.1
        0.7931
    """
    if alpha <= -1:
        raise ValueError(f"`alpha` should be > -1, got {alpha}")
    if adv.numel() == 0 or nu_init.numel() == 0:
        raise ValueError("demodice_nu_loss needs at least one transition and one initial state")
    return (1 + alpha) * torch.logsumexp(adv / (1 + alpha), dim=0) + (1 - gamma) * nu_init.mean()


def demodice_weights(adv: Tensor, alpha: float = 0.0) -> Tensor:
    """``exp((adv - max adv) / (1 + α))`` divided by its mean (mean 1), gradient stopped.

    Example:
        >>> [round(v, 4) for v in demodice_weights(torch.tensor([0.0, 0.6931472])).tolist()]
        [0.6667, 1.3333]
    """
    if alpha <= -1:
        raise ValueError(f"`alpha` should be > -1, got {alpha}")
    a = adv.detach().float()
    w = torch.exp((a - a.max()) / (1 + alpha))
    return w / w.mean()
