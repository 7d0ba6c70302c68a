"""Estimators made of estimators: weights multiplied, pooled over episodes, mixed with NBCU's."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from lightning_iswbc.data import fetch_batch, read_field
from lightning_iswbc.estimators.base import FitContext, RatioEstimator

__all__ = ["DefensiveMixture", "EpisodePooled", "ProductRatio"]


class ProductRatio(RatioEstimator):
    """``log w = Σ_k log w_k``: the weights of several estimators, fitted on the same union, multiplied.

    Made for ``"conditional*mixture"``: the conditional ratio ``π_E(a|s)/π_U(a|s)`` chooses among
    clean transitions, and the action-noise mixture's clean posterior, which finds random actions
    at states of their own where the conditional ratio cannot (it divides the state ratio out),
    removes the noise. Each part is fitted as it would be alone; the first part's diagnostics keep
    their names, the others' are written ``disc/<part>/...``. A way to compose, not a default
    (``docs/decisions.md``).

    Example:
        >>> from lightning_iswbc.estimators import make_estimator
        >>> make_estimator("conditional*mixture@outlier=0.2").name
        'conditional*mixture'
    """

    def __init__(self, *parts: RatioEstimator) -> None:
        super().__init__()
        if len(parts) < 2 or not all(isinstance(q, RatioEstimator) for q in parts):
            raise ValueError(f"ProductRatio multiplies two or more RatioEstimators, got {parts!r}")
        self.parts = tuple(parts)
        self.name = "*".join(q.name for q in parts)

    def get_params(self) -> dict[str, Any]:
        return {"parts": self.parts}

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> ProductRatio:
        return cls(*params["parts"])

    def clone(self) -> ProductRatio:
        return ProductRatio(*(q.clone() for q in self.parts))

    def fit(self, ctx: FitContext) -> Tensor:
        total: Tensor | None = None
        self.diagnostics = {}
        for i, q in enumerate(self.parts):
            log_w = q.fit(ctx)
            total = log_w if total is None else total + log_w.to(total.device)
            for k, v in q.diagnostics.items():
                self.diagnostics[k if i == 0 else f"disc/{q.name}/{k.removeprefix('disc/')}"] = v
        self._fits += 1
        assert total is not None
        return total

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "parts": [q.state_dict() for q in self.parts]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        for q, st in zip(self.parts, state.get("parts", [])):
            q.load_state_dict(st)


class EpisodePooled(RatioEstimator):
    """Another estimator's weights pooled over each episode: ``w_i ← (1 − λ) w_i + λ · mean_{j ∈ ep(i)} w_j``.

    For corruption that comes **a whole trajectory at a time**: a worse demonstrator, a random
    policy's runs, an expert whose actions were replaced for a whole episode (the paper's noisy
    expert and expert & random settings, DemoDICE's mixed data sets). A transition-level estimator
    drops the clean transitions it predicts worst, and on locomotion those are an episode's first
    steps, where the walker gets going; pooled, each transition gets its episode's
    mean weight, so a clean episode is kept whole and a noisy one dropped whole. Wrong for
    corruption inside episodes (a few actions replaced here and there): there ``λ < 1`` only
    shrinks towards the episode, or leave it off.

    Episodes are read from the union's boolean field ``init_key`` (true at an episode's first
    sample; the MuJoCo recipe's data and DemoDICE's carry ``is_init``); the trusted part and the
    supplementary part never share an episode.

    Args:
        inner: the estimator whose weights are pooled.
        strength: ``λ`` in ``(0, 1]``, or ``"auto"``: ``1 − 1/F``, with ``F`` the one-way ANOVA
            statistic of the inner weights by episode (the spread of the episode means over the
            spread that episodes of the same length drawn at random from the same weights would
            show; ``1 − 1/F`` is the reliability of an episode mean), 0 when ``F ≤ 1``: near 1 as
            soon as whole episodes differ, near 0 when the noise is spread inside them, no
            corruption flag needed; logged as ``disc/episode_strength``. It also pools fully where
            both kinds of corruption are present. ``"r2"``: the share of the weights' variance that
            lies between episodes (ANOVA ``R²``); it pools little where short corrupted episodes
            hold little of the variance (``docs/decisions.md``).
        init_key: the union's episode-start field.
        statistic: what each transition is pooled towards: its episode's ``"mean"`` weight (the
            class's default), or its ``"median"`` (``pool_stat=median``),
            which a few uniform actions the inner estimator calls clean cannot lift and the holes
            at a clean episode's start cannot sink (``λ`` is chosen from the means either way).
            ``"auto"`` (``pool_stat=auto``): the median where it stands for its episode, else the mean.
            The median is a poor centre where the estimator calls most of even the best episodes'
            transitions noise (the replay of a learning agent): there it is a noise-class value.
            So ``"auto"`` takes, over the upper half of the episodes by mean weight, the median of
            each episode's median over its mean (logged as ``disc/pool_median_share``), and pools to
            the medians when that is at least ``MEDIAN_SHARE`` (0.5), to the means otherwise
            (``disc/pool_median``: 1 or 0); ``docs/decisions.md`` has the measurements.

    Example:
        >>> from lightning_iswbc.estimators import make_estimator
        >>> make_estimator("mixture@pool_episodes=1").name
        'mixture+episodes'
        >>> make_estimator("mixture@pool_episodes=1@pool_stat=median").statistic
        'median'
    """

    #: The ``strength`` words: rules that choose ``λ`` from the inner weights.
    RULES = ("auto", "r2")
    #: The default episode-start field (the MuJoCo recipe's and DemoDICE's).
    INIT_KEY = "is_init"
    #: What a transition can be pooled towards (``"auto"``: the median where it stands for its episode).
    STATISTICS = ("mean", "median", "auto")
    #: ``statistic="auto"`` pools to the medians when, over the upper half of the episodes by mean
    #: weight, an episode's median is typically at least this share of its mean.
    MEDIAN_SHARE = 0.5

    def __init__(self, inner: RatioEstimator, strength: float | str = 1.0, init_key: str = INIT_KEY,
                 statistic: str = "mean") -> None:  # fmt: skip
        super().__init__()
        if statistic not in self.STATISTICS:
            raise ValueError(f"`statistic` (pool_stat) should be one of {self.STATISTICS}, got {statistic!r}")
        self.statistic = statistic
        if not isinstance(inner, RatioEstimator):
            raise ValueError(f"EpisodePooled pools a RatioEstimator's weights, got {inner!r}")
        if strength not in self.RULES and not (isinstance(strength, (int, float)) and 0.0 < strength <= 1.0):
            raise ValueError(f"`strength` (pool_episodes) should be in (0, 1], 'auto' or 'r2', got {strength!r}")
        self.inner, self.init_key = inner, init_key
        self.strength: float | str = strength if strength in self.RULES else float(strength)
        self.name = f"{inner.name}+episodes"

    def clone(self) -> EpisodePooled:
        return EpisodePooled(self.inner.clone(), self.strength, self.init_key, self.statistic)

    def episodes(self, ctx: FitContext) -> Tensor:
        """Each union sample's episode number ``[n]`` (0, 1, ...), from ``init_key`` and the union's parts."""
        key = self.init_key
        column = read_field(ctx.union, key, ctx.inference_batch_size)  # data: the same on every rank
        if column is None:
            keys = sorted(fetch_batch(ctx.union, torch.arange(1)))
            raise ValueError(f"pooling weights over episodes needs each sample's episode start: a boolean field "
                             f"{key!r} in the union (true at an episode's first sample), but its batches have "
                             f"{keys}; add it to both data dicts before make_union, or drop pool_episodes")  # fmt: skip
        first = column.reshape(len(column), -1)[:, 0].cpu().float() > 0.5
        is_e = ctx.union.is_expert.cpu()
        first[0] = True
        first[1:] |= is_e[1:] != is_e[:-1]  # the trusted and supplementary parts never share an episode
        return torch.cumsum(first.long(), 0) - 1

    def fit(self, ctx: FitContext) -> Tensor:
        log_w = self.inner.fit(ctx)
        ep = self.episodes(ctx).to(log_w.device)
        top = log_w.max()
        w = (log_w - top).exp()
        n_ep = int(ep.max()) + 1
        mean = torch.zeros(n_ep, dtype=w.dtype, device=w.device).index_add_(0, ep, w) / torch.bincount(ep, minlength=n_ep)
        if self.strength in self.RULES:
            grand = w.mean()
            between, within = float(((mean[ep] - grand) ** 2).sum()), float(((w - mean[ep]) ** 2).sum())
            if self.strength == "r2":  # the share of the weights' variance that lies between episodes
                lam = between / (between + within) if between + within > 0 else 0.0
            elif between > 0 and len(w) > n_ep > 1:  # 1 - 1/F: between- over within-episode mean squares
                lam = max(0.0, 1.0 - (within / (len(w) - n_ep)) / (between / (n_ep - 1)))
            else:
                lam = 0.0
        else:
            lam = float(self.strength)
        extra: dict[str, float] = {}
        if self.statistic == "mean":
            centre = mean
        else:
            centre = self._episode_medians(w, ep, n_ep)
            if self.statistic == "auto":
                upper = mean >= mean.quantile(0.5)
                share = float((centre[upper] / mean[upper].clamp_min(1e-30)).median())
                use_median = share >= self.MEDIAN_SHARE
                centre = centre if use_median else mean
                extra = {"disc/pool_median_share": share, "disc/pool_median": float(use_median)}
        pooled = (1 - lam) * w + lam * centre[ep]
        self.diagnostics = {**self.inner.diagnostics, "disc/pooled_episodes": float(n_ep), "disc/episode_strength": lam,
                            **extra}  # fmt: skip
        self._fits += 1
        return (pooled.clamp_min(1e-30).log() + top).clamp(min=-30.0)

    @staticmethod
    def _episode_medians(w: Tensor, ep: Tensor, n_ep: int) -> Tensor:
        """Each episode's (lower) median weight, as ``torch.median`` gives it, in one sort instead of
        a pass over the union per episode."""
        order = torch.argsort(w, stable=True)
        order = order[torch.argsort(ep[order], stable=True)]  # by episode, by weight within it
        counts = torch.bincount(ep, minlength=n_ep)
        return w[order[torch.cumsum(counts, 0) - counts + (counts - 1) // 2]]

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "inner": self.inner.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.inner.load_state_dict(state.get("inner", {}))




class DefensiveMixture(RatioEstimator):
    """Another estimator's weights mixed with NBCU's: ``w ← (1 − s) · w + s``.

    ``(1 − s) · d_E/d_U + s`` is the exact ratio ``((1 − s) d_E + s d_U) / d_U``: importance weights
    towards a target that is ``s`` union and ``1 − s`` trusted, so no weight falls below ``s`` and
    rows the inner estimator wrongly calls corrupted keep a share (defensive importance sampling,
    Hesterberg 1995). For ratios fitted on very few trusted samples, whose mistakes drop whole
    groups of clean rows. With a threshold ``δ ≤ s`` in the post-processing nothing is dropped.
    ``s = 0.5`` (halfway) is the one share measured, not a tuned value (``docs/decisions.md``).

    Args:
        inner: the estimator whose weights are mixed.
        share: ``s`` in ``(0, 1)``, NBCU's share of the mixture (option ``defensive=s``).

    Example:
        >>> from lightning_iswbc.estimators import make_estimator
        >>> make_estimator("factorised@defensive=0.5").name
        'factorised+nbcu'
        >>> DefensiveMixture.mix(torch.tensor([0.0, -30.0]), 0.5).exp()
        tensor([1.0000, 0.5000])
    """

    def __init__(self, inner: RatioEstimator, share: float = 0.5) -> None:
        super().__init__()
        if not isinstance(inner, RatioEstimator):
            raise ValueError(f"DefensiveMixture mixes a RatioEstimator's weights with NBCU's, got {inner!r}")
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0.0 < share < 1.0:
            raise ValueError(f"`share` (defensive) is NBCU's share of the mixture, in (0, 1); got {share!r}")
        self.inner, self.share = inner, float(share)
        self.name = f"{inner.name}+nbcu"

    @staticmethod
    def mix(log_w: Tensor, share: float) -> Tensor:
        """``log((1 − s) · exp(log_w) + s)``, computed stably."""
        return torch.logaddexp(log_w + math.log1p(-share), torch.full_like(log_w, math.log(share)))

    def clone(self) -> DefensiveMixture:
        return DefensiveMixture(self.inner.clone(), self.share)

    def fit(self, ctx: FitContext) -> Tensor:
        log_w = self.mix(self.inner.fit(ctx), self.share)
        self.diagnostics = {**self.inner.diagnostics, "disc/defensive_share": self.share}
        self._fits += 1
        return log_w

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "inner": self.inner.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.inner.load_state_dict(state.get("inner", {}))
