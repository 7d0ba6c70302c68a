"""Estimators by name, and the option string a command line writes them with.

``make_estimator("conditional@marginal_power=0.5@hidden_sizes=64x64")`` is sugar over the classes:
``ConditionalRatio(marginal_power=0.5, hidden_sizes=(64, 64))``. Names joined by ``*`` multiply
their weights (:class:`~lightning_iswbc.estimators.ProductRatio`); ``pool_episodes=λ`` (and
``pool_stat=``) wraps the estimator in :class:`~lightning_iswbc.estimators.EpisodePooled`, and
``defensive=s`` (after any pooling) in :class:`~lightning_iswbc.estimators.DefensiveMixture`.
"""

from __future__ import annotations

from typing import Any

from lightning_iswbc.estimators.base import RatioEstimator
from lightning_iswbc.estimators.compose import DefensiveMixture, EpisodePooled, ProductRatio
from lightning_iswbc.estimators.crossfit import ConditionalRatio, CrossFitDiscriminator
from lightning_iswbc.estimators.factorised import FactorisedClassifierRatio
from lightning_iswbc.estimators.mixture import MixtureActionRatio
from lightning_iswbc.estimators.paper import PaperDiscriminator

__all__ = ["REGISTRY", "make_estimator"]

#: Name → class (``"auto"``, ``"labels"`` and ``"select"``, which build others by name, are added by the package).
REGISTRY: dict[str, type[RatioEstimator]] = {
    "paper": PaperDiscriminator,
    "crossfit": CrossFitDiscriminator,
    "conditional": ConditionalRatio,
    "factorised": FactorisedClassifierRatio,
    "mixture": MixtureActionRatio,
}
#: Option words that are values, not numbers (the last three: ``HeldOutSelection``'s criteria,
#: written out because the selection builds its candidates through this module).
_WORDS = ("auto", "forward", "weighted", "r2", "interpolates", "points", *EpisodePooled.STATISTICS,
          "logloss", "brier", "error")
#: Options of the episode pooling, not of the estimator.
_POOL_OPTIONS = {"pool_episodes": "strength", "pool_stat": "statistic"}


def _option(text: str) -> Any:
    """An option's value: ``true``/``false``, ``none``, a word some option takes (``auto``, ``forward``,
    ``interpolates``, ``median``, ...), ``64x64`` (hidden sizes), an int or a float."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low == "none":
        return None
    if text in _WORDS:
        return text
    try:
        if "x" in text:
            return tuple(int(t) for t in text.split("x"))
        return int(text) if text.lstrip("-").isdigit() else float(text)
    except ValueError:
        raise ValueError(f"cannot read the estimator option value {text!r}: use a number, true/false, none, "
                         f"one of {', '.join(_WORDS)}, or 64x64 for hidden sizes") from None  # fmt: skip


def make_estimator(name: str, **kwargs: Any) -> RatioEstimator:
    """An estimator by name (``REGISTRY``: auto, paper, crossfit, conditional, factorised,
    mixture, labels, select), with options ``@``-separated as a command line writes them, or as keyword arguments.

    An option given both ways with different values, an option the estimator does not have, or a
    value it refuses raises, naming the valid options.

    Example:
        >>> make_estimator("conditional", folds=3).folds
        3
        >>> make_estimator("conditional@marginal_power=0.5@folds=3").marginal_power
        0.5
        >>> make_estimator("paper@gradient_penalty=interpolates@hidden_sizes=64x64").hidden_sizes
        (64, 64)
    """
    if not isinstance(name, str):
        raise TypeError(f"make_estimator takes a name such as 'conditional@folds=3', got {type(name).__name__}")
    if "*" in name:
        return ProductRatio(*(make_estimator(part, **kwargs) for part in name.split("*")))
    base, *opts = name.split("@")
    if base not in REGISTRY:
        raise ValueError(f"unknown estimator {base!r}: choose one of {', '.join(REGISTRY)} (options as "
                         "'conditional@folds=3'), or pass an estimator object")  # fmt: skip
    cls = REGISTRY[base]
    own: dict[str, Any] = {}
    pool: dict[str, Any] = {}
    defensive: float | None = None
    for o in opts:
        key, eq, value = o.partition("=")
        if not eq or not key:
            raise ValueError(f"estimator options are written key=value, got {o!r} in {name!r}")
        v = _option(value)
        if key == "defensive":
            defensive = v
            continue
        if key in _POOL_OPTIONS:
            pool[_POOL_OPTIONS[key]] = v if v in EpisodePooled.RULES or key == "pool_stat" else float(v)
            continue
        own[key] = (v,) if key == "hidden_sizes" and isinstance(v, int) else v  # one hidden layer
    for key, v in kwargs.items():
        if key in own and own[key] != (tuple(v) if isinstance(v, list) else v):
            raise ValueError(f"option {key!r} is given twice with different values: {own[key]!r} in {name!r} and "
                             f"{v!r} as an argument; give it once")  # fmt: skip
        own[key] = v
    valid = cls.param_names()
    unknown = sorted(set(own) - set(valid))
    if unknown:
        raise ValueError(f"{cls.__name__} ({base!r}) has no option {', '.join(map(repr, unknown))}; its options are "
                         f"{', '.join(valid) or '(none)'}" + (", and pool_episodes=, pool_stat= (episode pooling), "
                                                             "defensive= (NBCU mixed in)" if base != "auto" else ""))  # fmt: skip
    if "statistic" in pool and "strength" not in pool:
        raise ValueError(f"pool_stat is an option of the episode pooling: add pool_episodes=λ to {name!r}")
    est = cls(**own)
    est = EpisodePooled(est, **pool) if pool else est
    return est if defensive is None else DefensiveMixture(est, defensive)
