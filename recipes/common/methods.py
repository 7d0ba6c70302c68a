"""The methods every recipe compares, by name: what each trains on and which callback weights it.

One meaning per name in every recipe:

- ``bc``: the trusted samples only, no callback;
- ``nbcu``: the union (``make_union``), every weight 1;
- ``iswbc``: the union weighted by :class:`~lightning_iswbc.DiscriminatorCallback` with the
  library's default estimator (``estimator="auto"``, or the cross-fitted estimator a recipe
  configures as its default), fitted before training;
- ``iswbc_paper``: the union weighted by the paper's in-sample discriminator
  (:class:`~lightning_iswbc.PaperDiscriminator`; ``joint`` schedule unless the recipe says);
- ``oracle``: the trusted samples plus the clean supplementary ones (it reads the corruption
  flags, which no other method sees);
- ``demodice`` / ``dwbc``: the union weighted by :class:`~lightning_iswbc.DemoDICECallback` /
  :class:`~lightning_iswbc.DWBCCallback`.

A recipe builds its data with :func:`training_set` (or its own loaders, where its data are not
plain tensors) and its callback with :func:`make_weighting`, passing what its task needs: the
keyword arguments every callback shares, and per method the estimator, schedule or rule::

    train = training_set(method, trusted, supp, is_corrupted=flags)
    cb = make_weighting(method, trusted, train, target_embedding="onehot", seed=seed,
                        iswbc={"estimator": "factorised", "postprocess": {"delta": 0.5}},
                        iswbc_paper={"estimator": PaperDiscriminator(steps=300), "schedule": "pretrain"})
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset

from lightning_iswbc import (
    DemoDICECallback,
    DiscriminatorCallback,
    DWBCCallback,
    PaperDiscriminator,
    TensorDictDataset,
    WeightingCallback,
    make_union,
)

__all__ = ["METHODS", "UNWEIGHTED", "WEIGHTED", "check_method", "make_weighting", "training_set"]

METHODS = ("bc", "nbcu", "iswbc", "iswbc_paper", "oracle", "demodice", "dwbc")
#: The methods with a weighting callback.
WEIGHTED = ("iswbc", "iswbc_paper", "demodice", "dwbc")
#: The methods that differ by their data only.
UNWEIGHTED = ("bc", "nbcu", "oracle")


def check_method(method: str, methods: tuple[str, ...] = METHODS) -> None:
    """Raise ``ValueError`` naming the valid methods when ``method`` is not one of ``methods``."""
    if method not in methods:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(methods)}")


def training_set(method: str, trusted: Mapping[str, Tensor], supplementary: Mapping[str, Tensor],
                 is_corrupted: Tensor | None = None) -> Dataset[Any]:  # fmt: skip
    """What ``method`` trains on: ``bc`` the trusted samples, ``oracle`` the trusted plus the clean
    supplementary samples (needs ``is_corrupted``), every other method the union (``is_corrupted``
    rides along for the weights' diagnostics).

    Raises:
        ValueError: for an unknown method, or an oracle without known corruption.
    """
    check_method(method)
    if method == "bc":
        return TensorDictDataset(dict(trusted))
    if method == "oracle":
        if is_corrupted is None or not bool(is_corrupted.any()):
            raise ValueError("the oracle leaves the corrupted supplementary samples out; with no known corruption "
                             "it would be NBCU: pass `is_corrupted` or drop the oracle")  # fmt: skip
        clean = ~is_corrupted.bool()
        return TensorDictDataset({k: torch.cat([v, supplementary[k][clean]]) for k, v in trusted.items()})
    return make_union(trusted, supplementary, is_corrupted=is_corrupted)


def make_weighting(method: str, trusted: Dataset[Any] | Mapping[str, Tensor], union: Dataset[Any], *,
                   iswbc: Mapping[str, Any] | None = None, iswbc_paper: Mapping[str, Any] | None = None,
                   demodice: Mapping[str, Any] | None = None, dwbc: Mapping[str, Any] | None = None,
                   **common: Any) -> WeightingCallback | None:  # fmt: skip
    """The callback that makes ``method`` out of a plain learner (``None`` for bc, nbcu, oracle).

    Args:
        method: one of :data:`METHODS`.
        trusted: the trusted samples.
        union: the union the learner trains on (from ``make_union``).
        iswbc: ``DiscriminatorCallback`` arguments of ``iswbc`` (default ``estimator="auto"``).
        iswbc_paper: those of ``iswbc_paper`` (default ``estimator=PaperDiscriminator()``, whose
            schedule is ``joint``).
        demodice: ``DemoDICECallback`` arguments (``rule=DemoDICE(...)``; default the published settings).
        dwbc: ``DWBCCallback`` arguments (``rule=DWBC(...)``).
        **common: arguments every callback of the recipe shares (``input_key``, ``target_key``,
            ``target_embedding``, ``seed``, ...); a method's own mapping wins over them.

    Raises:
        ValueError: for an unknown method.
    """
    check_method(method)
    if method in UNWEIGHTED:
        return None
    if method == "iswbc":
        return DiscriminatorCallback(trusted, union, **{"estimator": "auto", **common, **(iswbc or {})})
    if method == "iswbc_paper":
        own = dict(iswbc_paper or {})
        estimator = own.pop("estimator", None) or PaperDiscriminator()
        return DiscriminatorCallback(trusted, union, estimator, **{**common, **own})
    if method == "demodice":
        return DemoDICECallback(trusted, union, **{**common, **(demodice or {})})
    return DWBCCallback(trusted, union, **{**common, **(dwbc or {})})
