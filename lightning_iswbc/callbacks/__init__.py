"""Weighting callbacks: ISW-BC's estimators and the baselines' rules on the same pieces."""

from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.callbacks.demodice import DemoDICECallback
from lightning_iswbc.callbacks.discriminator import DiscriminatorCallback
from lightning_iswbc.callbacks.dwbc import DWBCCallback

__all__ = ["DWBCCallback", "DemoDICECallback", "DiscriminatorCallback", "WeightingCallback"]
