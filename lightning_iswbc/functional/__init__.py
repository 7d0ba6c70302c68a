"""Pure tensor maths of importance-weighted learning: no Lightning, no state."""

from lightning_iswbc.functional.channel import fit_label_channel, through_channel
from lightning_iswbc.functional.demodice import (
    demodice_advantage,
    demodice_nu_loss,
    demodice_reward,
    demodice_weights,
)
from lightning_iswbc.functional.dwbc import dwbc_discriminator_loss, dwbc_weights
from lightning_iswbc.functional.losses import (
    discriminator_accuracy,
    discriminator_loss,
    gradient_penalty_interpolates,
    gradient_penalty_points,
    weighted_nll,
)
from lightning_iswbc.functional.weights import (
    clip_weights,
    density_ratio_from_logits,
    effective_sample_size,
    importance_weights,
    rank_auc,
    self_normalize,
    threshold_weights,
)

__all__ = [
    "clip_weights",
    "demodice_advantage",
    "demodice_nu_loss",
    "demodice_reward",
    "demodice_weights",
    "density_ratio_from_logits",
    "discriminator_accuracy",
    "discriminator_loss",
    "dwbc_discriminator_loss",
    "dwbc_weights",
    "effective_sample_size",
    "fit_label_channel",
    "gradient_penalty_interpolates",
    "gradient_penalty_points",
    "importance_weights",
    "rank_auc",
    "self_normalize",
    "threshold_weights",
    "through_channel",
    "weighted_nll",
]
