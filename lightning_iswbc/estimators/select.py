"""``"select"``: the estimator that the user's own held-out trusted data prefer, among candidates."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from lightning_iswbc.estimators.base import FitContext, RatioEstimator, encoded_batch, encoded_xy, trusted_folds
from lightning_iswbc.estimators.ensemble import FoldEnsemble, check_common

__all__ = ["HeldOutSelection"]

#: Candidates that are not estimators: BC (the trusted samples alone) and NBCU (every weight 1).
BASELINES = ("bc", "nbcu")


class HeldOutSelection(RatioEstimator):
    """Fits every candidate and keeps the one whose weights train the best classifier of the
    *held-out trusted* samples: no corruption flag, no reward.

    The union is split into ``folds`` parts; for every candidate ``c`` and fold ``k`` a small
    classifier (one member of one batched ensemble) is trained on the union outside fold ``k``, drawn
    ∝ ``c``'s weights (capped at ``clip``), and scored by its log-loss on fold ``k``'s trusted samples;
    the candidate with the lowest mean held-out trusted log-loss is kept (``disc/select/<name>``: each
    candidate's criterion; ``disc/selected/<name>`` = 1). ``"bc"`` (weight 1 on trusted samples,
    0 elsewhere) and ``"nbcu"`` (1 everywhere) compete as candidates too, so the selection can fall
    back to either. The candidates' weights are fitted once on the whole union, held-out folds
    included, so an in-sample candidate (``"paper"``) has seen the trusted samples it is scored on
    through its weights and is favoured: it is not among the default candidates.

    For discrete targets (labels, discrete actions) only: the criterion is a classifier's
    log-likelihood. With one trusted trajectory in control, no held-out criterion tried agreed with
    returns (``docs/decisions.md``).

    Args:
        candidates: estimator names with options (``make_estimator``), ``"bc"`` or ``"nbcu"``.
        folds: folds of the criterion.
        steps, batch_size, hidden_sizes, lr: the criterion's classifiers (Adam).
        clip: cap on a candidate's weights when it is drawn from.

    Example:
        >>> HeldOutSelection(candidates=("nbcu", "crossfit")).name
        'select'
    """

    name = "select"

    def __init__(self, candidates: Sequence[str] = ("bc", "nbcu", "auto", "crossfit"), folds: int = 4,
                 steps: int = 1000, batch_size: int = 64, hidden_sizes: Sequence[int] = (256, 256), lr: float = 1e-3,
                 clip: float = 10.0) -> None:  # fmt: skip
        super().__init__()
        check_common(folds, steps, batch_size)
        if len(candidates) < 2:
            raise ValueError(f"a selection needs at least two candidates, got {list(candidates)}")
        if clip <= 0:
            raise ValueError(f"`clip` should be > 0, got {clip}")
        from lightning_iswbc.estimators.registry import make_estimator

        for c in candidates:
            if c not in BASELINES:
                make_estimator(c)  # a bad name or option raises now, not after the other fits
        self.candidates, self.folds, self.steps, self.batch_size = tuple(candidates), folds, steps, batch_size
        self.hidden_sizes, self.lr, self.clip = tuple(hidden_sizes), lr, clip
        self.selected_: str | None = None
        self.criteria_: dict[str, float] = {}

    def fit(self, ctx: FitContext) -> Tensor:
        from lightning_iswbc.estimators.registry import make_estimator

        if ctx.num_classes is None:
            raise ValueError("estimator='select' scores candidates by a classifier's held-out trusted log-loss, so it "
                             "needs discrete targets (target_embedding='onehot'); for continuous targets pick an "
                             "estimator (see docs/decisions.md)")  # fmt: skip
        is_e = ctx.union.is_expert
        logs: list[Tensor] = []
        diagnostics: dict[str, float] = {}
        for c in self.candidates:
            if c == "bc":
                log_w = torch.where(is_e, 0.0, -30.0)
            elif c == "nbcu":
                log_w = torch.zeros(len(is_e))
            else:
                est = make_estimator(c)
                log_w = est.fit(ctx).detach().float().cpu()
                diagnostics |= {f"disc/{c.split('@')[0]}/{k.removeprefix('disc/')}": v for k, v in est.diagnostics.items()}
            logs.append(log_w.cpu())
        weights = [lw.clamp(max=30).exp().clamp(max=self.clip) for lw in logs]
        crit = self._criterion(ctx, weights)
        self.criteria_ = dict(zip(self.candidates, crit))
        best = min(range(len(self.candidates)), key=lambda i: crit[i])
        self.selected_ = self.candidates[best]
        self.diagnostics = {**diagnostics, **{f"disc/select/{c}": v for c, v in self.criteria_.items()},
                            f"disc/selected/{self.selected_}": 1.0}  # fmt: skip
        self._fits += 1
        return logs[best].to(ctx.device)

    def _criterion(self, ctx: FitContext, weights: list[Tensor]) -> list[float]:
        """Each candidate's mean held-out trusted log-loss over the folds."""
        assert ctx.num_classes is not None
        folds = trusted_folds(ctx, self.folds)
        x0, _ = encoded_batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        ens = FoldEnsemble(ctx, folds, len(weights), x0.shape[-1], self.hidden_sizes, ctx.num_classes, self.lr, 0.0,
                           tag=self._fits * 16 + 13)  # fmt: skip
        c = ctx.num_classes
        for s in range(self.steps):
            idx = ens.draw(weights, self.batch_size, ens.generator(s))
            x, y = encoded_batch(ctx, idx)
            ens.step(nn.functional.cross_entropy(ens.net(x).reshape(-1, c), y.reshape(-1).long()))
        members = ens.net.members

        def logp(b: dict[str, Any]) -> Tensor:
            x, y = encoded_xy(ctx, b)
            out = torch.log_softmax(ens.net(x.unsqueeze(0).expand(members, *x.shape)), -1)  # [M, B, C]
            return out.gather(-1, y.long().view(1, -1, 1).expand(members, -1, 1)).squeeze(-1).T

        per = ctx.over_union(logp, max(1, ctx.inference_batch_size // members), members).T  # [M, n]
        is_e = ctx.union.is_expert.to(per.device)
        return [float(-ens.out_of_fold(per, g)[is_e].mean()) for g in range(len(weights))]

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "selected": self.selected_, "criteria": dict(self.criteria_)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.selected_ = state.get("selected")
        self.criteria_ = dict(state.get("criteria", {}))
