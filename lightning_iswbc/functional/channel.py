"""The label-noise channel: ``T[y, ỹ] = P(observed ỹ | clean y)``, and labels read through it."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["fit_label_channel", "through_channel"]


def through_channel(log_p: Tensor, log_t: Tensor, y: Tensor) -> Tensor:
    """``log Σ_y p(y|x_i) T[y, ỹ_i]`` ``[n]``: the observed labels ``ỹ`` ``[n]`` under clean-label
    log-probabilities ``log_p`` ``[n, C]`` passed through the channel ``log T`` ``[C, C]``."""
    return torch.logsumexp(log_p + log_t[:, y].T, dim=1)


def fit_label_channel(log_p: Tensor, y: Tensor, iters: int = 100, tol: float = 1e-6, prior: float = 1e-3) -> Tensor:
    """The label-noise channel ``T[y, ỹ] = P(observed ỹ | clean y)`` that maximises
    ``Σ_i log Σ_y p(y|x_i) T[y, ỹ_i]`` given clean-label log-probabilities ``log_p`` ``[n, C]`` and the
    observed labels ``y`` ``[n]``, by EM (the objective is concave in ``T``: no bad local optimum).
    ``prior`` is a pseudo-count per cell (a class never seen keeps a uniform row).

    Example:
        >>> p = torch.eye(3)[torch.tensor([0, 1, 2, 0, 1, 2])] * 0.98 + 0.01  # a sure classifier
        >>> fit_label_channel(p.log(), torch.tensor([0, 1, 2, 1, 1, 2])).diag().round(decimals=1)
        tensor([0.5000, 1.0000, 1.0000])
    """
    n, c = log_p.shape
    p = log_p.exp().double()
    y = y.to(p.device).long()
    t = torch.full((c, c), 0.5 / max(1, c - 1), dtype=p.dtype, device=p.device).fill_diagonal_(0.5)
    onehot = nn.functional.one_hot(y, c).to(p.dtype)  # [n, C]
    for _ in range(iters):
        q = p * t[:, y].T  # [n, C]: P(clean = y, observed ỹ_i | x_i)
        q = q / q.sum(1, keepdim=True).clamp_min(1e-300)
        counts = q.T @ onehot + prior  # [C clean, C observed]
        new = counts / counts.sum(1, keepdim=True)
        done = float((new - t).abs().max()) < tol
        t = new
        if done:
            break
    return t.clamp_min(1e-12).to(log_p.dtype)


