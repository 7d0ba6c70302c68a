"""lightning-iswbc: importance-sampling-weighted behavioural cloning (ISW-BC) for Lightning.

A little trusted data, a lot of imperfect data: a discriminator tells them apart and
every imperfect sample is weighted by the density ratio it implies.
"""

from lightning_iswbc.callbacks import DemoDICECallback, DiscriminatorCallback, DWBCCallback, WeightingCallback
from lightning_iswbc.data import TensorDictDataset, UnionDataset, batch_collate, fetch_batch, make_union
from lightning_iswbc.discriminator import (
    Discriminator,
    IdentityEmbedding,
    InSampleDiscriminator,
    OneHotEmbedding,
    RandomProjectionEmbedding,
    TargetEmbedding,
)
from lightning_iswbc.module import HasFeatures, HasLogProb, weighted_mean
from lightning_iswbc.sampler import ImportanceWeightedSampler, SeededShuffleSampler

__version__ = "0.1.0"

__all__ = [
    "Discriminator",
    "DWBCCallback",
    "DemoDICECallback",
    "DiscriminatorCallback",
    "HasFeatures",
    "HasLogProb",
    "IdentityEmbedding",
    "ImportanceWeightedSampler",
    "InSampleDiscriminator",
    "OneHotEmbedding",
    "RandomProjectionEmbedding",
    "SeededShuffleSampler",
    "TargetEmbedding",
    "TensorDictDataset",
    "UnionDataset",
    "WeightingCallback",
    "batch_collate",
    "fetch_batch",
    "make_union",
    "weighted_mean",
]
