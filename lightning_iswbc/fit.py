"""Weights as a library call: :func:`fit_weights` fits an estimator on tensors, no Trainer.

The callbacks run the same code (:func:`fit_estimator`) and add only what a Trainer brings: the
schedule, DDP ranks, the learner's features under a shared backbone, state in checkpoints.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset
from torchmetrics.functional.classification import binary_auroc

from lightning_iswbc.data import TensorDictDataset, UnionDataset, make_union
from lightning_iswbc.discriminator import TargetEmbedding
from lightning_iswbc.estimators.base import FitContext, RatioEstimator
from lightning_iswbc.estimators.registry import make_estimator
from lightning_iswbc.functional.weights import _check_clip, effective_sample_size, importance_weights, rank_auc

__all__ = ["WeightPostprocess", "WeightResult", "fit_estimator", "fit_weights", "resolve_estimator", "weight_metrics"]


@dataclass(frozen=True)
class WeightPostprocess:
    """From log-ratio to weight: ``w = exp(log_ratio)``, then clip, threshold, normalise.

    Args:
        clip_max: cap on the weights.
        clip_min: weights ``<= clip_min`` become 0 (a threshold, the published semantics).
        delta: the paper's δ: weights ``< delta`` become 0.
        normalize: self-normalise to mean 1 over the union (over the batch in the joint schedule).

    Example:
        >>> WeightPostprocess(clip_max=2.0)(torch.tensor([0.0, 5.0]))
        tensor([1., 2.])
    """

    clip_max: float | None = None
    clip_min: float | None = None
    delta: float = 0.0
    normalize: bool = False

    def __post_init__(self) -> None:
        if self.delta < 0:
            raise ValueError(f"`delta` should be >= 0, got {self.delta}")
        _check_clip(self.clip_max, self.clip_min)

    def __call__(self, log_ratio: Tensor, require_nonzero: bool = True) -> Tensor:
        return importance_weights(log_ratio, clip_max=self.clip_max, clip_min=self.clip_min, delta=self.delta,
                                  normalize=self.normalize, require_nonzero=require_nonzero)  # fmt: skip


def as_postprocess(value: WeightPostprocess | Mapping[str, Any] | None) -> WeightPostprocess:
    """A :class:`WeightPostprocess` from itself, a dict of its fields, or ``None`` (no change but ``exp``)."""
    if value is None:
        return WeightPostprocess()
    if isinstance(value, WeightPostprocess):
        return value
    if isinstance(value, Mapping):
        return WeightPostprocess(**value)
    raise TypeError(f"`postprocess` should be a WeightPostprocess or a dict of its fields, got {type(value).__name__}")


@dataclass
class WeightResult:
    """What :func:`fit_weights` returns.

    Attributes:
        weights: ``[len(union)]`` post-processed weights, in the union's order (trusted samples first).
        log_ratio: ``[len(union)]`` the estimator's raw log-ratio.
        is_expert: ``[len(union)]`` which union samples are trusted.
        is_corrupted: known corruption flags (diagnostics only), or ``None``.
        estimator: the fitted estimator.
        diagnostics: the estimator's ``disc/...`` metrics.
    """

    weights: Tensor
    log_ratio: Tensor
    is_expert: Tensor
    is_corrupted: Tensor | None
    estimator: RatioEstimator
    diagnostics: dict[str, float] = field(default_factory=dict)

    @property
    def trusted(self) -> Tensor:
        """The trusted samples' weights."""
        return self.weights[self.is_expert]

    @property
    def supplementary(self) -> Tensor:
        """The supplementary samples' weights, in their original order."""
        return self.weights[~self.is_expert]

    def metrics(self) -> dict[str, float]:
        """:func:`weight_metrics` of these weights."""
        return weight_metrics(self.weights, self.is_expert, self.is_corrupted)


def resolve_estimator(estimator: str | RatioEstimator) -> RatioEstimator:
    """An estimator object from a name (:func:`~lightning_iswbc.estimators.make_estimator`) or itself."""
    if isinstance(estimator, RatioEstimator):
        return estimator
    if isinstance(estimator, str):
        return make_estimator(estimator)
    raise TypeError(f"`estimator` should be a name such as 'auto' or 'conditional@folds=3', or a RatioEstimator, "
                    f"got {type(estimator).__name__}")  # fmt: skip


def fit_estimator(estimator: RatioEstimator, ctx: FitContext) -> Tensor:
    """Fit ``estimator`` in ``ctx`` (gradients on) and return its log-ratio ``[len(union)]`` on the CPU."""
    with torch.enable_grad():
        log_ratio = estimator.fit(ctx)
    if log_ratio.shape != (len(ctx.union),):
        raise RuntimeError(f"{type(estimator).__name__}.fit returned shape {tuple(log_ratio.shape)}, "
                           f"not one log-ratio per union sample ({len(ctx.union)},)")  # fmt: skip
    return log_ratio.detach().float().cpu()


def fit_weights(trusted: Dataset[Any] | Mapping[str, Tensor], supplementary: Dataset[Any] | Mapping[str, Tensor],
                estimator: str | RatioEstimator = "auto", *, input_key: str = "obs", target_key: str = "action",
                target_embedding: str | TargetEmbedding = "identity",
                postprocess: WeightPostprocess | Mapping[str, Any] | None = None, is_corrupted: Tensor | None = None,
                seed: int = 0, device: torch.device | str = "cpu", inference_batch_size: int = 4096) -> WeightResult:  # fmt: skip
    """Fit a ratio estimator on trusted and supplementary data and return every sample's weight.

    One process, no Trainer: arrays (dicts of tensors), or map-style datasets of dict samples, in;
    weights out. ``DiscriminatorCallback(estimator=...)`` with the ``pretrain`` schedule gives the
    same weights for the same seed.

    Args:
        trusted: the trusted samples.
        supplementary: the supplementary samples, or a union already made by
            ``make_union(trusted, supplementary)`` (then its order is kept).
        estimator: a name (``"auto"``, ``"paper"``, ``"crossfit"``, ``"conditional"``,
            ``"factorised"``, ``"mixture"``, with options as ``"conditional@folds=3"``) or an
            estimator object; it is fitted in place.
        input_key, target_key: keys of ``x`` and ``y``.
        target_embedding: ``"identity"`` (continuous targets), ``"onehot"`` /
            ``"random_projection"`` (class labels, discrete actions) or a module.
        postprocess: clip, δ, normalisation (:class:`WeightPostprocess`, or a dict of its fields).
        is_corrupted: known corruption of the supplementary samples, for :meth:`WeightResult.metrics` only.
        seed: every initialisation and draw is a function of it.
        device: where the estimator's networks run.
        inference_batch_size: chunk size of the passes over the union.

    Example:
        >>> import torch
        >>> trusted = {"obs": torch.randn(20, 4), "action": torch.randint(0, 3, (20,))}
        >>> supp = {"obs": torch.randn(100, 4), "action": torch.randint(0, 3, (100,))}
        >>> result = fit_weights(trusted, supp, "crossfit@steps=20@hidden_sizes=8@folds=3", target_embedding="onehot")
        >>> result.supplementary.shape
        torch.Size([100])
    """
    if isinstance(supplementary, UnionDataset):
        union = supplementary
        if is_corrupted is not None:
            raise ValueError("`is_corrupted` goes to make_union when a union is passed: "
                             "make_union(trusted, supp, is_corrupted=...)")
        n_t = len(TensorDictDataset(trusted)) if isinstance(trusted, Mapping) else len(trusted)  # type: ignore[arg-type]
        if n_t != union.num_expert:
            raise ValueError(f"the trusted set has {n_t} samples but the union's trusted part has {union.num_expert}: "
                             "build the union with make_union(trusted, supplementary) from the same trusted set")  # fmt: skip
    else:
        union = make_union(trusted, supplementary, is_corrupted=is_corrupted)
    est = resolve_estimator(estimator)
    post = as_postprocess(postprocess)
    ctx = FitContext(union, expert=trusted, input_key=input_key, target_key=target_key, target_embedding=target_embedding,
                     device=device, seed=seed, inference_batch_size=inference_batch_size,
                     postprocess=lambda log_ratio: post(log_ratio, require_nonzero=False))  # fmt: skip
    est.prepare(ctx)
    log_ratio = fit_estimator(est, ctx)
    weights = post(log_ratio)
    if est.in_sample:
        warn_if_swapped(weights, union.is_expert, len(ctx.expert), "fit_weights")  # type: ignore[arg-type]
    return WeightResult(weights=weights, log_ratio=log_ratio, is_expert=union.is_expert.clone(),
                        is_corrupted=union.is_corrupted, estimator=est, diagnostics=dict(est.diagnostics))  # fmt: skip


def weight_metrics(weights: Tensor, is_expert: Tensor, is_corrupted: Tensor | None = None) -> dict[str, float]:
    """Metrics of union weights (``weights/...``).

    ``weights/ess`` is Kish's effective sample size as a fraction of the union size;
    ``weights/auc_expert_vs_supplementary`` is how well the weights rank trusted above supplementary
    samples; with known corruption, ``weights/auc_clean_vs_corrupted`` is how well they rank clean
    supplementary samples above corrupted ones, and ``weights/mass_corrupted`` the share of the
    supplementary samples' total weight that corrupted ones carry (0 where the supplementary samples
    carry under ``1e-9`` of the union's weight, as BC's weights do: a share of nothing is no mass).
    """
    w = weights.detach().float().cpu()
    is_e = is_expert.cpu()
    out = {
        "weights/ess": float(effective_sample_size(w)) / len(w),
        "weights/mean_expert": float(w[is_e].mean()),
        "weights/max": float(w.max()),
        "weights/frac_zero": float((w == 0).float().mean()),
    }
    if (~is_e).any():
        out["weights/mean_supplementary"] = float(w[~is_e].mean())
        out["weights/auc_expert_vs_supplementary"] = float(binary_auroc(w, is_e.long()))
    if is_corrupted is not None:
        bad, supp = is_corrupted.cpu(), ~is_e
        if bad[supp].any() and (~bad[supp]).any():
            out["weights/mean_clean"] = float(w[supp & ~bad].mean())
            out["weights/mean_corrupted"] = float(w[bad].mean())
            out["weights/auc_clean_vs_corrupted"] = float(binary_auroc(w[supp], (~bad[supp]).long()))
            supp_mass = float(w[supp].sum())
            out["weights/mass_corrupted"] = float(w[bad].sum()) / supp_mass if supp_mass > 1e-9 * float(w.sum()) else 0.0
    return out


#: An in-sample fit ranks the union's trusted part far above its supplementary part; this far
#: below chance (AUC < 0.4 and z < −3) it is neither noise nor estimation error but a swap
#: (``docs/decisions.md``).
SWAP_AUC, SWAP_Z = 0.4, -3.0


def warn_if_swapped(weights: Tensor, is_expert: Tensor, n_expert: int, who: str) -> bool:
    """Warn when in-sample weights rank the union's trusted part clearly *below* its supplementary
    part: the trusted and supplementary sets are then swapped. Returns whether it warned."""
    if bool(is_expert.all()):
        return False
    auc, z = rank_auc(weights, is_expert)
    if not (auc < SWAP_AUC and z < SWAP_Z):
        return False
    w = weights.detach().float().cpu()
    from lightning.pytorch.utilities import rank_zero_warn

    rank_zero_warn(
        f"After fitting, {who}'s weights rank the union's trusted samples below its "
        f"supplementary ones (AUC trusted vs supplementary {float(auc):.2f}, z = {float(z):.1f}; mean weight "
        f"{float(w[is_expert].mean()):.3g} on the union's {int(is_expert.sum())} trusted samples, "
        f"{float(w[~is_expert].mean()):.3g} on its {int((~is_expert).sum())} supplementary ones). The weighting network was "
        f"fitted to score the `expert` set ({n_expert} samples) high, so the union's trusted part is probably not that set: "
        "the trusted and supplementary sets look swapped. Build the union as make_union(trusted, supplementary) and pass "
        f"the same trusted set first: {who}(trusted, union, ...)",
        category=UserWarning,
    )
    return True
