"""DWBC's (Xu et al., 2022) discriminator loss and policy weights, as pure functions.

DWBC's discriminator ``d(s, a, log pi)`` is trained positive-unlabelled: expert samples
are positive, the supplementary set ``D_O`` (without the expert data) is unlabelled with
class prior ``eta``. Its policy loss is a weighted NLL over an expert batch and a ``D_O``
batch, each term averaged over its own batch:

    alpha * mean_E(-log pi) - mean_E(-log pi * (eta / (d_E (1 - d_E)) + 1))
        + mean_O(-log pi * (1 / (1 - d_O) - 1)),

so the per-sample weights are ``w_E = alpha - eta / (d_E (1 - d_E)) - 1`` and
``w_O = 1 / (1 - d_O) - 1`` (0 where ``d_O < 0.5``, as the published code does).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["dwbc_discriminator_loss", "dwbc_weights"]


def dwbc_discriminator_loss(d_expert: Tensor, d_other: Tensor, eta: float = 0.5) -> Tensor:
    """``mean(-log d_E + log(1 - d_E)) + mean(-log(1 - d_O) / eta)``; ``d`` are probabilities.

    Example:
        >>> round(dwbc_discriminator_loss(torch.tensor([0.5]), torch.tensor([0.5])).item(), 4)
        1.3863
    """
    if not 0 < eta < 1:
        raise ValueError(f"`eta` should be in (0, 1), got {eta}")
    return (-torch.log(d_expert) + torch.log(1 - d_expert)).mean() + (-torch.log(1 - d_other) / eta).mean()


def dwbc_weights(d_expert: Tensor, d_other: Tensor, alpha: float = 7.5, eta: float = 0.5) -> tuple[Tensor, Tensor]:
    """Per-sample NLL weights ``(w_E, w_O)`` of DWBC's policy loss (gradient-free).

    Example:
        >>> w_e, w_o = dwbc_weights(torch.tensor([0.5]), torch.tensor([0.4, 0.75]))
        >>> w_e.tolist(), w_o.tolist()
        ([4.5], [0.0, 3.0])
    """
    d_e, d_o = d_expert.detach(), d_other.detach()
    w_e = alpha - eta / (d_e * (1 - d_e)) - 1
    w_o = torch.where(d_o < 0.5, torch.zeros_like(d_o), 1 / (1 - d_o) - 1)
    return w_e, w_o
