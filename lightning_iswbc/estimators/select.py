"""``"select"``: the weighting that the user's own held-out trusted samples prefer, among candidates."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from lightning_iswbc.estimators.base import FitContext, RatioEstimator, encoded_batch, trusted_folds
from lightning_iswbc.estimators.ensemble import EnsembleMLP, FoldSplit, check_common

__all__ = ["BASELINES", "CRITERIA", "HeldOutSelection"]

#: Candidates that are not estimators: BC (weight 1 on the trusted samples, 0 elsewhere) and NBCU
#: (weight 1 everywhere).
BASELINES = ("bc", "nbcu")
#: Held-out scores a selection can rank by (lower is better): log-loss, Brier score, error rate.
CRITERIA = ("logloss", "brier", "error")
#: The log-ratio BC gives supplementary samples (a weight of e⁻³⁰: none, but finite).
_NONE = -30.0


class HeldOutSelection(RatioEstimator):
    """Fits every candidate once and keeps the one whose weights train the best classifier of
    *held-out trusted* samples: no corruption flag, no reward.

    The trusted samples are split into ``folds`` parts. For every candidate ``c`` and fold ``k`` a
    small classifier (one member of one batched ensemble) trains on the union without fold ``k``'s
    trusted samples, drawn ∝ ``c``'s weights *as the learner will meet them* (the context's
    ``postprocess``: clip, δ), and is scored on fold ``k``'s trusted samples. The candidate with the
    lowest mean held-out score is kept; ties go to the earlier candidate. Diagnostics:
    ``disc/select/<candidate>/<criterion>`` for every candidate and criterion,
    ``disc/selected/<candidate>`` = 1, the kept candidate's own ``disc/...`` metrics, and the other
    candidates' as ``disc/<candidate>/...``.

    ``"bc"`` and ``"nbcu"`` compete too, so the selection falls back to either where the
    estimators' weights train a worse classifier than the trusted samples alone or the whole union.

    Each candidate is fitted once, on all the data: the held-out trusted samples are out of the
    criterion's classifiers but not out of the candidates' fits. A cross-fitted candidate weights
    every sample by a model that never saw it, but its heads have seen the held-out trusted samples
    of the other folds, which can favour it a little; an in-sample candidate (``"paper"``) would
    have seen the very samples it is scored on, so it is refused.

    For discrete targets (labels, discrete actions) only: the criterion is a classifier's. With one
    trusted trajectory in control, no held-out criterion tried agreed with returns
    (``docs/decisions.md``).

    Args:
        candidates: cross-fitted estimator names with options (``make_estimator``), ``"bc"``, ``"nbcu"``.
        criterion: what ranks them (:data:`CRITERIA`); all three are logged.
        folds: folds of the trusted samples.
        steps, batch_size, hidden_sizes, lr: the criterion's classifiers (Adam).

    Example:
        >>> HeldOutSelection(candidates=("nbcu", "crossfit")).name
        'select'
    """

    name = "select"

    def __init__(self, candidates: Sequence[str] = ("labels", "bc", "nbcu"), criterion: str = "logloss",
                 folds: int = 4, steps: int = 1000, batch_size: int = 64, hidden_sizes: Sequence[int] = (256, 256),
                 lr: float = 1e-3) -> None:  # fmt: skip
        super().__init__()
        check_common(folds, steps, batch_size)
        candidates = tuple(candidates)
        if len(candidates) < 2 or len(set(candidates)) < len(candidates):
            raise ValueError(f"a selection needs at least two different candidates, got {list(candidates)}")
        if criterion not in CRITERIA:
            raise ValueError(f"`criterion` should be one of {', '.join(CRITERIA)}, got {criterion!r}")
        from lightning_iswbc.estimators.registry import make_estimator

        for c in candidates:
            if c in BASELINES:
                continue
            est = make_estimator(c)  # a bad name or option raises now, not after the other fits
            if est.in_sample:
                raise ValueError(f"candidate {c!r} is fitted in sample: its weights have seen the held-out trusted "
                                 "samples it would be scored on, so the selection would favour it; use a "
                                 "cross-fitted estimator ('crossfit', 'factorised', 'labels') or 'bc'/'nbcu'")  # fmt: skip
        self.candidates, self.criterion, self.folds = candidates, criterion, folds
        self.steps, self.batch_size, self.hidden_sizes, self.lr = steps, batch_size, tuple(hidden_sizes), lr
        self.selected_: str | None = None
        self.scores_: dict[str, dict[str, float]] = {}
        self._inner: dict[str, RatioEstimator] = {}

    def fit(self, ctx: FitContext) -> Tensor:
        from lightning_iswbc.estimators.registry import make_estimator

        if ctx.num_classes is None:
            raise ValueError("estimator='select' scores candidates by a classifier of the held-out trusted samples, so "
                             "it needs discrete targets (target_embedding='onehot'); for continuous targets pick an "
                             "estimator (README, 'Which estimator')")  # fmt: skip
        is_e = ctx.union.is_expert
        logs: list[Tensor] = []
        for c in self.candidates:
            if c == "bc":
                log_w = torch.where(is_e, 0.0, _NONE)
            elif c == "nbcu":
                log_w = torch.zeros(len(is_e))
            else:
                est = self._inner.get(c) or make_estimator(c)
                self._inner[c] = est
                log_w = est.fit(ctx).detach().float().cpu()
            logs.append(log_w.cpu())
        self.scores_ = self._scores(ctx, [ctx.postprocess(lw) for lw in logs])
        ranked = [s[self.criterion] for s in self.scores_.values()]
        best = min(range(len(ranked)), key=lambda i: (ranked[i], i))
        self.selected_ = self.candidates[best]
        inner = self._inner.get(self.selected_)
        others = {f"disc/{c}/{k.removeprefix('disc/')}": v for c, e in self._inner.items() if c != self.selected_
                  for k, v in e.diagnostics.items()}  # fmt: skip
        self.diagnostics = {**(inner.diagnostics if inner is not None else {}), **others,
                            **{f"disc/select/{c}/{k}": v for c, s in self.scores_.items() for k, v in s.items()},
                            f"disc/selected/{self.selected_}": 1.0}  # fmt: skip
        self._fits += 1
        return logs[best].to(ctx.device)

    def _scores(self, ctx: FitContext, weights: list[Tensor]) -> dict[str, dict[str, float]]:
        """Every candidate's mean held-out trusted score, per criterion."""
        assert ctx.num_classes is not None
        n_c, k = ctx.num_classes, trusted_folds(ctx, self.folds)
        is_e = ctx.union.is_expert
        n_e = int(is_e.sum())
        # Folds 0..k-1 split the trusted samples; the supplementary ones are in fold k, which no
        # member leaves out.
        fold = torch.full((len(is_e),), k, dtype=torch.long)
        g = torch.Generator().manual_seed(ctx.seed + 7919 * (self._fits + 31))
        fold[torch.nonzero(is_e).reshape(-1)[torch.randperm(n_e, generator=g)]] = torch.arange(n_e) % k
        split = FoldSplit.from_assignment(fold, k + 1)
        # A candidate that leaves no weight outside some fold (every weight under δ, say) trains no
        # classifier there: it scores +inf, and its members draw uniformly so the others train as usual.
        usable = [bool(all(w[(fold != f) & (w > 0)].numel() for f in range(k))) for w in weights]
        weights = [w if ok else torch.ones_like(w) for w, ok in zip(weights, usable)]
        x0, _ = encoded_batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        members = len(weights) * k
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(ctx.seed + 104729 * (self._fits + 31))
            net = EnsembleMLP(members, x0.shape[-1], self.hidden_sizes, n_c).to(ctx.device)
        opt = torch.optim.Adam(net.parameters(), lr=self.lr)
        member_fold = torch.arange(k)
        for s in range(self.steps):
            gen = ctx.generator(81, self._fits, s)
            idx = torch.cat([split.draw_outside(member_fold, self.batch_size, w, gen) for w in weights])
            x, y = encoded_batch(ctx, idx)
            loss = nn.functional.cross_entropy(net(x).reshape(-1, n_c), y.reshape(-1).long())
            opt.zero_grad(set_to_none=True)
            (loss * members).backward()
            ctx.all_reduce_grads(net.parameters())
            opt.step()
        trusted = torch.nonzero(is_e).reshape(-1)
        with torch.no_grad():
            x, y = encoded_batch(ctx, trusted.view(1, -1))
            logp = torch.log_softmax(net(x.expand(members, *x.shape[1:])), -1)  # [M, n_e, C]
        y = y.reshape(-1).long().to(logp.device)
        rows = fold[trusted].to(logp.device)
        cols = torch.arange(n_e, device=logp.device)
        out: dict[str, dict[str, float]] = {}
        for i, c in enumerate(self.candidates):
            lp = logp[i * k + rows, cols]  # [n_e, C]: each trusted sample read by the member that left it out
            p = lp.exp()
            onehot = nn.functional.one_hot(y, n_c).float()
            out[c] = {"logloss": float(-lp.gather(1, y[:, None]).mean()),
                      "brier": float(((p - onehot) ** 2).sum(1).mean()),
                      "error": float((lp.argmax(1) != y).float().mean())}  # fmt: skip
            if not usable[i]:
                out[c] = dict.fromkeys(out[c], float("inf"))
        return out

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "selected": self.selected_, "scores": {c: dict(s) for c, s in self.scores_.items()},
                "inner": {c: e.state_dict() for c, e in self._inner.items()}}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        from lightning_iswbc.estimators.registry import make_estimator

        super().load_state_dict(state)
        self.selected_ = state.get("selected")
        self.scores_ = {c: dict(s) for c, s in state.get("scores", {}).items()}
        self._inner = {}
        for c, inner in state.get("inner", {}).items():
            self._inner[c] = make_estimator(c)
            self._inner[c].load_state_dict(inner)
