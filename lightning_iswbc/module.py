"""What a LightningModule provides to the weighting callbacks, and the helper it calls.

A learner computes its per-sample loss and reduces it with :func:`weighted_mean`; with no
callback the batch has no ``weight`` and the learner is plain BC (on expert data) or NBCU
(on the union). Options that need more of the module check for these methods in ``setup``:

- ``features(x) -> Tensor``: the shared-backbone discriminator reads the learner's own
  features, with the gradient stopped (:class:`HasFeatures`);
- ``log_prob(batch) -> Tensor``: per-sample log-likelihood, for DWBC (:class:`HasLogProb`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from torch import Tensor

from lightning_iswbc.functional.losses import weighted_nll

__all__ = ["HasFeatures", "HasLogProb", "require_method", "weighted_mean"]


@runtime_checkable
class HasFeatures(Protocol):
    """A module whose ``features(x)`` returns ``[n, d]`` features (shared backbone)."""

    def features(self, x: Tensor) -> Tensor: ...


@runtime_checkable
class HasLogProb(Protocol):
    """A module whose ``log_prob(batch)`` returns the per-sample log-likelihood ``[n]``."""

    def log_prob(self, batch: Mapping[str, Any]) -> Tensor: ...


def require_method(module: object, protocol: type, option: str) -> None:
    """Raise a ``TypeError`` naming the method to add when ``module`` lacks ``protocol``'s."""
    if not isinstance(module, protocol):
        method = next(n for n in ("features", "log_prob") if n in protocol.__dict__)
        signature = "features(self, x) -> Tensor" if method == "features" else "log_prob(self, batch) -> Tensor"
        raise TypeError(
            f"{option} needs the LightningModule to define `{signature}`; "
            f"{type(module).__name__} has no `{method}`. Add it to the module, or turn the option off."
        )


def weighted_mean(per_sample_loss: Tensor, batch: Mapping[str, Any]) -> Tensor:
    """Reduce a per-sample loss with the batch's ``weight`` (1 when absent).

    ``mean(w * loss)`` over the batch, the reduction of the paper's Eq. 3 and of the
    published code. Call it from ``training_step``; it is what makes a module BC, NBCU,
    ISW-BC, DemoDICE or DWBC depending only on the data and the callback.

    Args:
        per_sample_loss: ``[n]``, one loss per sample (e.g. ``-log_prob``).
        batch: the training batch; ``batch["weight"]`` is used when present.

    Example:
        >>> import torch
        >>> weighted_mean(torch.tensor([1.0, 3.0]), {"weight": torch.tensor([0.0, 2.0])})
        tensor(3.)
        >>> weighted_mean(torch.tensor([1.0, 3.0]), {})
        tensor(2.)
    """
    return weighted_nll(-per_sample_loss, batch.get("weight"))
