"""From discriminator logits to importance weights, as pure tensor functions.

The derivation, written once. The discriminator ``c(x, y) = sigmoid(logit)`` is trained
with the trusted ("expert") samples labelled **1** and the *union* samples (expert ∪
supplementary) labelled **0** (``disc_logits_expert_is_high``). At the optimum of that
binary cross-entropy (the paper's Eq. 4-5)

    c*(x, y) = d_E(x, y) / (d_E(x, y) + d_U(x, y)),

so the density ratio of the trusted to the union distribution is

    w(x, y) = c / (1 - c) = sigmoid(logit) / sigmoid(-logit) = exp(logit).

Weighting each union sample by ``w`` turns the union into an unbiased sample of the
trusted distribution. Computing ``exp(logit)`` directly (never ``c / (1 - c)``) avoids
the cancellation at ``c -> 1``; the logit is clamped so the exponential stays finite.

Post-processing, applied in this order by :func:`importance_weights`:

1. ``clip_max``: ``w = min(w, clip_max)`` (variance control, the published Atari code);
2. ``clip_min``: ``w = 0 where w <= clip_min``, a hard *threshold*, not a floor
   (the published semantics);
3. ``delta``: the paper's Eq. 3 indicator ``1[w >= delta]``: ``w = 0 where w < delta``;
4. ``self_normalize``: divide by the mean so that the weights average 1 over the set
   they were computed on (the union).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "clip_weights",
    "density_ratio_from_logits",
    "effective_sample_size",
    "importance_weights",
    "rank_auc",
    "self_normalize",
    "threshold_weights",
]

# exp(80) ~ 5.5e34 is finite in float32 (max ~3.4e38) and leaves room for sums.
_MAX_LOGIT = 80.0


def density_ratio_from_logits(logits: Tensor, max_logit: float = _MAX_LOGIT) -> Tensor:
    """Density ratio ``w = c / (1 - c) = exp(logit)`` from expert-is-high logits.

    Args:
        logits: discriminator logits, any shape, expert labelled 1 (high).
        max_logit: logits are clamped to ``[-max_logit, max_logit]`` first so that the
            result is finite in float32.

    Returns:
        Tensor of the same shape, non-negative and finite.

    Raises:
        ValueError: if ``logits`` holds NaN or infinity (the discriminator diverged).

    Example:
        >>> density_ratio_from_logits(torch.tensor([0.0, 1000.0]))
        tensor([1.0000e+00, 5.5406e+34])
    """
    if not torch.isfinite(logits).all():
        raise ValueError(
            "discriminator logits contain NaN or inf: the discriminator diverged or saw "
            "non-finite inputs; lower its learning rate or add a gradient penalty"
        )
    return torch.exp(logits.clamp(-max_logit, max_logit))


def clip_weights(weights: Tensor, clip_max: float | None = None, clip_min: float | None = None) -> Tensor:
    """Clip importance weights with the published semantics.

    Args:
        weights: non-negative weights.
        clip_max: upper cap, ``w = min(w, clip_max)``; ``None`` for none.
        clip_min: hard threshold, ``w = 0`` where ``w <= clip_min`` (not a floor);
            ``None`` for none. ``clip_min=0`` only zeroes exact zeros.

    Raises:
        ValueError: if ``clip_max <= clip_min`` or either is negative.

    Example:
        >>> clip_weights(torch.tensor([0.1, 0.2, 1.0, 50.0]), clip_max=5.0, clip_min=0.2)
        tensor([0., 0., 1., 5.])
    """
    _check_clip(clip_max, clip_min)
    out = weights
    if clip_max is not None:
        out = out.clamp(max=clip_max)
    if clip_min is not None:
        out = torch.where(out <= clip_min, torch.zeros_like(out), out)
    return out


def threshold_weights(weights: Tensor, delta: float) -> Tensor:
    """The paper's Eq. 3 selection ``w * 1[w >= delta]``.

    Example:
        >>> threshold_weights(torch.tensor([0.1, 0.5, 2.0]), delta=0.5)
        tensor([0.0000, 0.5000, 2.0000])
    """
    if delta < 0 or not math.isfinite(delta):
        raise ValueError(f"`delta` should be a finite number >= 0, got {delta}")
    return torch.where(weights < delta, torch.zeros_like(weights), weights)


def self_normalize(weights: Tensor) -> Tensor:
    """Divide weights by their mean so they average 1 over the given set.

    Raises:
        ValueError: if every weight is zero (there is nothing left to train on).

    Example:
        >>> self_normalize(torch.tensor([1.0, 3.0]))
        tensor([0.5000, 1.5000])
    """
    mean = weights.double().mean()  # float64: a float32 sum of many large ratios would overflow
    if not mean > 0:
        raise ValueError("cannot self-normalise: every weight is zero")
    return (weights.double() / mean).to(weights.dtype)


def effective_sample_size(weights: Tensor) -> Tensor:
    """Kish's effective sample size ``(sum w)^2 / sum w^2`` (0 when all weights are 0).

    It is ``n`` for uniform weights and 1 when a single sample holds all the mass.
    Computed in float64 so large weights do not overflow the square.

    Example:
        >>> effective_sample_size(torch.tensor([1.0, 1.0, 1.0, 1.0]))
        tensor(4., dtype=torch.float64)
        >>> effective_sample_size(torch.tensor([0.0, 0.0, 2.0, 0.0]))
        tensor(1., dtype=torch.float64)
    """
    w = weights.detach().double().flatten()
    sq = (w * w).sum()
    if sq == 0:
        return torch.zeros((), dtype=torch.float64, device=w.device)
    return w.sum() ** 2 / sq


def rank_auc(scores: Tensor, is_positive: Tensor) -> tuple[Tensor, Tensor]:
    """How well ``scores`` rank the positive samples above the others: the AUC and its z-score.

    The AUC is the probability that a random positive sample scores higher than a random
    negative one, ties counting one half (the Mann–Whitney ``U / (n_pos · n_neg)``). The
    z-score is ``(U − n_pos·n_neg/2) / σ`` with the tie-corrected normal-approximation
    ``σ² = n_pos·n_neg/12 · (n + 1 − Σ(t³ − t) / (n(n − 1)))`` (``t``: sizes of the groups of
    equal scores): how many standard deviations the ranking is from chance. ``|z| > 3`` is
    not chance; a ranking that is only chance gives ``|z|`` of order 1 whatever the sizes.
    The callbacks use it to tell whether the weights rank the union's trusted part below its
    supplementary part (swapped arguments, see :class:`~lightning_iswbc.DiscriminatorCallback`).

    Args:
        scores: ``[n]`` per-sample scores (e.g. weights).
        is_positive: ``[n]`` bool, the positive samples (e.g. the union's expert part).

    Returns:
        ``(auc, z)`` as float64 scalars; ``(0.5, 0.0)`` when either side is empty or every
        score is equal.

    Example:
        >>> auc, z = rank_auc(torch.tensor([0.1, 0.2, 0.3, 0.3]), torch.tensor([False, False, True, True]))
        >>> float(auc)
        1.0
        >>> float(rank_auc(torch.tensor([1.0, 2.0, 1.0, 2.0]), torch.tensor([True, True, False, False]))[0])
        0.5
    """
    s = scores.detach().double().flatten().cpu()
    pos = is_positive.detach().bool().flatten().cpu()
    if s.shape != pos.shape:
        raise ValueError(f"`scores` and `is_positive` should have the same length, got {len(s)} and {len(pos)}")
    n, n_pos = len(s), int(pos.sum())
    n_neg = n - n_pos
    half, zero = torch.tensor(0.5, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64)
    if n_pos == 0 or n_neg == 0:
        return half, zero
    sorted_s, order = torch.sort(s)
    _, counts = torch.unique_consecutive(sorted_s, return_counts=True)
    ends = torch.cumsum(counts, 0).double()
    mid_rank = ends - (counts.double() - 1) / 2  # 1-based average rank of each group of ties
    ranks = torch.empty(n, dtype=torch.float64)
    ranks[order] = torch.repeat_interleave(mid_rank, counts)
    u = ranks[pos].sum() - n_pos * (n_pos + 1) / 2
    t = counts.double()
    var = n_pos * n_neg / 12 * ((n + 1) - float((t**3 - t).sum()) / (n * (n - 1)))
    auc = u / (n_pos * n_neg)
    z = (u - n_pos * n_neg / 2) / math.sqrt(var) if var > 0 else zero
    return auc, torch.as_tensor(z, dtype=torch.float64)


def importance_weights(
    logits: Tensor,
    *,
    clip_max: float | None = None,
    clip_min: float | None = None,
    delta: float = 0.0,
    normalize: bool = False,
    require_nonzero: bool = True,
) -> Tensor:
    """Gradient-free importance weights from expert-is-high discriminator logits.

    ``exp(logit)``, then ``clip_max``, ``clip_min`` (hard threshold), ``delta`` (Eq. 3),
    then optional self-normalisation to mean 1 over ``logits``' elements.

    Args:
        logits: per-sample logits of the union samples, shape ``[n]``.
        clip_max: cap on the ratio.
        clip_min: ratios ``<= clip_min`` become 0.
        delta: ratios ``< delta`` become 0 (the paper's δ; 0 keeps all).
        normalize: divide by the mean so the weights average 1 (skipped when all are 0).
        require_nonzero: raise when every weight is zero. Turn off for a single
            mini-batch, where an all-zero batch can happen by chance.

    Returns:
        Per-sample weights, detached, same shape and dtype as ``logits``.

    Raises:
        ValueError: on non-finite logits, and when every weight is zero after clipping
            and thresholding (training would see no data).

    Example:
        >>> importance_weights(torch.log(torch.tensor([0.1, 1.0, 20.0])), clip_max=5.0, clip_min=0.2)
        tensor([0., 1., 5.])
    """
    w = density_ratio_from_logits(logits.detach())
    w = clip_weights(w, clip_max=clip_max, clip_min=clip_min)
    if delta > 0:
        w = threshold_weights(w, delta)
    nonzero = bool((w > 0).any()) if w.numel() else True
    if require_nonzero and not nonzero:
        raise ValueError(
            f"every importance weight is zero after clipping (clip_min={clip_min}, "
            f"delta={delta}, largest ratio before clipping "
            f"{density_ratio_from_logits(logits.detach()).max().item():.3g}): training would "
            "see no data; lower `clip_min` or `delta`"
        )
    if normalize and nonzero:
        w = self_normalize(w)
    return w


def _check_clip(clip_max: float | None, clip_min: float | None) -> None:
    if clip_max is not None and not (clip_max > 0 and math.isfinite(clip_max)):
        raise ValueError(f"`clip_max` should be a finite number > 0, got {clip_max}")
    if clip_min is not None and not (clip_min >= 0 and math.isfinite(clip_min)):
        raise ValueError(f"`clip_min` should be a finite number >= 0, got {clip_min}")
    if clip_max is not None and clip_min is not None and clip_max <= clip_min:
        raise ValueError(f"`clip_max` should be > `clip_min`, got {clip_max} <= {clip_min}")
