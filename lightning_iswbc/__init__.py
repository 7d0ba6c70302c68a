"""lightning-iswbc: importance-sampling-weighted behavioural cloning (ISW-BC) for Lightning.

A little trusted data, a lot of imperfect data: an estimator tells them apart and every
imperfect sample is weighted by the density ratio it implies. :func:`fit_weights` gives the
weights as a library call; :class:`DiscriminatorCallback` puts them into a Lightning fit.
"""

from lightning_iswbc.baselines import DWBC, DemoDICE
from lightning_iswbc.callbacks import DemoDICECallback, DiscriminatorCallback, DWBCCallback, WeightingCallback
from lightning_iswbc.data import TensorDictDataset, UnionDataset, batch_collate, fetch_batch, make_union
from lightning_iswbc.discriminator import (
    Discriminator,
    IdentityEmbedding,
    OneHotEmbedding,
    RandomProjectionEmbedding,
    TargetEmbedding,
)
from lightning_iswbc.estimators import PaperDiscriminator, RatioEstimator, make_estimator
from lightning_iswbc.fit import WeightPostprocess, WeightResult, fit_weights, weight_metrics
from lightning_iswbc.module import HasFeatures, HasLogProb, weighted_mean
from lightning_iswbc.sampler import ImportanceWeightedSampler, SeededShuffleSampler

__version__ = "0.2.0"

__all__ = [
    "DWBC",
    "DWBCCallback",
    "DemoDICE",
    "DemoDICECallback",
    "Discriminator",
    "DiscriminatorCallback",
    "HasFeatures",
    "HasLogProb",
    "IdentityEmbedding",
    "ImportanceWeightedSampler",
    "OneHotEmbedding",
    "PaperDiscriminator",
    "RandomProjectionEmbedding",
    "RatioEstimator",
    "SeededShuffleSampler",
    "TargetEmbedding",
    "TensorDictDataset",
    "UnionDataset",
    "WeightPostprocess",
    "WeightResult",
    "WeightingCallback",
    "batch_collate",
    "fetch_batch",
    "fit_weights",
    "make_estimator",
    "make_union",
    "weight_metrics",
    "weighted_mean",
]
