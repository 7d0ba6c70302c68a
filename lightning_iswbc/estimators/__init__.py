"""Ratio estimators: every one returns ``log d_E/d_U`` for each union sample.

One module per family, each readable top to bottom:

- :mod:`~lightning_iswbc.estimators.base`: the protocol (:class:`RatioEstimator`) and the context
  a fit runs in (:class:`FitContext`, no Lightning);
- :mod:`~lightning_iswbc.estimators.paper`: the paper's in-sample discriminator
  (:class:`PaperDiscriminator`, ``"paper"``), the one that can step along with the learner;
- :mod:`~lightning_iswbc.estimators.ensemble`: the fold machinery of the cross-fitted ones;
- :mod:`~lightning_iswbc.estimators.crossfit`: the cross-fitted discriminator (``"crossfit"``)
  and the conditional ratio (``"conditional"``);
- :mod:`~lightning_iswbc.estimators.factorised`: classifier heads and the label-noise channel
  (``"factorised"``);
- :mod:`~lightning_iswbc.estimators.mixture`: the action-noise mixture (``"mixture"``);
- :mod:`~lightning_iswbc.estimators.compose`: products, episode pooling, mixtures with NBCU;
- :mod:`~lightning_iswbc.estimators.select`: the held-out selection among weightings (``"select"``);
- :mod:`~lightning_iswbc.estimators.auto`: the default (``"auto"``) and the label ratio with its
  input-shift test (``"labels"``);
- :mod:`~lightning_iswbc.estimators.registry`: names and option strings (:func:`make_estimator`).
"""

from lightning_iswbc.estimators.auto import (
    CONTINUOUS_DEFAULT,
    DISCRETE_DEFAULT,
    EPISODIC_DEFAULT,
    LABEL_RATIO,
    AutoEstimator,
    LabelRatio,
)
from lightning_iswbc.estimators.base import FitContext, RatioEstimator
from lightning_iswbc.estimators.compose import DefensiveMixture, EpisodePooled, ProductRatio
from lightning_iswbc.estimators.crossfit import ConditionalRatio, CrossFitDiscriminator
from lightning_iswbc.estimators.ensemble import EnsembleMLP, FoldSplit
from lightning_iswbc.estimators.factorised import FactorisedClassifierRatio
from lightning_iswbc.estimators.mixture import MixtureActionRatio
from lightning_iswbc.estimators.paper import PaperDiscriminator
from lightning_iswbc.estimators.registry import REGISTRY, make_estimator
from lightning_iswbc.estimators.select import HeldOutSelection
from lightning_iswbc.functional.channel import fit_label_channel

# "auto", "labels" and "select" build other estimators by name, so they are registered here ("auto"
# first) rather than in the registry.
_others = dict(REGISTRY)
REGISTRY.clear()
REGISTRY.update({"auto": AutoEstimator, **_others, "labels": LabelRatio, "select": HeldOutSelection})
#: The estimators' names.
ESTIMATORS = tuple(REGISTRY)

__all__ = [
    "CONTINUOUS_DEFAULT",
    "DISCRETE_DEFAULT",
    "EPISODIC_DEFAULT",
    "LABEL_RATIO",
    "ESTIMATORS",
    "REGISTRY",
    "AutoEstimator",
    "ConditionalRatio",
    "CrossFitDiscriminator",
    "DefensiveMixture",
    "EnsembleMLP",
    "EpisodePooled",
    "FactorisedClassifierRatio",
    "FitContext",
    "LabelRatio",
    "FoldSplit",
    "HeldOutSelection",
    "MixtureActionRatio",
    "PaperDiscriminator",
    "ProductRatio",
    "RatioEstimator",
    "fit_label_channel",
    "make_estimator",
]
