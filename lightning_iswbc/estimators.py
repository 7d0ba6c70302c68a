"""Ratio estimators: honest, out-of-fold estimates of the density ratio ``d_E / d_U``.

A discriminator fitted on the same few trusted samples it later weights memorises them: their
weight inflates towards ``n_union / n_trusted`` and the learner trains on them alone (BC in
disguise). The estimators here follow two principles (``DESIGN.md``, "Honest weights"):

- **out-of-fold** (cross-fitting): the union is split into ``folds`` parts; member ``k`` of an
  ensemble is fitted on every part but ``k`` and weights only the samples of part ``k``, so
  every union sample, trusted ones included, is weighted by a model that never saw it;
- **factorise where it helps**: ``d_E(x, y) / d_U(x, y) = [d_E(x) / d_U(x)] · [p_E(y|x) / p_U(y|x)]``.
  The conditional ratio is estimated with a learner of the task's own kind (two classifier
  heads, one fitted on trusted data, one on the union), which knows far more about whether a
  label fits an input than a discriminator on a hundred points; the marginal ratio, from a
  discriminator on ``x`` alone, is tempered by a power in ``[0, 1]``.

Every estimator returns one **log-ratio per union sample** (``log w``, expert is high); the
weighting callback turns it into weights (clipping, δ, normalisation) exactly as it does a
discriminator's logits, since ``w = exp(logit)`` at a discriminator's optimum.

The ``folds`` members are trained together as one batched network (:class:`EnsembleMLP`), so
cross-fitting costs far less than ``folds`` separate fits on a CPU.

Estimators, by name (:func:`make_estimator`):

- ``"crossfit"``: :class:`CrossFitDiscriminator`, the paper's discriminator on ``(x, y)``,
  cross-fitted;
- ``"conditional"``: :class:`ConditionalRatio`, the cross-fitted joint ratio divided by a
  cross-fitted ``x``-only ratio (or, with ``residual=True``, a residual on top of a marginal
  discriminator): what imitation from one trajectory needs;
- ``"factorised"``: :class:`FactorisedClassifierRatio`, ``p_E(y|x) / p_U(y|x)`` from cross-fitted
  classifier heads, refined in rounds, for discrete targets (labels, discrete actions);
- ``"mixture"``: :class:`MixtureActionRatio`, the union's action at a state as the trusted
  policy's or uniform noise, fitted by EM from the trusted samples outwards, for continuous
  actions whose noise does not depend on the state.

The in-sample discriminator of the paper (joint/pretrain/refresh, gradient penalties) is
:class:`~lightning_iswbc.InSampleDiscriminator` (``lightning_iswbc.discriminator``), which
:class:`~lightning_iswbc.DiscriminatorCallback` uses as ``estimator="paper"``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import torch
from torch import Tensor, nn

from lightning_iswbc.data import UnionDataset, fetch_batch, read_field
from lightning_iswbc.discriminator import TargetEmbedding

__all__ = [
    "ConditionalRatio",
    "CrossFitDiscriminator",
    "EnsembleMLP",
    "EpisodePooled",
    "FactorisedClassifierRatio",
    "FitContext",
    "FoldSplit",
    "MixtureActionRatio",
    "ProductRatio",
    "RatioEstimator",
    "fit_label_channel",
    "make_estimator",
]


# ---------------------------------------------------------------------------- networks
class EnsembleLinear(nn.Module):
    """``members`` independent linear layers applied as one batched matmul: ``[M, n, i] -> [M, n, o]``."""

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """``members`` MLPs of the same shape, evaluated together.

    Args:
        members: number of independent networks.
        in_features: input size.
        hidden_sizes: hidden widths; ``()`` makes each member linear.
        out_features: output size.

    Example:
        >>> net = EnsembleMLP(3, 4, (8,), 2)
        >>> net(torch.randn(3, 5, 4)).shape
        torch.Size([3, 5, 2])
    """

    def __init__(self, members: int, in_features: int, hidden_sizes: Sequence[int], out_features: int) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"`members` should be >= 1, got {members}")
        layers: list[nn.Module] = []
        width = in_features
        for h in hidden_sizes:
            layers += [EnsembleLinear(members, width, h), nn.ReLU()]
            width = h
        layers.append(EnsembleLinear(members, width, out_features))
        self.net = nn.Sequential(*layers)
        self.members = members

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class _MarginalResidual(nn.Module):
    """Per member a marginal discriminator ``m(x)`` and a residual ``c(z)``: ``(x, z) -> ([M, B], [M, B])``."""

    def __init__(self, members: int, x_dim: int, z_dim: int, hidden_sizes: Sequence[int]) -> None:
        super().__init__()
        self.marginal = EnsembleMLP(members, x_dim, hidden_sizes, 1)
        self.residual = EnsembleMLP(members, z_dim, hidden_sizes, 1)
        self.members = 2 * members

    def forward(self, x: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        return self.marginal(x).squeeze(-1), self.residual(z).squeeze(-1)


# ---------------------------------------------------------------------------- folds
class FoldSplit:
    """A seeded, balanced assignment of ``n`` samples to ``folds`` parts, and draws outside a part.

    Draws for member ``k`` come from every sample *not* in fold ``k``, with probability
    proportional to a per-sample weight, by inverse CDF over one cumulative sum (memory
    ``O(n)``, any ``n``).

    Example:
        >>> split = FoldSplit(10, folds=5, seed=0)
        >>> idx = split.draw_outside(torch.tensor([0, 0, 3]), 4, torch.ones(10), torch.Generator().manual_seed(0))
        >>> bool((split.fold[idx] != torch.tensor([[0], [0], [3]])).all())
        True
    """

    def __init__(self, n: int, folds: int, seed: int) -> None:
        if folds < 2:
            raise ValueError(f"cross-fitting needs `folds` >= 2, got {folds}")
        if n < folds:
            raise ValueError(f"cannot split {n} samples into {folds} folds; lower `folds`")
        g = torch.Generator().manual_seed(seed)
        self.n, self.folds = n, folds
        self.fold = torch.empty(n, dtype=torch.long)
        self.fold[torch.randperm(n, generator=g)] = torch.arange(n) % folds
        self.order = torch.argsort(self.fold, stable=True)  # sample indices grouped by fold
        counts = torch.bincount(self.fold, minlength=folds)
        self.starts = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
        self._cache: list[tuple[Tensor, Tensor]] = []

    def _cumsum(self, weights: Tensor) -> Tensor:
        """``[0, cumsum(weights[order])]``, cached per weight tensor (a fit draws from the same few
        tensors at every step; recomputing is O(n) per step)."""
        for w, cum0 in self._cache:
            if w is weights:
                return cum0
        cum0 = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(weights.double()[self.order], 0)])
        self._cache = [(weights, cum0), *self._cache[:3]]
        return cum0

    def draw_outside(self, members_fold: Tensor, count: int, weights: Tensor, g: torch.Generator) -> Tensor:
        """``[len(members_fold), count]`` sample indices, row ``m`` drawn ∝ ``weights`` outside fold ``members_fold[m]``."""
        cum0 = self._cumsum(weights)
        cum = cum0[1:]
        lo, hi = cum0[self.starts[members_fold]], cum0[self.starts[members_fold + 1]]
        allowed = cum0[-1] - (hi - lo)
        if bool((allowed <= 0).any()):
            bad = int(members_fold[allowed <= 0][0])
            raise ValueError(f"no sample outside fold {bad} has a positive weight: too few trusted samples for the folds")
        u = torch.rand(len(members_fold), count, generator=g, dtype=torch.float64) * allowed[:, None]
        u = torch.where(u < lo[:, None], u, u + (hi - lo)[:, None])  # skip fold k's mass
        pos = torch.searchsorted(cum, u.reshape(-1), right=True).clamp_(max=self.n - 1)
        return self.order[pos].reshape(len(members_fold), count)


# ---------------------------------------------------------------------------- the component
@dataclass
class FitContext:
    """What an estimator needs from the callback that runs it (no Lightning inside).

    Attributes:
        union: the union dataset; its ``is_expert`` marks the trusted samples.
        input_key, target_key: batch keys of ``x`` and ``y``.
        encode: ``x -> features`` (identity, or the learner's ``features`` with the gradient stopped).
        target_embedding: embedding of ``y`` for discriminators.
        num_classes: number of labels for classifier heads (``None`` for continuous targets).
        device: where the networks live.
        seed: the run's seed; every draw is a pure function of (seed, rank, step).
        generator: ``generator(*tags)`` gives a seeded ``torch.Generator`` (rank included).
        all_reduce_grads: averages gradients across DDP ranks (a no-op on one process).
        over_union: ``over_union(fn, chunk, width)`` applies ``fn`` (``batch -> [B, width]``) to
            every union batch, sharded across ranks and all-gathered: ``[len(union), width]``.
        inference_batch_size: chunk size of the union-wide pass.
        table_limit: the encoded ``x`` and ``y`` of the whole union are computed once per fit (one
            pass of ``over_union``) and the fit's batches are read from that table when it holds at
            most this many numbers (default 2²⁵, 128 MB in float32); larger unions are fetched and
            encoded batch by batch. ``encode`` is taken as a function of each sample alone.
    """

    union: UnionDataset
    input_key: str
    target_key: str
    encode: Callable[[Tensor], Tensor]
    target_embedding: TargetEmbedding | None
    num_classes: int | None
    device: torch.device
    seed: int
    generator: Callable[..., torch.Generator]
    all_reduce_grads: Callable[[Any], None]
    over_union: Callable[[Callable[[dict[str, Any]], Tensor], int, int], Tensor]
    inference_batch_size: int = 4096
    table_limit: int = 2**25
    _table: tuple[Tensor, Tensor] | None = field(default=None, init=False, repr=False, compare=False)
    _table_checked: bool = field(default=False, init=False, repr=False, compare=False)

    def table(self) -> tuple[Tensor, Tensor] | None:
        """The union's encoded ``x`` ``[n, d]`` and raw ``y`` ``[n, ...]`` on the device, built on first
        use; ``None`` when they would hold more than ``table_limit`` numbers."""
        if not self._table_checked:
            self._table_checked = True
            x0, y0 = _xy(self, fetch_batch(self.union, torch.arange(1)))
            dx, y_shape = x0.shape[1], y0.shape[1:]
            dy = math.prod(y_shape)
            if len(self.union) * (dx + dy) <= self.table_limit:
                def row(b: dict[str, Any]) -> Tensor:
                    x, y = _xy(self, b)
                    return torch.cat([x, y.reshape(len(x), -1).float()], -1)

                flat = self.over_union(row, self.inference_batch_size, dx + dy).to(self.device)
                y = flat[:, dx:].reshape(len(flat), *y_shape)
                self._table = (flat[:, :dx], y.round().to(y0.dtype) if not y0.is_floating_point() else y.to(y0.dtype))
        return self._table


class RatioEstimator(ABC):
    """Base class: ``fit(ctx)`` returns ``log d_E/d_U`` for every union sample.

    Subclasses implement :meth:`fit`; they record what they learnt about themselves in
    :attr:`diagnostics` (``disc/...`` metrics: held-out log-loss, the memorisation gauge).
    :meth:`state_dict` holds the fit count and diagnostics, not the networks: the callback
    checkpoints the weights themselves, which is all a resume needs.
    """

    name: str = "estimator"

    def __init__(self) -> None:
        self.diagnostics: dict[str, float] = {}
        self._fits = 0

    @abstractmethod
    def fit(self, ctx: FitContext) -> Tensor:
        """Fit on the union (trusted = ``ctx.union.is_expert``); the out-of-fold log-ratio ``[len(union)]``."""

    def state_dict(self) -> dict[str, Any]:
        return {"fits": self._fits, "diagnostics": dict(self.diagnostics)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._fits = int(state.get("fits", 0))
        self.diagnostics = dict(state.get("diagnostics", {}))


def _trusted_count(ctx: FitContext, folds: int) -> int:
    n_e = int(ctx.union.is_expert.sum())
    if n_e < 2:
        raise ValueError(f"cross-fitted estimators need at least 2 trusted samples, got {n_e}; use estimator='paper'")
    return min(folds, n_e)


def _xy(ctx: FitContext, b: dict[str, Any]) -> tuple[Tensor, Tensor]:
    """A union batch's encoded, flattened ``x`` ``[B, d]`` and raw ``y`` ``[B, ...]`` on the device."""
    x = ctx.encode(b[ctx.input_key].to(ctx.device)).float()
    return x.reshape(len(x), -1), torch.as_tensor(b[ctx.target_key]).to(ctx.device)


def _batch(ctx: FitContext, idx: Tensor) -> tuple[Tensor, Tensor]:
    """Encoded ``x`` ``[M, B, d]`` and raw ``y`` ``[M, B, ...]`` at union indices ``idx`` ``[M, B]``."""
    table = ctx.table()
    if table is not None:
        flat = idx.reshape(-1).to(table[0].device)
        x, y = table[0][flat], table[1][flat]
    else:
        x, y = _xy(ctx, fetch_batch(ctx.union, idx.reshape(-1)))
    return x.reshape(*idx.shape, -1), y.reshape(*idx.shape, *y.shape[1:])


class _FoldEnsemble:
    """Shared machinery of the cross-fitted estimators: a seeded split, one batched ensemble
    with ``groups × folds`` members (group ``g``'s member ``k`` is fitted outside fold ``k``),
    seeded draws, steps with DDP all-reduce, and the out-of-fold pass over the union."""

    def __init__(self, ctx: FitContext, folds: int, groups: int, in_dim: int, hidden: Sequence[int], out_dim: int,
                 lr: float, weight_decay: float, tag: int, nets: Callable[[int], nn.Module] | None = None) -> None:  # fmt: skip
        self.ctx, self.folds, self.groups, self.tag = ctx, folds, groups, tag
        self.split = FoldSplit(len(ctx.union), folds, seed=ctx.seed + 7919 * tag)
        with torch.random.fork_rng(devices=[]):  # same network on every rank and every rerun
            torch.manual_seed(ctx.seed + 104729 * tag)
            build = nets or (lambda m: EnsembleMLP(m, in_dim, hidden, out_dim))
            # An EnsembleMLP unless `nets` builds another module with a `members` count.
            self.net = cast(EnsembleMLP, build(groups * folds).to(ctx.device))
        # The fused kernel: one op per step for all parameters (a third of a small ensemble's step on a CPU).
        fused = ctx.device.type in ("cpu", "cuda")
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr, weight_decay=weight_decay, fused=fused)
        self.steps_done = 0

    def draw(self, weights: Sequence[Tensor], count: int, g: torch.Generator) -> Tensor:
        """``[groups·folds, count]`` union indices: group ``g`` drawn ∝ ``weights[g]`` outside each member's fold."""
        k = torch.arange(self.folds)
        return torch.cat([self.split.draw_outside(k, count, w, g) for w in weights])

    def step(self, loss: Tensor) -> None:
        if not torch.isfinite(loss):
            raise FloatingPointError(f"a ratio estimator's loss became {loss.item()}: check the inputs for NaN/inf")
        self.opt.zero_grad(set_to_none=True)
        (loss * self.net.members).backward()  # each member's own mean loss gets a unit-scale gradient
        self.ctx.all_reduce_grads(self.net.parameters())
        self.opt.step()
        self.steps_done += 1

    def generator(self, *tags: int) -> torch.Generator:
        return self.ctx.generator(50 + self.tag, *tags)

    def out_of_fold(self, per_member: Tensor, group: int) -> Tensor:
        """Group ``group``'s out-of-fold values: sample ``i`` read from the member that never saw fold ``fold[i]``."""
        rows = group * self.folds + self.split.fold.to(per_member.device)
        return per_member[rows, torch.arange(per_member.shape[1], device=per_member.device)]

    def in_fold(self, per_member: Tensor, group: int) -> Tensor:
        """Group ``group``'s values from a member that *did* train on each sample (the memorisation gauge)."""
        rows = group * self.folds + (self.split.fold.to(per_member.device) + 1) % self.folds
        return per_member[rows, torch.arange(per_member.shape[1], device=per_member.device)]


def _gauge(in_sample: Tensor, out_of_fold: Tensor, is_e: Tensor) -> float:
    """Mean weight the estimator gives trusted samples it trained on, over the mean it gives them held out."""
    w_in, w_out = in_sample[is_e].clamp(max=30).exp(), out_of_fold[is_e].clamp(max=30).exp()
    return float(w_in.mean() / w_out.mean().clamp(min=1e-12))


class CrossFitDiscriminator(RatioEstimator):
    """The paper's discriminator, cross-fitted: member ``k`` tells trusted from union samples
    outside fold ``k`` and gives the log-ratio of fold ``k``'s samples.

    Args:
        folds: number of folds ``K`` (members); capped at the number of trusted samples.
        steps: Adam steps (all members at once).
        batch_size: trusted and union samples per member per step.
        hidden_sizes: hidden widths of each member.
        lr, weight_decay: Adam's.
        use_target: ``True`` for ``c(x, y)`` (joint ratio); ``False`` for ``c(x)``, the marginal
            ratio ``d_E(x) / d_U(x)``.
        early_stopping: every ``check_every`` steps, score each member on its own held-out fold
            (ROC AUC of its trusted samples against up to ``holdout_size`` of its union samples)
            and keep the ensemble at the step where the members' mean held-out AUC was highest:
            the number of steps is chosen on held-out data, since a few dozen trusted samples
            otherwise let the discriminator memorise them.
        check_every, holdout_size: see ``early_stopping``.
        calibrate: Platt-scale the out-of-fold logits (``a · logit + b``, fitted on the
            balanced held-out cross-entropy the discriminator is trained with), so the weights'
            scale is honest even when the ranking was found by an overconfident network.

    Example:
        >>> est = CrossFitDiscriminator(folds=3, steps=10, batch_size=8, hidden_sizes=(8,))
        >>> est.name
        'crossfit'
    """

    name = "crossfit"

    def __init__(self, folds: int = 5, steps: int = 1000, batch_size: int = 256, hidden_sizes: Sequence[int] = (256, 256),
                 lr: float = 1e-3, weight_decay: float = 1e-4, use_target: bool = True, early_stopping: bool = False,
                 check_every: int = 50, holdout_size: int = 2048, calibrate: bool = False) -> None:  # fmt: skip
        super().__init__()
        _check_common(folds, steps, batch_size)
        if check_every < 1 or holdout_size < 1:
            raise ValueError(f"`check_every` and `holdout_size` should be >= 1, got {check_every} and {holdout_size}")
        self.early_stopping, self.check_every, self.holdout_size = early_stopping, check_every, holdout_size
        self.calibrate = calibrate
        self.folds, self.steps, self.batch_size = folds, steps, batch_size
        self.hidden_sizes, self.lr, self.weight_decay = tuple(hidden_sizes), lr, weight_decay
        self.use_target = use_target

    def _z(self, ctx: FitContext, x: Tensor, y: Tensor) -> Tensor:
        if not self.use_target:
            return x
        assert ctx.target_embedding is not None
        lead = x.shape[:-1]
        e = ctx.target_embedding(y.reshape(-1, *y.shape[len(lead):]))
        return torch.cat([x, e.reshape(*lead, -1)], dim=-1)

    def fit(self, ctx: FitContext) -> Tensor:
        folds = _trusted_count(ctx, self.folds)
        is_e = ctx.union.is_expert
        x0, y0 = _batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        ens = _FoldEnsemble(ctx, folds, 1, self._z(ctx, x0, y0).shape[-1], self.hidden_sizes, 1, self.lr,
                            self.weight_decay, tag=self._fits * 4 + (1 if self.use_target else 2))  # fmt: skip
        trusted, ones = is_e.float(), torch.ones(len(is_e))
        bce = nn.functional.binary_cross_entropy_with_logits
        held_e, held_u = self._holdout(ens, is_e)
        best_loss = torch.full((ens.net.members,), float("inf"), device=ctx.device)
        best = [p.detach().clone() for p in ens.net.parameters()]
        best_step = torch.zeros(ens.net.members)
        for s in range(self.steps + 1):
            if self.early_stopping and (s % self.check_every == 0 or s == self.steps):
                with torch.no_grad():
                    loss_m = -self._heldout_auc(ctx, ens, held_e, held_u)
                # One stopping step for all members, by their mean held-out AUC: a fold holds only
                # a handful of trusted samples, too few to stop each member on its own.
                loss_m = loss_m.mean().expand_as(loss_m)
                better = loss_m < best_loss
                best_loss = torch.where(better, loss_m, best_loss)
                best_step[better.cpu()] = s
                for b, p in zip(best, ens.net.parameters()):
                    b[better] = p.detach()[better]
            if s == self.steps:
                break
            g = ens.generator(s)
            ie, iu = ens.draw([trusted], self.batch_size, g), ens.draw([ones], self.batch_size, g)
            (xe, ye), (xu, yu) = _batch(ctx, ie), _batch(ctx, iu)
            le, lu = ens.net(self._z(ctx, xe, ye)).squeeze(-1), ens.net(self._z(ctx, xu, yu)).squeeze(-1)
            loss = bce(le, torch.ones_like(le)) + bce(lu, torch.zeros_like(lu))
            ens.step(loss)
        if self.early_stopping:  # each member at the step where its held-out loss was lowest
            with torch.no_grad():
                for b, p in zip(best, ens.net.parameters()):
                    p.copy_(b)

        per_member = self._all_logits(ctx, ens)
        oof = ens.out_of_fold(per_member, 0)
        is_e_d = is_e.to(oof.device)
        scale, shift = _platt(oof, is_e_d) if self.calibrate else (1.0, 0.0)
        oof = scale * oof + shift
        # Held-out discriminator log-loss: the binary cross-entropy of out-of-fold logits.
        held = bce(oof[is_e_d], torch.ones_like(oof[is_e_d])) + bce(oof, torch.zeros_like(oof))
        key = "joint" if self.use_target else "marginal"
        self.diagnostics = {
            f"disc/{key}_heldout_logloss": float(held),
            f"disc/{key}_memorisation": _gauge(ens.in_fold(per_member, 0), oof, is_e_d),
        }
        if self.early_stopping:
            self.diagnostics[f"disc/{key}_steps_kept"] = float(best_step.mean())
            self.diagnostics[f"disc/{key}_heldout_auc"] = float(-best_loss.mean())
        if self.calibrate:
            self.diagnostics[f"disc/{key}_calibration_scale"] = scale
        self._fits += 1
        return oof

    def _holdout(self, ens: _FoldEnsemble, is_e: Tensor) -> tuple[Tensor, Tensor]:
        """Member ``k``'s held-out samples, from fold ``k``: ``[M, T]`` trusted and ``[M, H]`` union
        indices (rows padded by repetition), fixed for the whole fit."""
        g = torch.Generator().manual_seed(ens.ctx.seed + 31 * ens.tag)
        rows_e, rows_u = [], []
        for k in range(ens.folds):
            idx = ens.split.order[ens.split.starts[k] : ens.split.starts[k + 1]]
            rows_e.append(idx[is_e[idx]])
            rows_u.append(idx[torch.randperm(len(idx), generator=g)[: self.holdout_size]])

        def pad(rows: list[Tensor]) -> Tensor:
            width = max(len(r) for r in rows)
            return torch.stack([r.repeat(-(-width // len(r)))[:width] for r in rows])

        return pad(rows_e), pad(rows_u)

    def _heldout_auc(self, ctx: FitContext, ens: _FoldEnsemble, held_e: Tensor, held_u: Tensor) -> Tensor:
        """Per-member ROC AUC of its own held-out trusted samples against its held-out union samples: ``[M]``.
        Rank-based, so a member that ranks well but is overconfident is not stopped early; the
        scale is fixed afterwards by calibration."""
        (xe, ye), (xu, yu) = _batch(ctx, held_e), _batch(ctx, held_u)
        le, lu = ens.net(self._z(ctx, xe, ye)).squeeze(-1), ens.net(self._z(ctx, xu, yu)).squeeze(-1)
        # P(l_e > l_u) + 0.5 P(tie), per member, by comparing every pair (folds hold few trusted samples).
        diff = le.unsqueeze(2) - lu.unsqueeze(1)
        return ((diff > 0).float() + 0.5 * (diff == 0).float()).mean((1, 2))

    def _all_logits(self, ctx: FitContext, ens: _FoldEnsemble) -> Tensor:
        members = ens.net.members

        def chunk(b: dict[str, Any]) -> Tensor:
            x, y = _xy(ctx, b)
            z = self._z(ctx, x.unsqueeze(0), y.unsqueeze(0)).expand(members, -1, -1)
            return ens.net(z).squeeze(-1).T

        return ctx.over_union(chunk, max(1, ctx.inference_batch_size // members), members).T


class ConditionalRatio(RatioEstimator):
    """``log w = log[d_E(x,y)/d_U(x,y)] − (1 − α) · log[d_E(x)/d_U(x)]``, cross-fitted.

    With ``marginal_power`` α = 0 this is the conditional ratio ``π_E(y|x) / π_U(y|x)``: *is this
    the expert's action, here?* With α = 1 it is the joint ratio. A trusted set of one trajectory
    covers a narrow slice of the expert's states, so the joint ratio reweights *states* towards
    that slice and drops clean data; dividing out the state ratio keeps them.

    Two ways to estimate it:

    - ``residual=False`` (default): two cross-fitted discriminators, joint and marginal, and the
      difference of their logits. Both memorise the same trusted states, and the difference
      cancels that: the weights do not follow the states (correlation 0.03 between the log-weight
      and the marginal logit on Walker2d's clean samples). Far from the trusted states both
      logits are very negative and their difference is noise: on Hopper expert & random the
      random transitions are not found (AUC 0.62).
    - ``residual=True``: per fold one marginal discriminator ``m(x)`` and one residual
      ``c(x, y)``, fitted together so that ``stopgrad(m(x)) + c(x, y)`` is the joint
      discriminator; ``c`` is the log-ratio. Measured with 64-64 nets, 300 steps, weight decay
      1e-2: it finds the random transitions of expert & random (Hopper AUC 0.90, Walker2d 0.92)
      but ``c`` keeps part of the state ratio (correlation 0.83 on Walker2d noisy expert): it
      weights the learner towards the trusted *states*, and Walker2d noisy expert scored
      1317 ± 1076 against the default division's 2810 ± 320. Dividing out a
      fitted per-state normaliser ``E_U[exp c | x]`` removed part of that (0.49) but gave random
      transitions the weight of clean ones again, so it is not offered.

    Args:
        marginal_power: α in ``[0, 1]``.
        max_log_ratio: the log-ratio is capped at this value (``log 20`` by default).
        marginal_floor: ``residual=False`` only: divide by the state ratio only down to this value
            (0: everywhere).
        residual: see above.
        **kwargs: passed to the :class:`CrossFitDiscriminator` s (folds, steps, batch_size, ...;
            their defaults: 1 000 steps of 256-256 nets, weight decay 1e-4). Smaller, faster ones
            (``steps=300, hidden_sizes=(64, 64), weight_decay=1e-2``: about 5 s on the MuJoCo
            data instead of 75–155 s) rank as well (AUC) but scored lower on Walker2d (noisy expert 1570 ± 1135 against
            2810 ± 320; expert & random 1812 ± 1042 against 2835 ± 338) and Hopper expert &
            random (722 against 1514): the nearly binary weights of the larger nets serve the
            learner better than the smoother ones of the small nets.
    """

    name = "conditional"

    def __init__(self, marginal_power: float = 0.0, max_log_ratio: float = math.log(20.0), marginal_floor: float = 0.0,
                 residual: bool = False, **kwargs: Any) -> None:  # fmt: skip
        super().__init__()
        if not 0.0 <= marginal_power <= 1.0:
            raise ValueError(f"`marginal_power` should be in [0, 1], got {marginal_power}")
        if marginal_floor < 0:
            raise ValueError(f"`marginal_floor` should be >= 0, got {marginal_floor}")
        self.marginal_power, self.max_log_ratio, self.marginal_floor = marginal_power, max_log_ratio, marginal_floor
        self.residual = residual
        self.joint = CrossFitDiscriminator(use_target=True, **kwargs)
        self.marginal = CrossFitDiscriminator(use_target=False, **kwargs)

    def _fit_residual(self, ctx: FitContext) -> Tensor:
        """One fit of two nets per fold: ``m(x)`` trained as the marginal discriminator and ``c(x, y)``
        trained so that ``stopgrad(m(x)) + c(x, y)`` is the joint one; ``c`` is the log-ratio."""
        j, folds = self.joint, _trusted_count(ctx, self.joint.folds)
        is_e = ctx.union.is_expert
        x0, y0 = _batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        ens = _FoldEnsemble(ctx, folds, 2, 1, j.hidden_sizes, 1, j.lr, j.weight_decay, tag=self._fits * 4 + 3,
                            nets=lambda m: _MarginalResidual(m // 2, x0.shape[-1], j._z(ctx, x0, y0).shape[-1],
                                                             j.hidden_sizes))  # fmt: skip
        trusted, ones = is_e.float(), torch.ones(len(is_e))
        bce = nn.functional.binary_cross_entropy_with_logits
        net = cast(_MarginalResidual, ens.net)
        for s in range(j.steps):
            g = ens.generator(s)
            ie, iu = ens.draw([trusted], j.batch_size, g), ens.draw([ones], j.batch_size, g)
            (xe, ye), (xu, yu) = _batch(ctx, ie), _batch(ctx, iu)
            me, ce = net(xe, j._z(ctx, xe, ye))
            mu, cu = net(xu, j._z(ctx, xu, yu))
            loss = bce(me, torch.ones_like(me)) + bce(mu, torch.zeros_like(mu))
            loss = loss + bce(me.detach() + ce, torch.ones_like(ce)) + bce(mu.detach() + cu, torch.zeros_like(cu))
            ens.step(loss / 2)
        members = folds

        def chunk(b: dict[str, Any]) -> Tensor:
            x, y = _xy(ctx, b)
            x = x.unsqueeze(0).expand(members, -1, -1)
            m, c = net(x, j._z(ctx, x, y.unsqueeze(0).expand(members, *y.shape)))
            return torch.cat([m, c]).T

        per = ctx.over_union(chunk, max(1, ctx.inference_batch_size // members), 2 * members).T  # [2K, n]
        lm, lc = ens.out_of_fold(per, 0), ens.out_of_fold(per, 1)
        is_e_d = is_e.to(lc.device)
        joint = lm + lc
        self.diagnostics = {
            "disc/joint_heldout_logloss": float(bce(joint[is_e_d], torch.ones_like(joint[is_e_d]))
                                                 + bce(joint, torch.zeros_like(joint))),  # fmt: skip
            "disc/marginal_heldout_logloss": float(bce(lm[is_e_d], torch.ones_like(lm[is_e_d]))
                                                    + bce(lm, torch.zeros_like(lm))),  # fmt: skip
            "disc/memorisation": _gauge(ens.in_fold(per, 1), lc, is_e_d),
        }
        self._fits += 1
        return (lc + self.marginal_power * lm).clamp(max=self.max_log_ratio)

    def fit(self, ctx: FitContext) -> Tensor:
        if self.residual:
            return self._fit_residual(ctx)
        lj = self.joint.fit(ctx)
        lm = self.marginal.fit(ctx) if self.marginal_power < 1 else torch.zeros_like(lj)
        if self.marginal_floor > 0:
            lm = lm.clamp(min=math.log(self.marginal_floor))
        self.diagnostics = {**self.joint.diagnostics, **self.marginal.diagnostics}
        self._fits += 1
        return (lj - (1 - self.marginal_power) * lm).clamp(max=self.max_log_ratio)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "joint": self.joint.state_dict(), "marginal": self.marginal.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.joint.load_state_dict(state.get("joint", {}))
        self.marginal.load_state_dict(state.get("marginal", {}))


class FactorisedClassifierRatio(RatioEstimator):
    """``log w = log p_E(y|x) − log p_U(y|x) [+ α · log d_E(x)/d_U(x)]`` from cross-fitted classifier heads.

    ``p_U`` is modelled one of two ways:

    - ``channel=True`` (default): the union's labels are the trusted labels passed through a
      noisy channel, ``p_U(ỹ|x) = Σ_y p_E(y|x) T[y, ỹ]``. ``T`` (``C × C``, rows sum to 1) is
      fitted by EM on the union's out-of-fold ``p_E``: the log-likelihood is concave in ``T``, so
      the fit has no bad local optimum. ``p_U`` then shares ``p_E``'s errors instead of adding
      its own, and a hard clean sample that ``p_E`` finds unlikely (but likelier than the
      classes its label could have been flipped *from*) keeps a fair weight. Right when the
      corruption depends on the label (symmetric, pair-flip, "some actions replaced by random
      ones"); for noise that depends on ``x`` itself use ``channel=False``.
    - ``channel=False``: a second group of heads fitted on the union.

    Round 0 fits, for every fold ``k`` at once, a classifier ``p_E`` on the trusted samples outside
    fold ``k`` (and with ``channel=False`` a classifier ``p_U`` on all union samples outside it). Each refinement round
    refits ``p_E`` on the union outside fold ``k``, drawn ∝ the previous round's weights (trusted
    samples at weight 1, weights below ``select_below`` dropped), or on all of it with the
    channel's forward-corrected loss (``refine``): with more clean data ``p_E``
    knows the clean labels better, and the ratio sharpens. A refinement round's sampling weights
    come from members that saw the other folds, so from round 1 on a sample's weight depends on
    its own fold only through the *other* samples' weights (never through a model fitted on it).
    The round kept is chosen by an out-of-fold criterion that needs no corruption flag or reward:
    with ``channel=True`` the held-out log-likelihood of **all the union's labels** under the
    channel model (``p_E`` through ``T``); with ``channel=False`` the held-out log-loss of the
    trusted labels. (The trusted log-loss favours early rounds: round 0's trusted-only heads
    select the union samples that agree with the trusted labels, so round 1's heads have seen
    look-alikes of every trusted sample. On the digits protocol, 6 runs, the union criterion
    picked round 3 five times and round 2 once, the rounds whose ``p_E`` was most accurate on the
    clean samples (within 0.6 points); the trusted one picked round 1 every time.)

    Args:
        folds: number of folds ``K``.
        steps: Adam steps of round 0 (both head groups at once).
        refine_steps: Adam steps of each refinement round.
        rounds: at most this many refinement rounds (0: the plain factorised ratio).
        batch_size: samples per head per step.
        hidden_sizes, lr, weight_decay: the heads' MLP and Adam.
        select_below: refinement trains ``p_E`` only on samples whose ratio is at least this.
        clip: cap on the ratio used as a refinement sampling weight.
        marginal_power: α; > 0 multiplies in a cross-fitted ``x``-only ratio to that power
            (0 when trusted and supplementary inputs share one distribution).
        calibrate: temperature-scale each head group on held-out data (``p_E`` on the trusted
            samples' out-of-fold log-loss, ``p_U`` on the union's): heads fitted to zero
            training loss are overconfident, which turns every hard clean sample into a
            "contradiction" and drops it.
        channel: model ``p_U`` as ``p_E`` through a fitted label-noise channel (above).
        refine: how a refinement round refits ``p_E``. ``"weighted"`` (the only one without the
            channel): on the union drawn ∝ the previous round's weights, those under
            ``select_below`` dropped. ``"forward"``: on the whole union, each supplementary label
            scored through the previous round's channel (``log Σ_y p_E(y|x) T[y, ỹ]``, the
            forward-corrected loss) and each trusted label directly: nothing is dropped, so a
            cluster of systematically flipped labels that round 0's heads misread cannot teach
            ``p_E`` the flip (under the channel, the cluster's other labels are likely only under
            the right class). ``"auto"`` (the default with the channel): round 1 fits both and
            keeps the one with the lower held-out union log-loss (the round criterion), later
            rounds are weighted. Digits, 3 seeds: weighted wins under symmetric noise, forward
            under pair-flip 60% (``recipes/digits/README.md``).
        marginal: keyword arguments of that marginal :class:`CrossFitDiscriminator`.
    """

    name = "factorised"

    def __init__(self, folds: int = 5, steps: int = 500, refine_steps: int = 1000, rounds: int = 3, batch_size: int = 64,
                 hidden_sizes: Sequence[int] = (256, 256), lr: float = 1e-3, weight_decay: float = 0.0,
                 select_below: float = 0.5, clip: float = 10.0, marginal_power: float = 0.0,
                 calibrate: bool = False, channel: bool = True, refine: str | None = None,
                 marginal: dict[str, Any] | None = None) -> None:  # fmt: skip
        super().__init__()
        refine = refine or ("auto" if channel else "weighted")
        if refine not in ("auto", "forward", "weighted"):
            raise ValueError(f"`refine` should be 'auto', 'forward' or 'weighted', got {refine!r}")
        if refine != "weighted" and not channel:
            raise ValueError(f"`refine={refine!r}` reads the union's labels through the label-noise channel; "
                             "with `channel=False` use `refine='weighted'`")  # fmt: skip
        _check_common(folds, steps, batch_size)
        if rounds < 0 or refine_steps < 1:
            raise ValueError(f"`rounds` should be >= 0 and `refine_steps` >= 1, got {rounds} and {refine_steps}")
        if not 0.0 <= marginal_power <= 1.0:
            raise ValueError(f"`marginal_power` should be in [0, 1], got {marginal_power}")
        self.folds, self.steps, self.refine_steps, self.rounds = folds, steps, refine_steps, rounds
        self.batch_size, self.hidden_sizes, self.lr, self.weight_decay = batch_size, tuple(hidden_sizes), lr, weight_decay
        self.select_below, self.clip, self.marginal_power = select_below, clip, marginal_power
        self.calibrate, self.channel, self.refine = calibrate, channel, refine
        self.channel_matrix: Tensor | None = None
        self._label_counts: Tensor | None = None  # the union's label counts, read by the channel's first pass
        self.temperatures = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
        self.marginal = CrossFitDiscriminator(use_target=False, **(marginal or {}))
        self.round_logloss: list[float] = []
        self.refined: list[str] = []  # each refinement round's kind ("weighted" or "forward")

    def _fit_heads(self, ctx: FitContext, ens: _FoldEnsemble, weights: Sequence[Tensor], steps: int,
                   log_channel: Tensor | None = None) -> None:  # fmt: skip
        """Cross-entropy steps on draws ∝ ``weights``; with ``log_channel`` (``log T``), the union's
        supplementary samples are scored through the channel (``log Σ_y p_E(y|x) T[y, ỹ]``: the
        forward-corrected loss) and the trusted ones directly."""
        assert ctx.num_classes is not None
        c = ctx.num_classes
        is_e = ctx.union.is_expert
        for _ in range(steps):
            idx = ens.draw(weights, self.batch_size, ens.generator(ens.steps_done))
            x, y = _batch(ctx, idx)
            logits = ens.net(x).reshape(-1, c)
            y = y.reshape(-1).long()
            if log_channel is None:
                ens.step(nn.functional.cross_entropy(logits, y))
                continue
            lp = torch.log_softmax(logits, -1)
            clean = lp.gather(1, y[:, None]).squeeze(1)
            noisy = through_channel(lp, log_channel, y)
            ens.step(-torch.where(is_e[idx.reshape(-1)].to(lp.device), clean, noisy).mean())

    def _log_probs(self, ens: _FoldEnsemble, ctx: FitContext) -> Tensor:
        """``[M, n, len(temperatures)]``: every member's ``log p(y|x)`` at every temperature."""
        temps = torch.tensor(self.temperatures, device=ctx.device)
        m, t = ens.net.members, len(temps)

        def lp(b: dict[str, Any]) -> Tensor:
            x, y = _xy(ctx, b)
            out = ens.net(x.unsqueeze(0).expand(m, *x.shape))
            y = y.reshape(-1).long()
            scaled = torch.log_softmax(out.unsqueeze(-2) / temps[:, None], -1)  # [M, B, T, C]
            idx = y.view(1, -1, 1, 1).expand(m, -1, t, 1)
            return scaled.gather(-1, idx).squeeze(-1).reshape(m, -1, t).permute(1, 0, 2).reshape(-1, m * t)

        flat = ctx.over_union(lp, max(1, ctx.inference_batch_size // m), m * t)  # [n, M·T]
        return flat.reshape(-1, m, t).permute(1, 0, 2)

    def _calibrated(self, ens: _FoldEnsemble, lp: Tensor, group: int, on: Tensor) -> tuple[Tensor, float]:
        """Group ``group``'s out-of-fold ``log p(y|x)`` at the temperature with the lowest held-out
        log-loss on the samples ``on`` (trusted samples for p_E, the union for p_U)."""
        oof = torch.stack([ens.out_of_fold(lp[..., j], group) for j in range(lp.shape[-1])], -1)  # [n, T]
        losses = -oof[on].mean(0)
        j = int(losses.argmin()) if self.calibrate else self.temperatures.index(1.0)
        return oof[:, j], self.temperatures[j]

    def fit(self, ctx: FitContext) -> Tensor:
        if ctx.num_classes is None:
            raise ValueError("estimator='factorised' needs discrete targets (target_embedding='onehot' or "
                             "'random_projection', or `num_classes`); for continuous actions use 'conditional'")  # fmt: skip
        folds = _trusted_count(ctx, self.folds)
        is_e = ctx.union.is_expert
        x0, _ = _batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        base = self._fits * 16
        groups = 1 if self.channel else 2
        heads = _FoldEnsemble(ctx, folds, groups, x0.shape[-1], self.hidden_sizes, ctx.num_classes, self.lr,
                              self.weight_decay, tag=base + 3)  # fmt: skip
        self._fit_heads(ctx, heads, [is_e.float(), torch.ones(len(is_e))][:groups], self.steps)
        if self.channel:
            logr, in_logr, loss, trusted_loss, t_e = self._channel_ratio(ctx, heads, is_e)
            gauge, t_u = _gauge(in_logr, logr, is_e.to(logr.device)), float("nan")
            lp_u = None
        else:
            lp = self._log_probs(heads, ctx)
            is_e_d = is_e.to(lp.device)
            lp_e, t_e = self._calibrated(heads, lp, 0, is_e_d)
            lp_u, t_u = self._calibrated(heads, lp, 1, torch.ones_like(is_e_d))
            one = self.temperatures.index(1.0)
            gauge = _gauge(heads.in_fold(lp[..., one], 0) - heads.in_fold(lp[..., one], 1),
                           heads.out_of_fold(lp[..., one], 0) - heads.out_of_fold(lp[..., one], 1), is_e_d)  # fmt: skip
            logr, loss = lp_e - lp_u, float(-lp_e[is_e_d].mean())
            trusted_loss = loss
        is_e_d = is_e.to(logr.device)
        temps, channels, trusted_losses = [t_e], [self.channel_matrix], [trusted_loss]
        best_logr, best_loss = logr, loss
        self.round_logloss = [best_loss]
        self.refined = []
        for r in range(self.rounds):
            w = logr.exp().clamp(max=self.clip)
            w = torch.where(w >= self.select_below, w, torch.zeros_like(w))
            w = torch.where(is_e_d, torch.ones_like(w), w).cpu()
            kinds = [self.refine] if self.refine != "auto" else ["weighted", "forward"] if r == 0 else ["weighted"]
            log_t = None if self.channel_matrix is None else self.channel_matrix.to(ctx.device).clamp_min(1e-12).log()
            tries = []
            for kind in kinds:
                refit = _FoldEnsemble(ctx, folds, 1, x0.shape[-1], self.hidden_sizes, ctx.num_classes, self.lr,
                                      self.weight_decay, tag=base + 4 + r)  # fmt: skip
                refit.split = heads.split  # same folds: a sample's p_E and p_U never saw it
                if kind == "forward":  # the whole union, its labels read through the last round's channel
                    assert log_t is not None
                    self._fit_heads(ctx, refit, [torch.ones(len(w))], self.refine_steps, log_channel=log_t)
                else:
                    self._fit_heads(ctx, refit, [w], self.refine_steps)
                if self.channel:
                    tries.append((*self._channel_ratio(ctx, refit, is_e), self.channel_matrix, kind))
                else:
                    assert lp_u is not None
                    lp_e, t_r = self._calibrated(refit, self._log_probs(refit, ctx), 0, is_e_d)
                    loss = float(-lp_e[is_e_d].mean())
                    tries.append((lp_e - lp_u, lp_e - lp_u, loss, loss, t_r, None, kind))  # (in-fold unused)
            # With refine="auto", round 1's two refits compete on the union's held-out log-loss.
            logr, _, loss, trusted_loss, t_r, self.channel_matrix, kind = min(tries, key=lambda t: t[2])
            self.refined.append(kind)
            temps.append(t_r)
            trusted_losses.append(trusted_loss)
            channels.append(self.channel_matrix)
            self.round_logloss.append(loss)
            if loss < best_loss:
                best_logr, best_loss = logr, loss
        kept = self.round_logloss.index(best_loss)
        self.channel_matrix = channels[kept]
        self.diagnostics = {
            "disc/heldout_trusted_logloss": trusted_losses[kept],
            "disc/rounds_kept": float(kept),
            "disc/memorisation": gauge,
            "disc/temperature_expert": temps[kept],
        }
        if self.channel and self.channel_matrix is not None:
            self.diagnostics["disc/channel_clean_fraction"] = self._clean_fraction()
            self.diagnostics["disc/heldout_union_logloss"] = best_loss
            self.diagnostics["disc/forward_refits"] = float(self.refined[:kept].count("forward"))
        else:
            self.diagnostics["disc/temperature_union"] = t_u
        if self.marginal_power > 0:
            best_logr = best_logr + self.marginal_power * self.marginal.fit(ctx)
            self.diagnostics |= self.marginal.diagnostics
        self._fits += 1
        return best_logr

    def _channel_ratio(self, ctx: FitContext, ens: _FoldEnsemble,
                       is_e: Tensor) -> tuple[Tensor, Tensor, float, float, float]:  # fmt: skip
        """Out-of-fold and in-fold ``log p_E(ỹ|x) − log Σ_y p_E(y|x) T[y, ỹ]`` with ``T`` fitted by EM
        on the out-of-fold ``p_E`` (stored in :attr:`channel_matrix`); the union's held-out
        log-loss under the channel model (the round-selection criterion), the held-out trusted
        log-loss, and the temperature used."""
        assert ctx.num_classes is not None
        c, folds = ctx.num_classes, ens.folds
        fold = ens.split.fold.to(ctx.device)

        def logits(b: dict[str, Any]) -> Tensor:
            x, y = _xy(ctx, b)
            out = ens.net(x.unsqueeze(0).expand(ens.net.members, *x.shape))  # [K, B, C]
            f, ar = fold[b["index"].to(ctx.device)], torch.arange(len(x), device=ctx.device)
            return torch.cat([out[f, ar], out[(f + 1) % folds, ar], y.reshape(-1, 1).float()], -1)

        flat = ctx.over_union(logits, ctx.inference_batch_size, 2 * c + 1)
        oof, inf, y = flat[:, :c], flat[:, c : 2 * c], flat[:, -1].long()
        is_e_d = is_e.to(flat.device)
        losses = [float(-torch.log_softmax(oof[is_e_d] / t, -1).gather(1, y[is_e_d, None]).mean())
                  for t in self.temperatures]  # fmt: skip
        j = int(torch.tensor(losses).argmin()) if self.calibrate else self.temperatures.index(1.0)
        t = self.temperatures[j]
        lp, lp_in = torch.log_softmax(oof / t, -1), torch.log_softmax(inf / t, -1)
        log_t = fit_label_channel(lp, y).log()
        self.channel_matrix = log_t.exp().cpu()
        self._label_counts = torch.bincount(y.cpu(), minlength=c)

        def ratio(lpx: Tensor) -> tuple[Tensor, Tensor]:
            noisy = through_channel(lpx, log_t, y)  # log p_U(ỹ|x) under the channel
            return lpx.gather(1, y[:, None]).squeeze(1) - noisy, noisy

        (logr, noisy), (in_logr, _) = ratio(lp), ratio(lp_in)
        return logr, in_logr, float(-noisy.mean()), losses[j], t

    def _clean_fraction(self) -> float:
        """The channel's estimate of the fraction of union labels that are the trusted labeller's:
        ``Σ_y P(y) T[y, y]`` with ``P(y)`` the union's label frequencies (counted in the channel's
        own pass over the union, not read again)."""
        assert self.channel_matrix is not None and self._label_counts is not None
        freq = self._label_counts.float()
        return float((freq / freq.sum() * self.channel_matrix.diag()).sum())

    def state_dict(self) -> dict[str, Any]:
        state = {**super().state_dict(), "round_logloss": list(self.round_logloss), "refined": list(self.refined)}
        if self.channel_matrix is not None:
            state["channel_matrix"] = self.channel_matrix.tolist()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.round_logloss = list(state.get("round_logloss", []))
        self.refined = list(state.get("refined", []))
        if "channel_matrix" in state:
            self.channel_matrix = torch.tensor(state["channel_matrix"])


class MixtureActionRatio(RatioEstimator):
    """``log w = log P(clean | x, a) − log(1 − ε̄)`` under a mixture model of the union's actions: the
    continuous-action analogue of the label-noise channel, for corruption that replaces actions by
    ones that do not depend on the state.

    The union's action at ``x`` is modelled as the trusted policy's, ``π_E(a|x)``, with probability
    ``1 − ε(x)`` and as noise ``q(a)`` with probability ``ε(x)``: ``q`` uniform on the box the union's
    actions span (random actions, a random policy's trajectories, "some actions replaced by uniform
    ones"), so ``p_U(a|x) = (1 − ε(x)) π_E(a|x) + ε(x) q(a)`` and
    ``P(clean | x, a) = (1 − ε(x)) π_E(a|x) / p_U(a|x)``. ``π_E`` is a Gaussian MLP (mean and log-std
    per action dimension) with, in the same network, the noise gate ``ε(x)`` (``gate=True``; a
    constant ``ε`` otherwise), cross-fitted over ``folds``. Round 0 fits ``π_E`` on the trusted
    samples outside each fold, with one ``ε`` fitted by EM; each further round is an EM step:
    ``π_E`` refitted on the union outside each fold drawn ∝ every sample's ``P(clean)``, and the gate
    on the union's ``P(noise)``. The std temperature and the round kept are chosen by the
    out-of-fold log-likelihood of **all the union's actions** under the mixture: no corruption
    flag, no reward. Since ``P(clean) ≤ 1``, no sample can weigh more than ``1 / (1 − ε̄)``
    (``ε̄``: the estimated noise share of the supplementary data), so no trusted sample takes the
    union's mass.

    Unlike :class:`ConditionalRatio` it needs no ratio of state densities: a random policy's
    transitions at states the trusted trajectory never visits are found by their actions (no
    Gaussian fits uniform actions as well as ``q`` does, and the gate learns that those states
    hold noise). It is wrong for corruption whose actions depend on the state (a worse but
    deterministic policy): use ``"conditional"`` there.

    Args:
        folds: number of folds ``K``.
        steps: Adam steps of round 0 (on the trusted samples).
        refine_steps: Adam steps of each EM round.
        rounds: EM rounds after round 0.
        batch_size: samples per member per step.
        hidden_sizes, lr, weight_decay: the heads' MLP and Adam.
        min_log_std: floor of the heads' log-std.
        gate: a state-dependent noise share ``ε(x)`` (else one ``ε`` for all states).
        dof: 0 for Gaussian heads; > 0 for Student-t heads with these degrees of freedom, whose
            heavier tails keep a clean action the heads predict a few scales off on the clean side.
        outlier: share ``η`` of **single action dimensions** the clean model lets fall anywhere in
            the box: when the union is scored, each dimension's clean density is
            ``(1 − η) π_E(a_j|x) + η q_j(a_j)`` (the heads are trained with the plain one), so a
            clean action with one dimension the heads predict badly loses a factor ``η``, not
            ``exp(−z²/2)``, while an action noisy in every dimension still loses ``η`` per
            dimension. 0 (the default): the plain heads. On few action dimensions a fixed share
            also calls noise clean (with 2-D actions a uniform action that matches the policy in
            one dimension looks like a clean one with the other dimension off), so ``"auto"``
            takes, at each std temperature, the largest share of (0.2, 0.1, 0.05, 0.02, 0.01, 0)
            under which at most ``max_leak`` more of the uniform actions drawn at the supplementary
            states come out clean (``P(clean) > 0.5``) than with the plain heads: a check against
            the model's own noise, no corruption flag. (The union's held-out likelihood cannot
            choose it: it prefers 0 or 0.05 to 0.2 on MuJoCo tasks where 0 drops 14–29% of the
            clean transitions.) Its cost was lost in the noise of a shared CPU (MuJoCo fits of
            160–205 s against 150–230 s with the plain heads).
        max_leak: the share of uniform actions ``outlier="auto"`` lets pass as clean beyond the
            plain heads'.
        refit_floor: in the EM rounds every union sample is drawn for ``π_E`` with at least this
            ``P(clean)``, and the gate's noise target is at most ``1 − refit_floor``, so clean
            samples at states the trusted set does not cover (an episode's first steps) can be
            learnt and come back; 0: plain EM. Measured on Walker2d expert & random (seed 0): the
            plain mixture drops 100% of every episode's first 5 steps, a floor of 0.3 7.5%; in
            every round it also lets the random policy's transitions in (their weight 0.12–0.31
            of a clean one's), in the first round only (``floor_rounds=1``) much less (0.04–0.12).
        floor_rounds: the floor applies to the first this many EM rounds only (0: to all).

    Example:
        >>> MixtureActionRatio(folds=3, steps=10).name
        'mixture'
    """

    name = "mixture"

    def __init__(self, folds: int = 5, steps: int = 500, refine_steps: int = 1000, rounds: int = 3, batch_size: int = 256,
                 hidden_sizes: Sequence[int] = (256, 256), lr: float = 1e-3, weight_decay: float = 0.0,
                 min_log_std: float = -5.0, gate: bool = True, dof: float = 0.0, outlier: float | str = 0.0,
                 max_leak: float = 0.01, refit_floor: float = 0.0, floor_rounds: int = 0) -> None:  # fmt: skip
        super().__init__()
        _check_common(folds, steps, batch_size)
        if rounds < 0 or refine_steps < 1:
            raise ValueError(f"`rounds` should be >= 0 and `refine_steps` >= 1, got {rounds} and {refine_steps}")
        self.folds, self.steps, self.refine_steps, self.rounds = folds, steps, refine_steps, rounds
        self.batch_size, self.hidden_sizes, self.lr, self.weight_decay = batch_size, tuple(hidden_sizes), lr, weight_decay
        if dof < 0:
            raise ValueError(f"`dof` should be >= 0 (0: Gaussian), got {dof}")
        if outlier != "auto" and not (isinstance(outlier, (int, float)) and 0.0 <= outlier < 1.0):
            raise ValueError(f"`outlier` is a share of action dimensions in [0, 1) or 'auto', got {outlier!r}")
        if not 0.0 < max_leak < 1.0:
            raise ValueError(f"`max_leak` should be in (0, 1), got {max_leak}")
        if not 0.0 <= refit_floor < 1.0:
            raise ValueError(f"`refit_floor` should be in [0, 1), got {refit_floor}")
        if floor_rounds < 0:
            raise ValueError(f"`floor_rounds` should be >= 0 (0: every round), got {floor_rounds}")
        self.max_leak, self.refit_floor, self.floor_rounds = max_leak, refit_floor, floor_rounds
        self.outlier_grid = (0.2, 0.1, 0.05, 0.02, 0.01)
        self.min_log_std, self.gate, self.dof, self.outlier = min_log_std, gate, dof, outlier
        self.temperatures = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
        self.noise_fraction = float("nan")
        self.round_loglik: list[float] = []

    def _gaussian(self, out: Tensor, a: Tensor, temperature: float = 1.0, eta: float = 0.0,
                  log_q_dims: Tensor | None = None) -> Tensor:  # fmt: skip
        """``log π_E(a|x)`` summed over action dimensions, ``out = [μ, log σ, ...]``: a Gaussian of std
        ``τσ`` or, with ``dof`` > 0, a Student-t of that scale and ``dof`` degrees of freedom; with
        ``eta`` > 0 each dimension's density is mixed with ``q_j`` (``log_q_dims`` ``[d]``) at that share."""
        d = a.shape[-1]
        mean, log_std = out[..., :d], out[..., d : 2 * d].clamp(self.min_log_std, 2.0) + math.log(temperature)
        z2 = ((a - mean) / log_std.exp()) ** 2
        if self.dof > 0:
            nu = self.dof
            const = math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi)
            per_dim = const - log_std - 0.5 * (nu + 1) * torch.log1p(z2 / nu)
        else:
            per_dim = -0.5 * z2 - log_std - 0.5 * math.log(2 * math.pi)
        if eta > 0:
            assert log_q_dims is not None, "a per-dimension outlier share needs the box's log q_j"
            per_dim = torch.logaddexp(per_dim + math.log1p(-eta), log_q_dims + math.log(eta))
        return per_dim.sum(-1)

    def _fit_heads(self, ctx: FitContext, ens: _FoldEnsemble, clean: Tensor, steps: int, noisy: Tensor | None) -> None:
        """``steps`` of the Gaussian NLL on draws ∝ ``clean`` and, given ``noisy`` (a ``P(noise)`` per
        union sample), the gate's cross-entropy against it on uniform draws."""
        bce = nn.functional.binary_cross_entropy_with_logits
        ones = torch.ones(len(clean))
        for _ in range(steps):
            g = ens.generator(ens.steps_done)
            x, a = _batch(ctx, ens.draw([clean], self.batch_size, g))
            if noisy is None:
                loss = -self._gaussian(ens.net(x), a.float()).mean()
            else:  # the gate's uniform draws go through the same forward pass
                idx = ens.draw([ones], self.batch_size, g)
                xu, _ = _batch(ctx, idx)
                out = ens.net(torch.cat([x, xu], 1))
                b = x.shape[1]
                loss = -self._gaussian(out[:, :b], a.float()).mean() + bce(out[:, b:, -1], noisy[idx].to(xu.device))
            ens.step(loss)

    def _pass(self, ctx: FitContext, ens: _FoldEnsemble, width: int, d: int) -> tuple[Tensor, Tensor, Tensor]:
        """Out-of-fold and in-fold network outputs ``[n, width]`` and the actions ``[n, d]`` of every union sample."""
        fold, k = ens.split.fold.to(ctx.device), ens.folds

        def chunk(b: dict[str, Any]) -> Tensor:
            x, a = _xy(ctx, b)
            out = ens.net(x.unsqueeze(0).expand(k, *x.shape))  # [K, B, width]
            f, ar = fold[b["index"].to(ctx.device)], torch.arange(len(x), device=ctx.device)
            return torch.cat([out[f, ar], out[(f + 1) % k, ar], a.reshape(len(x), -1).float()], -1)

        flat = ctx.over_union(chunk, ctx.inference_batch_size, 2 * width + d)
        return flat[:, :width], flat[:, width : 2 * width], flat[:, 2 * width :]

    @staticmethod
    def _log_clean(out: Tensor, log_pe: Tensor, log_q: Tensor, eps: float | None) -> tuple[Tensor, Tensor]:
        """``log P(clean | x, a)`` and ``log p_U(a|x)`` from ``log π_E(a|x)`` and, for the gate's
        ``ε(x)`` (``eps=None``), the network's outputs; or with one ``ε``."""
        if eps is None:
            logit = out[:, -1].clamp(-9.0, 9.0)
            lc, ln = nn.functional.logsigmoid(-logit) + log_pe, nn.functional.logsigmoid(logit) + log_q
        else:
            lc, ln = math.log1p(-eps) + log_pe, math.log(eps) + log_q
        log_pu = torch.logaddexp(lc, ln)
        return lc - log_pu, log_pu

    def _outlier_share(self, out: Tensor, a: Tensor, noise_a: Tensor, t: float, log_q_dims: Tensor, log_q: Tensor,
                       supp: Tensor, gated: bool) -> float:  # fmt: skip
        """``outlier`` if fixed; for ``"auto"`` the largest share of the grid under which at most
        ``max_leak`` more of the uniform actions ``noise_a`` at the supplementary states come out
        clean than with the plain heads."""
        if self.outlier != "auto":
            return float(self.outlier)

        def leak(eta: float) -> float:  # share of the uniform actions called clean
            eps = None if gated else self._em_noise(self._gaussian(out, a, t, eta, log_q_dims), log_q, supp)
            lclean = self._log_clean(out, self._gaussian(out, noise_a, t, eta, log_q_dims), log_q, eps)[0][supp]
            return float((lclean > math.log(0.5)).float().mean())

        floor = leak(0.0)
        return next((eta for eta in self.outlier_grid if leak(eta) <= floor + self.max_leak), 0.0)

    @staticmethod
    def _em_noise(log_pe: Tensor, log_q: Tensor, supp: Tensor, iters: int = 100) -> float:
        """One ``ε`` maximising the supplementary samples' ``Σ log[(1 − ε) π_E + ε q]`` (EM; concave in ε)."""
        eps = 0.5
        for _ in range(iters):
            lc, ln = math.log1p(-eps) + log_pe[supp], math.log(eps) + log_q[supp]
            new = float(torch.sigmoid(ln - lc).mean().clamp(1e-4, 1 - 1e-4))  # mean P(noise | x, a)
            done, eps = abs(new - eps) < 1e-6, new
            if done:
                break
        return eps

    def fit(self, ctx: FitContext) -> Tensor:
        if ctx.num_classes is not None:
            raise ValueError("estimator='mixture' models continuous actions; for discrete targets use 'factorised'")
        folds = _trusted_count(ctx, self.folds)
        is_e = ctx.union.is_expert
        x0, a0 = _batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        d = a0.reshape(1, -1).shape[-1]
        width = 2 * d + (1 if self.gate else 0)
        base = self._fits * 16
        ens = _FoldEnsemble(ctx, folds, 1, x0.shape[-1], self.hidden_sizes, width, self.lr, self.weight_decay,
                            tag=base + 9)  # fmt: skip
        self._fit_heads(ctx, ens, is_e.float(), self.steps, None)
        best: tuple[float, Tensor, Tensor, float, float, float, int] | None = None
        self.round_loglik = []
        for r in range(self.rounds + 1):
            oof, inf, a = self._pass(ctx, ens, width, d)
            is_e_d = is_e.to(a.device)
            lo, hi = a.min(0).values, a.max(0).values
            log_q_dims = -(hi - lo).clamp_min(1e-3).log()  # uniform on the union's action box, per dimension
            log_q = log_q_dims.sum().expand(len(a))
            round_best: tuple[float, Tensor, Tensor, float, float, float] | None = None
            noise_a = lo + (hi - lo) * torch.rand(a.shape, generator=ens.generator(base + 7, r), device="cpu").to(a.device)
            for t in self.temperatures:
                eta = self._outlier_share(oof, a, noise_a, t, log_q_dims, log_q, ~is_e_d, gated=self.gate and r > 0)
                # The gate is trained from round 1 on; before, one ε fitted by EM.
                log_pe = self._gaussian(oof, a, t, eta, log_q_dims)
                eps = None if self.gate and r > 0 else self._em_noise(log_pe, log_q, ~is_e_d)
                lclean, log_pu = self._log_clean(oof, log_pe, log_q, eps)
                ll = float(log_pu[~is_e_d].mean())
                if round_best is None or ll > round_best[0]:
                    eps_bar = float(1 - lclean[~is_e_d].exp().mean())
                    in_lclean = self._log_clean(inf, self._gaussian(inf, a, t, eta, log_q_dims), log_q, eps)[0]
                    round_best = (ll, lclean, in_lclean, eps_bar, t, eta)
            assert round_best is not None
            self.round_loglik.append(round_best[0])
            if best is None or round_best[0] > best[0]:
                best = (*round_best, r)
            if r == self.rounds:
                break
            # EM: π_E refitted on the union drawn ∝ P(clean) (trusted samples: 1), the gate on P(noise).
            floor = self.refit_floor if self.floor_rounds == 0 or r < self.floor_rounds else 0.0
            clean = torch.where(is_e_d, torch.zeros_like(round_best[1]), round_best[1]).exp().clamp(floor, 1).cpu()
            refit = _FoldEnsemble(ctx, folds, 1, x0.shape[-1], self.hidden_sizes, width, self.lr, self.weight_decay,
                                  tag=base + 10 + r)  # fmt: skip
            refit.split = ens.split  # same folds: no sample's π_E ever saw it
            self._fit_heads(ctx, refit, clean, self.refine_steps, 1 - clean if self.gate else None)
            ens = refit
        assert best is not None
        ll, lclean, in_lclean, eps_bar, t, eta, kept = best
        self.noise_fraction = eps_bar
        is_e_d = is_e.to(lclean.device)
        shift = -math.log(max(1 - eps_bar, 1e-6))  # P(clean) / (1 − ε̄): clean supplementary samples weigh ~1
        self.diagnostics = {
            "disc/mixture_noise_fraction": eps_bar,
            "disc/heldout_union_logloss": -ll,
            "disc/rounds_kept": float(kept),
            "disc/std_temperature": t,
            "disc/outlier_share": eta,
            "disc/memorisation": _gauge(in_lclean, lclean, is_e_d),
        }
        self._fits += 1
        return (lclean + shift).clamp(min=-30.0)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "noise_fraction": self.noise_fraction, "round_loglik": list(self.round_loglik)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.noise_fraction = float(state.get("noise_fraction", float("nan")))
        self.round_loglik = list(state.get("round_loglik", []))


class ProductRatio(RatioEstimator):
    """``log w = Σ_k log w_k``: the weights of several estimators, fitted on the same union, multiplied.

    Made for ``"conditional*mixture"``: the conditional ratio ``π_E(a|s)/π_U(a|s)`` chooses among
    clean transitions, and the action-noise mixture's clean posterior, which finds random actions
    at states of their own where the conditional ratio cannot (it divides the state ratio out),
    removes the noise. Each part is fitted as it would be alone; the first part's diagnostics keep
    their names, the others' are written ``disc/<part>/...``. Measured on MuJoCo expert & random
    (3 seeds) it kept both parts' losses, not their wins (Walker2d 1968 against the conditional
    ratio's 2714; HalfCheetah 3466 against the mixture's 4166): a way to compose, not a default.

    Example:
        >>> make_estimator("conditional*mixture@outlier=0.2").name
        'conditional*mixture'
    """

    def __init__(self, *parts: RatioEstimator) -> None:
        super().__init__()
        if len(parts) < 2 or not all(isinstance(q, RatioEstimator) for q in parts):
            raise ValueError(f"ProductRatio multiplies two or more RatioEstimators, got {parts!r}")
        self.parts = tuple(parts)
        self.name = "*".join(q.name for q in parts)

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
    steps, where the walker gets going (the mixture drops all of Walker2d's first steps and about
    half of steps 5–50, held-out trusted ones too); pooled, each transition gets its episode's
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
            lies between episodes (ANOVA ``R²``), the rule ``"auto"`` had before 2026-12-17's
            evening; it pools only 0.25 on Walker2d expert & random, whose short random
            episodes hold little of the variance (recipes/mujoco/README.md, "Episode pooling").
        init_key: the union's episode-start field.
        statistic: what each transition is pooled towards: its episode's ``"mean"`` weight (the
            class's default), or its ``"median"`` (``pool_stat=median``),
            which a few uniform actions the inner estimator calls clean cannot lift and the holes
            at a clean episode's start cannot sink (``λ`` is chosen from the means either way).
            On MuJoCo data with the default's small heads it took a corrupted transition's weight
            from 2.6–5.5% of a clean one's to 0.0–0.7% (recipes/mujoco/README.md, "The
            small-headed default at the paper's protocol"). ``"auto"`` (``pool_stat=auto``;
            :data:`EPISODIC_DEFAULT`'s): the median where it stands for its episode, else the mean.
            The median is a poor centre where the estimator calls most of even the best episodes'
            transitions noise (the replay of a learning agent): there it is a noise-class value.
            So ``"auto"`` takes, over the upper half of the episodes by mean weight, the median of
            each episode's median over its mean (logged as ``disc/pool_median_share``), and pools to
            the medians when that is at least ``MEDIAN_SHARE`` (0.5), to the means otherwise
            (``disc/pool_median``: 1 or 0). Measured on the MuJoCo recipe's data (seed 0): 1.00–1.20
            in the eight calibration cells and the three at the paper's protocol, 0.065 on
            HalfCheetah full replay, where median pooling collapsed 2 of 5 seeds and mean pooling
            did not (recipes/mujoco/README.md, "Full replay at 5 seeds").

    Example:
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


def through_channel(log_p: Tensor, log_t: Tensor, y: Tensor) -> Tensor:
    """``log Σ_y p(y|x_i) T[y, ỹ_i]`` ``[n]``: the observed labels ``ỹ`` ``[n]`` under clean-label
    log-probabilities ``log_p`` ``[n, C]`` passed through the channel ``log T`` ``[C, C]``."""
    return torch.logsumexp(log_p + log_t[:, y].T, dim=1)


def fit_label_channel(log_p: Tensor, y: Tensor, iters: int = 100, tol: float = 1e-6, prior: float = 1e-3) -> Tensor:
    """The label-noise channel ``T[y, ỹ] = P(observed ỹ | clean y)`` that maximises
    ``Σ_i log Σ_y p(y|x_i) T[y, ỹ_i]`` given clean-label log-probabilities ``log_p`` ``[n, C]`` and the
    observed labels ``y`` ``[n]``, by EM (the objective is concave in ``T``: no bad local optimum).
    ``prior`` is a pseudo-count per cell (a class never seen keeps a uniform row).

    Example:
        >>> p = torch.eye(3)[torch.tensor([0, 1, 2, 0, 1, 2])] * 0.98 + 0.01  # a sure classifier
        >>> fit_label_channel(p.log(), torch.tensor([0, 1, 2, 1, 1, 2])).diag().round(decimals=1)
        tensor([0.5000, 1.0000, 1.0000])
    """
    n, c = log_p.shape
    p = log_p.exp().double()
    y = y.to(p.device).long()
    t = torch.full((c, c), 0.5 / max(1, c - 1), dtype=p.dtype, device=p.device).fill_diagonal_(0.5)
    onehot = nn.functional.one_hot(y, c).to(p.dtype)  # [n, C]
    for _ in range(iters):
        q = p * t[:, y].T  # [n, C]: P(clean = y, observed ỹ_i | x_i)
        q = q / q.sum(1, keepdim=True).clamp_min(1e-300)
        counts = q.T @ onehot + prior  # [C clean, C observed]
        new = counts / counts.sum(1, keepdim=True)
        done = float((new - t).abs().max()) < tol
        t = new
        if done:
            break
    return t.clamp_min(1e-12).to(log_p.dtype)


def _platt(logits: Tensor, is_e: Tensor) -> tuple[float, float]:
    """``(a, b)`` minimising the balanced cross-entropy of ``a · logits + b`` (trusted 1 vs union 0)."""
    bce = nn.functional.binary_cross_entropy_with_logits
    le, lu = logits[is_e].double().detach(), logits.double().detach()
    ab = torch.tensor([1.0, 0.0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([ab], lr=0.5, max_iter=100, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = bce(ab[0] * le + ab[1], torch.ones_like(le)) + bce(ab[0] * lu + ab[1], torch.zeros_like(lu))
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    a, b = (float(v) for v in ab.detach())
    return max(a, 0.0), b  # a negative scale would rank trusted samples last: use the shift alone


def _check_common(folds: int, steps: int, batch_size: int) -> None:
    if folds < 2:
        raise ValueError(f"`folds` should be >= 2 (cross-fitting), got {folds}")
    if steps < 1:
        raise ValueError(f"`steps` should be >= 1, got {steps}")
    if batch_size < 1:
        raise ValueError(f"`batch_size` should be >= 1, got {batch_size}")


ESTIMATORS = ("paper", "crossfit", "conditional", "factorised", "mixture")

#: What ``DiscriminatorCallback(estimator="auto")`` fits for continuous targets whose union marks
#: episode starts (``is_init`` on its samples, as the MuJoCo recipe's data do): the action-noise
#: mixture with the per-dimension outlier share chosen against its own noise, pooled over each
#: episode as far as the episode weights stand out (``λ = 1 − 1/F``, :class:`EpisodePooled`),
#: towards each episode's **median** weight where the median stands for its episode, else its mean
#: (``pool_stat=auto``: :class:`EpisodePooled`'s ``statistic``), with small heads fitted quickly
#: (64-64, 300 + 2 × 500 steps at batch 128; the estimator's own defaults, 256-256 and 500 + 3 ×
#: 1 000 at 256, are ``"mixture@outlier=auto@pool_episodes=auto"``). Measured on the MuJoCo
#: calibration table (8 noisy-expert and expert & random cells, 50 trusted transitions, 5 seeds):
#: 93.3% normalised against the oracle's 90.0%, DemoDICE's 83.5% and the conditional ratio's 76.6%
#: (91.6% with mean pooling, 93.2% with the large heads at 3.52× the cost), at 1.16× NBCU's wall
#: time per step, fit included; at the paper's one-trajectory protocol (3 seeds) Walker2d 3139 ±
#: 252 where mean pooling collapsed one seed (2436 ± 848). It loses to mean pooling on
#: HalfCheetah noisy expert (−220 paired) (recipes/mujoco/README.md, "Median pooling becomes the
#: default"). Its noise model is wrong for corruption whose actions depend on the state. On the
#: replay of a learning agent the mixture calls most transitions noise, so an episode's median is a
#: noise-class value: on HalfCheetah full replay (a SAC run's replay, 5 seeds) median pooling
#: collapsed 2 seeds of 5 (2927 ± 1800) and mean pooling scored 4134 ± 49; ``pool_stat=auto`` picks
#: the mean there and the median in every calibration cell (recipes/mujoco/README.md, "Full replay
#: at 5 seeds").
#: For a worse deterministic demonstrator try ``"conditional"``.
EPISODIC_DEFAULT = ("mixture@outlier=auto@pool_episodes=auto"
                    "@hidden_sizes=64x64@steps=300@refine_steps=500@batch_size=128@rounds=2@pool_stat=auto")
#: What it fits for continuous targets without episode starts: the cross-fitted conditional ratio.
#: (The best mixture without pooling, ``"mixture@outlier=auto@refit_floor=0.3@floor_rounds=1"``,
#: tied it on the MuJoCo table: 76.7% against 76.6% normalised, recipes/mujoco/README.md, "The
#: mixture with a first-round floor on the whole table".)
CONTINUOUS_DEFAULT = "conditional"
#: What it fits for discrete targets (labels, discrete actions).
DISCRETE_DEFAULT = "factorised"


def _option(text: str) -> int | float | bool | str | tuple[int, ...]:
    """An option's value: ``true``/``false``, a word some option takes (``auto``, ``forward``,
    ``weighted``, ``r2``, ``mean``, ``median``), ``64x64`` (hidden sizes), an int or a float."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    if text in ("auto", "forward", "weighted", "r2", *EpisodePooled.STATISTICS):
        return text
    try:
        if "x" in text:
            return tuple(int(t) for t in text.split("x"))
        return int(text) if text.lstrip("-").isdigit() else float(text)
    except ValueError:
        raise ValueError(f"cannot read the estimator option value {text!r}: use a number, true/false or 64x64") from None


def make_estimator(name: str, **kwargs: Any) -> RatioEstimator:
    """An estimator by name: ``"crossfit"``, ``"conditional"``, ``"factorised"`` or ``"mixture"``
    (``"paper"`` is the callback's own in-sample discriminator and has no object); names joined
    by ``*`` multiply their weights (:class:`ProductRatio`), each with its own options.

    The name may carry options, ``@``-separated, as a command line writes them:
    ``"conditional@marginal_power=0.5@hidden_sizes=64x64"``. ``pool_episodes=λ`` is not the
    estimator's: it wraps it in :class:`EpisodePooled` (weights pooled over each episode).

    Example:
        >>> make_estimator("conditional", folds=3).name
        'conditional'
        >>> make_estimator("conditional@marginal_power=0.5@folds=3").marginal_power
        0.5
    """
    if "*" in name:
        return ProductRatio(*(make_estimator(part, **kwargs) for part in name.split("*")))
    name, *opts = name.split("@")
    pool: float | str | None = None
    pool_kwargs: dict[str, Any] = {}
    for o in opts:
        key, eq, value = o.partition("=")
        if not eq or not key:
            raise ValueError(f"estimator options are written key=value, got {o!r} in {name!r}")
        v = _option(value)
        if key == "pool_episodes":  # not the estimator's own option: EpisodePooled around it
            pool = v if v in EpisodePooled.RULES else float(v)  # type: ignore[arg-type]
            continue
        if key == "pool_stat":
            pool_kwargs["statistic"] = str(v)
            continue
        kwargs[key] = (v,) if key == "hidden_sizes" and isinstance(v, int) else v  # one hidden layer
    if pool_kwargs and pool is None:
        raise ValueError(f"pool_stat is an option of the episode pooling: add pool_episodes=λ to {name!r}")
    if pool is not None:
        return EpisodePooled(make_estimator(name, **kwargs), strength=pool, **pool_kwargs)
    if name == "crossfit":
        return CrossFitDiscriminator(**kwargs)
    if name == "conditional":
        return ConditionalRatio(**kwargs)
    if name == "factorised":
        return FactorisedClassifierRatio(**kwargs)
    if name == "mixture":
        return MixtureActionRatio(**kwargs)
    raise ValueError(f"`estimator` should be one of {ESTIMATORS} or a RatioEstimator, got {name!r}")
