"""Weighting callbacks: ISW-BC's discriminator and the baselines' rules on the same pieces."""

from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.callbacks.discriminator import DiscriminatorCallback

__all__ = ["DiscriminatorCallback", "WeightingCallback"]
