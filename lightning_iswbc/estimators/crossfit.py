"""The paper's discriminator, cross-fitted, and the conditional ratio built from two of them.

A discriminator fitted on the same few trusted samples it later weights memorises them: their
weight inflates towards ``n_union / n_trusted`` and the learner trains on them alone (BC in
disguise). Here the union is split into ``folds`` parts; member ``k`` of a batched ensemble is
fitted on every part but ``k`` and weights only the samples of part ``k``, so every union sample,
trusted ones included, is weighted by a model that never saw it (``docs/design.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, cast

import torch
from torch import Tensor, nn

from lightning_iswbc.estimators.base import FitContext, RatioEstimator, encoded_batch, encoded_xy, trusted_folds
from lightning_iswbc.estimators.ensemble import EnsembleMLP, FoldEnsemble, check_common, memorisation_gauge, platt

__all__ = ["ConditionalRatio", "CrossFitDiscriminator"]


class _MarginalResidual(nn.Module):
    """Per member a marginal discriminator ``m(x)`` and a residual ``c(z)``: ``(x, z) -> ([M, B], [M, B])``."""

    def __init__(self, members: int, x_dim: int, z_dim: int, hidden_sizes: Sequence[int]) -> None:
        super().__init__()
        self.marginal = EnsembleMLP(members, x_dim, hidden_sizes, 1)
        self.residual = EnsembleMLP(members, z_dim, hidden_sizes, 1)
        self.members = 2 * members

    def forward(self, x: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        return self.marginal(x).squeeze(-1), self.residual(z).squeeze(-1)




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
        check_common(folds, steps, batch_size)
        if check_every < 1 or holdout_size < 1:
            raise ValueError(f"`check_every` and `holdout_size` should be >= 1, got {check_every} and {holdout_size}")
        if not early_stopping and (check_every != 50 or holdout_size != 2048):
            raise ValueError("`check_every` and `holdout_size` are read by early stopping only: set early_stopping=True "
                             "or drop them")  # fmt: skip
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
        folds = trusted_folds(ctx, self.folds)
        is_e = ctx.union.is_expert
        x0, y0 = encoded_batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        ens = FoldEnsemble(ctx, folds, 1, self._z(ctx, x0, y0).shape[-1], self.hidden_sizes, 1, self.lr,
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
            (xe, ye), (xu, yu) = encoded_batch(ctx, ie), encoded_batch(ctx, iu)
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
        scale, shift = platt(oof, is_e_d) if self.calibrate else (1.0, 0.0)
        oof = scale * oof + shift
        # Held-out discriminator log-loss: the binary cross-entropy of out-of-fold logits.
        held = bce(oof[is_e_d], torch.ones_like(oof[is_e_d])) + bce(oof, torch.zeros_like(oof))
        key = "joint" if self.use_target else "marginal"
        self.diagnostics = {
            f"disc/{key}_heldout_logloss": float(held),
            f"disc/{key}_memorisation": memorisation_gauge(ens.in_fold(per_member, 0), oof, is_e_d),
        }
        if self.early_stopping:
            self.diagnostics[f"disc/{key}_steps_kept"] = float(best_step.mean())
            self.diagnostics[f"disc/{key}_heldout_auc"] = float(-best_loss.mean())
        if self.calibrate:
            self.diagnostics[f"disc/{key}_calibration_scale"] = scale
        self._fits += 1
        return oof

    def _holdout(self, ens: FoldEnsemble, is_e: Tensor) -> tuple[Tensor, Tensor]:
        """Member ``k``'s held-out samples, from fold ``k``: ``[M, T]`` trusted and ``[M, H]`` union
        indices (rows padded by repetition), fixed for the whole fit. A fold with no trusted sample
        (a handful of trusted samples over the folds) borrows the next fold's that has one: that
        member early-stops on trusted samples it trained on, where it would otherwise have none."""
        g = torch.Generator().manual_seed(ens.ctx.seed + 31 * ens.tag)
        rows_e, rows_u = [], []
        for k in range(ens.folds):
            idx = ens.split.order[ens.split.starts[k] : ens.split.starts[k + 1]]
            rows_e.append(idx[is_e[idx]])
            rows_u.append(idx[torch.randperm(len(idx), generator=g)[: self.holdout_size]])
        if any(len(r) == 0 for r in rows_e):  # at least one fold has one: the estimators need 2 trusted samples
            m = len(rows_e)
            rows_e = [r if len(r) else next(rows_e[(k + j) % m] for j in range(1, m) if len(rows_e[(k + j) % m]))
                      for k, r in enumerate(rows_e)]  # fmt: skip

        def pad(rows: list[Tensor]) -> Tensor:
            width = max(len(r) for r in rows)
            return torch.stack([r.repeat(-(-width // len(r)))[:width] for r in rows])

        return pad(rows_e), pad(rows_u)

    def _heldout_auc(self, ctx: FitContext, ens: FoldEnsemble, held_e: Tensor, held_u: Tensor) -> Tensor:
        """Per-member ROC AUC of its own held-out trusted samples against its held-out union samples: ``[M]``.
        Rank-based, so a member that ranks well but is overconfident is not stopped early; the
        scale is fixed afterwards by calibration."""
        (xe, ye), (xu, yu) = encoded_batch(ctx, held_e), encoded_batch(ctx, held_u)
        le, lu = ens.net(self._z(ctx, xe, ye)).squeeze(-1), ens.net(self._z(ctx, xu, yu)).squeeze(-1)
        # P(l_e > l_u) + 0.5 P(tie), per member, by comparing every pair (folds hold few trusted samples).
        diff = le.unsqueeze(2) - lu.unsqueeze(1)
        return ((diff > 0).float() + 0.5 * (diff == 0).float()).mean((1, 2))

    def _all_logits(self, ctx: FitContext, ens: FoldEnsemble) -> Tensor:
        members = ens.net.members

        def chunk(b: dict[str, Any]) -> Tensor:
            x, y = encoded_xy(ctx, b)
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
      cancels that, so the weights do not follow the states. Far from the trusted states both
      logits are very negative and their difference is noise: random transitions at states of
      their own may not be found.
    - ``residual=True``: per fold one marginal discriminator ``m(x)`` and one residual
      ``c(x, y)``, fitted together so that ``stopgrad(m(x)) + c(x, y)`` is the joint
      discriminator; ``c`` is the log-ratio. It finds random transitions at states of their own
      but keeps part of the state ratio, so it weights the learner towards the trusted states
      (``docs/decisions.md``).

    Args:
        marginal_power: α in ``[0, 1]``.
        max_log_ratio: the log-ratio is capped at this value (``log 20`` by default).
        marginal_floor: ``residual=False`` only: divide by the state ratio only down to this value
            (0: everywhere).
        residual: see above.
        folds, steps, batch_size, hidden_sizes, lr, weight_decay, early_stopping, check_every,
            holdout_size, calibrate: the two :class:`CrossFitDiscriminator` s' (the residual fit
            reads ``folds``, ``steps``, ``batch_size``, ``hidden_sizes``, ``lr`` and
            ``weight_decay`` only, and refuses the others).
    """

    name = "conditional"

    def __init__(self, marginal_power: float = 0.0, max_log_ratio: float = math.log(20.0), marginal_floor: float = 0.0,
                 residual: bool = False, folds: int = 5, steps: int = 1000, batch_size: int = 256,
                 hidden_sizes: Sequence[int] = (256, 256), lr: float = 1e-3, weight_decay: float = 1e-4,
                 early_stopping: bool = False, check_every: int = 50, holdout_size: int = 2048,
                 calibrate: bool = False) -> None:  # fmt: skip
        super().__init__()
        if not 0.0 <= marginal_power <= 1.0:
            raise ValueError(f"`marginal_power` should be in [0, 1], got {marginal_power}")
        if marginal_floor < 0:
            raise ValueError(f"`marginal_floor` should be >= 0, got {marginal_floor}")
        if residual and marginal_floor != 0:
            raise ValueError("`marginal_floor` bounds the divided-out state ratio of residual=False; the residual fit "
                             "reads none: drop it or set residual=False")  # fmt: skip
        self.marginal_power, self.max_log_ratio, self.marginal_floor = marginal_power, max_log_ratio, marginal_floor
        self.residual = residual
        self.folds, self.steps, self.batch_size, self.hidden_sizes = folds, steps, batch_size, tuple(hidden_sizes)
        self.lr, self.weight_decay, self.calibrate = lr, weight_decay, calibrate
        self.early_stopping, self.check_every, self.holdout_size = early_stopping, check_every, holdout_size
        if residual and (early_stopping or calibrate):
            raise ValueError("`early_stopping` and `calibrate` are options of the two discriminators of residual=False; "
                             "the residual fit (residual=True) reads neither: drop them or set residual=False")  # fmt: skip
        kwargs: dict[str, Any] = dict(folds=folds, steps=steps, batch_size=batch_size, hidden_sizes=hidden_sizes, lr=lr,
                                      weight_decay=weight_decay, early_stopping=early_stopping, check_every=check_every,
                                      holdout_size=holdout_size, calibrate=calibrate)  # fmt: skip
        self.joint = CrossFitDiscriminator(use_target=True, **kwargs)
        self.marginal = CrossFitDiscriminator(use_target=False, **kwargs)

    def _adopt_parts(self, fresh: RatioEstimator) -> None:
        assert isinstance(fresh, ConditionalRatio)
        for part in ("joint", "marginal"):
            rebuilt = getattr(fresh, part)
            rebuilt.load_state_dict(getattr(self, part).state_dict())
            setattr(self, part, rebuilt)

    def _fit_residual(self, ctx: FitContext) -> Tensor:
        """One fit of two nets per fold: ``m(x)`` trained as the marginal discriminator and ``c(x, y)``
        trained so that ``stopgrad(m(x)) + c(x, y)`` is the joint one; ``c`` is the log-ratio."""
        j, folds = self.joint, trusted_folds(ctx, self.joint.folds)
        is_e = ctx.union.is_expert
        x0, y0 = encoded_batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        ens = FoldEnsemble(ctx, folds, 2, 1, j.hidden_sizes, 1, j.lr, j.weight_decay, tag=self._fits * 4 + 3,
                            nets=lambda m: _MarginalResidual(m // 2, x0.shape[-1], j._z(ctx, x0, y0).shape[-1],
                                                             j.hidden_sizes))  # fmt: skip
        trusted, ones = is_e.float(), torch.ones(len(is_e))
        bce = nn.functional.binary_cross_entropy_with_logits
        net = cast(_MarginalResidual, ens.net)
        for s in range(j.steps):
            g = ens.generator(s)
            ie, iu = ens.draw([trusted], j.batch_size, g), ens.draw([ones], j.batch_size, g)
            (xe, ye), (xu, yu) = encoded_batch(ctx, ie), encoded_batch(ctx, iu)
            me, ce = net(xe, j._z(ctx, xe, ye))
            mu, cu = net(xu, j._z(ctx, xu, yu))
            loss = bce(me, torch.ones_like(me)) + bce(mu, torch.zeros_like(mu))
            loss = loss + bce(me.detach() + ce, torch.ones_like(ce)) + bce(mu.detach() + cu, torch.zeros_like(cu))
            ens.step(loss / 2)
        members = folds

        def chunk(b: dict[str, Any]) -> Tensor:
            x, y = encoded_xy(ctx, b)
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
            "disc/memorisation": memorisation_gauge(ens.in_fold(per, 1), lc, is_e_d),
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


