"""``"select"``: the weighting that the user's own held-out trusted samples prefer, among candidates."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from lightning_iswbc.data import UnionDataset
from lightning_iswbc.estimators.base import FitContext, RatioEstimator, _Subset, encoded_batch, trusted_folds
from lightning_iswbc.estimators.compose import DefensiveMixture
from lightning_iswbc.estimators.ensemble import EnsembleMLP, FoldSplit, check_common
from lightning_iswbc.estimators.registry import make_estimator

__all__ = ["BASELINES", "CANDIDATES", "CRITERIA", "REFIT_SUPPLEMENTARY", "HeldOutSelection"]

#: Candidates that are not estimators: BC (weight 1 on the trusted samples, 0 elsewhere) and NBCU
#: (weight 1 everywhere).
BASELINES = ("bc", "nbcu")
#: The default candidates: the label ratio, BC, and the label ratio mixed half-and-half with NBCU's
#: weights (``w/2 + 1/2``: every weight at least half NBCU's, so a poor ratio fitted on a few trusted
#: samples cannot drop whole groups of clean samples). The mixture stands in for NBCU itself: beside
#: both, the held-out choice moved between NBCU and the mixture on near-ties. Chosen on the
#: robustness suite's digits cells (``docs/decisions.md``); add ``"nbcu"`` to a selection to offer it.
CANDIDATES = ("labels", "bc", "labels@defensive=0.5")
#: Held-out scores a selection can rank by (lower is better): log-loss, Brier score, error rate.
CRITERIA = ("logloss", "brier", "error")
#: At most this many supplementary samples in each per-fold refit (``refit=True``): a bound on cost.
REFIT_SUPPLEMENTARY = 100_000
#: The log-ratio BC gives supplementary samples (a weight of e⁻³⁰: none, but finite).
_NONE = -30.0


class HeldOutSelection(RatioEstimator):
    """Fits every candidate once and keeps the one whose weights train the best classifier of
    *held-out trusted* samples: no corruption flag, no reward.

    The trusted samples are split into ``folds`` parts. For every candidate ``c`` and fold ``k`` a
    small classifier (one member of one batched ensemble) trains on the union without fold ``k``'s
    trusted samples, drawn ∝ ``c``'s weights *as the learner will meet them* (the context's
    ``postprocess``: clip, δ), and is scored on fold ``k``'s trusted samples. The candidate with the
    lowest mean held-out score is kept, ties to the earlier one; with ``tie_se > 0`` the order of the
    candidates is a preference: the earliest whose score lies within ``tie_se`` standard errors of
    the lowest is kept (the standard error of the two candidates' paired per-sample differences, as
    in the one-standard-error rule of cross-validation). Off by default: the held-out log-loss of a
    classifier trained on noisy labels is heavy-tailed, so its standard error is often as large as
    the gap between candidates, and the rule then keeps a worse earlier one (``docs/decisions.md``).
    Diagnostics:
    ``disc/select/<candidate>/<criterion>`` for every candidate and criterion (and
    ``<criterion>_se``, the standard error of its paired difference to the lowest),
    ``disc/selected/<candidate>`` = 1, the kept candidate's own ``disc/...`` metrics, and the other
    candidates' as ``disc/<candidate>/...``.

    ``"bc"`` and ``"nbcu"`` may compete too, so the selection falls back to either where the
    estimators' weights train a worse classifier than the trusted samples alone or the whole union
    (the default offers BC and, for NBCU, the defensive mixture below).
    A candidate ``"X@defensive=s"`` whose ``X`` is a candidate too is ``X``'s weights mixed with
    NBCU's (:class:`~lightning_iswbc.estimators.DefensiveMixture`), made from ``X``'s fits: it costs
    no fit of its own.

    By default (``refit=True``) every estimator candidate is fitted once per fold, without that
    fold's trusted samples, so nothing it is scored on has been seen; only the kept candidate is then
    fitted on everything, for the weights returned. That costs ``folds`` fits per estimator
    candidate, plus one; on large unions the per-fold fits see at most ``refit_supplementary``
    supplementary samples (one uniform draw, shared by every fold and candidate, whose weights are
    0 elsewhere in the criterion's draws), a bound on cost, not a tuned value. With
    ``refit=False`` each candidate is fitted once, on all the data, and scored by those weights: the
    held-out trusted samples are out of the criterion's classifiers but not out of the candidates'
    fits. A cross-fitted candidate weights every sample by a model that never saw it, but its heads
    have seen the held-out trusted samples of the other folds, which favours it where the trusted
    set is small (a few dozen samples: ``docs/decisions.md``). An in-sample candidate (``"paper"``)
    would have seen the very samples it is scored on, so it is refused either way.

    For discrete targets (labels, discrete actions) only: the criterion is a classifier's. With one
    trusted trajectory in control, no held-out criterion tried agreed with returns
    (``docs/decisions.md``).

    Args:
        candidates: cross-fitted estimator names with options (``make_estimator``), ``"bc"``, ``"nbcu"``
            (default :data:`CANDIDATES`).
        criterion: what ranks them (:data:`CRITERIA`); all three are logged.
        folds: folds of the trusted samples.
        steps, batch_size, hidden_sizes, lr: the criterion's classifiers (Adam).
        refit: score the estimator candidates by fits without each fold's trusted samples (``False``:
            by one fit on everything, ``folds`` times cheaper, but leaky on small trusted sets).
        refit_supplementary: at most this many supplementary samples in the per-fold fits (``None``:
            all of them); only with ``refit=True``.
        tie_se: how many standard errors of the paired held-out difference a later candidate must
            beat every earlier one by (0: the lowest mean score wins, ties to the earlier; 1: the
            one-standard-error rule).

    Example:
        >>> HeldOutSelection(candidates=("nbcu", "crossfit")).name
        'select'
    """

    name = "select"

    def __init__(self, candidates: Sequence[str] = CANDIDATES, criterion: str = "logloss",
                 folds: int = 4, steps: int = 1000, batch_size: int = 64, hidden_sizes: Sequence[int] = (256, 256),
                 lr: float = 1e-3, refit: bool = True,
                 refit_supplementary: int | None = REFIT_SUPPLEMENTARY, tie_se: float = 0.0) -> None:  # fmt: skip
        super().__init__()
        check_common(folds, steps, batch_size)
        candidates = tuple(candidates)
        if len(candidates) < 2 or len(set(candidates)) < len(candidates):
            raise ValueError(f"a selection needs at least two different candidates, got {list(candidates)}")
        if criterion not in CRITERIA:
            raise ValueError(f"`criterion` should be one of {', '.join(CRITERIA)}, got {criterion!r}")
        for c in candidates:
            if c in BASELINES:
                continue
            est = make_estimator(c)  # a bad name or option raises now, not after the other fits
            if est.in_sample:
                raise ValueError(f"candidate {c!r} is fitted in sample: its weights have seen the held-out trusted "
                                 "samples it would be scored on, so the selection would favour it; use a "
                                 "cross-fitted estimator ('crossfit', 'factorised', 'labels') or 'bc'/'nbcu'")  # fmt: skip
        self.candidates, self.criterion, self.folds = candidates, criterion, folds
        self._mixes = {c: m for c in candidates if (m := _mixed(c, candidates)) is not None}
        self.steps, self.batch_size, self.hidden_sizes, self.lr = steps, batch_size, tuple(hidden_sizes), lr
        if refit_supplementary is not None and refit_supplementary < 1:
            raise ValueError(f"`refit_supplementary` should be a positive count or None (all), got {refit_supplementary}")
        if not refit and refit_supplementary not in (None, REFIT_SUPPLEMENTARY):
            raise ValueError("`refit_supplementary` bounds the per-fold refits, which refit=False does not make: "
                             "drop it or set refit=True")  # fmt: skip
        self.refit, self.refit_supplementary = refit, refit_supplementary
        if not tie_se >= 0:
            raise ValueError(f"`tie_se` is a number of standard errors, 0 or more, got {tie_se}")
        self.tie_se = float(tie_se)
        self.selected_: str | None = None
        self.scores_: dict[str, dict[str, float]] = {}
        self._inner: dict[str, RatioEstimator] = {}

    def fit(self, ctx: FitContext) -> Tensor:
        if ctx.num_classes is None:
            raise ValueError("estimator='select' scores candidates by a classifier of the held-out trusted samples, so "
                             "it needs discrete targets (target_embedding='onehot'); for continuous targets pick an "
                             "estimator (README, 'Which estimator')")  # fmt: skip
        fold, k = self._folds(ctx)
        fitted: dict[str, Tensor] = {}  # the estimator candidates fitted on everything in this call
        if self.refit:  # scored by the per-fold fits; only the kept candidate is fitted on everything
            per_fold = self._refitted(ctx, fold, k)
            self.scores_ = self._scores(ctx, [per_fold.get(c) or [ctx.postprocess(self._fit_one(ctx, c, fitted))] * k
                                              for c in self.candidates], fold, k)  # fmt: skip
            best = self._best()
            log_w = self._fit_one(ctx, self.candidates[best], fitted)
        else:
            logs = [self._fit_one(ctx, c, fitted) for c in self.candidates]
            self.scores_ = self._scores(ctx, [[ctx.postprocess(lw)] * k for lw in logs], fold, k)
            best = self._best()
            log_w = logs[best]
        self.selected_ = self.candidates[best]
        source = self._mixes.get(self.selected_, (self.selected_,))[0]
        inner = self._inner.get(source)
        others = {f"disc/{c}/{k.removeprefix('disc/')}": v for c in fitted if c != source
                  for k, v in self._inner[c].diagnostics.items()}  # fmt: skip
        self.diagnostics = {**(inner.diagnostics if inner is not None else {}), **others,
                            **{f"disc/select/{c}/{k}": v for c, s in self.scores_.items() for k, v in s.items()},
                            f"disc/selected/{self.selected_}": 1.0}  # fmt: skip
        self._fits += 1
        return log_w.to(ctx.device)

    def _fit_one(self, ctx: FitContext, c: str, fitted: dict[str, Tensor]) -> Tensor:
        """Candidate ``c``'s log-ratio on the whole union, fitted on all of it, once per call: an
        estimator's is kept in ``fitted``, a mixture's made from its source's."""
        is_e = ctx.union.is_expert
        if c == "bc":
            return torch.where(is_e, 0.0, _NONE)
        if c == "nbcu":
            return torch.zeros(len(is_e))
        if c in self._mixes:
            source, share = self._mixes[c]
            return DefensiveMixture.mix(self._fit_one(ctx, source, fitted), share)
        if c not in fitted:
            est = self._inner.get(c) or make_estimator(c)
            self._inner[c] = est
            fitted[c] = est.fit(ctx).detach().float().cpu()
        return fitted[c]

    def _best(self) -> int:
        """The earliest candidate whose score by the criterion is within ``tie_se`` standard errors
        of the lowest (``tie_se=0``: the lowest; ties go to the earlier one)."""
        ranked = [s[self.criterion] for s in self.scores_.values()]
        low = min(range(len(ranked)), key=lambda i: (ranked[i], i))
        for i, c in enumerate(self.candidates[:low]):
            gap = ranked[i] - ranked[low]  # +inf (or NaN) where candidate i trained no classifier
            if gap <= self.tie_se * self.scores_[c][f"{self.criterion}_se"] and gap < float("inf"):
                return i
        return low

    def _folds(self, ctx: FitContext) -> tuple[Tensor, int]:
        """Folds 0..k-1 split the trusted samples; the supplementary ones are in fold k, which no
        member leaves out."""
        k, is_e = trusted_folds(ctx, self.folds), ctx.union.is_expert
        n_e = int(is_e.sum())
        fold = torch.full((len(is_e),), k, dtype=torch.long)
        g = torch.Generator().manual_seed(ctx.seed + 7919 * (self._fits + 31))
        fold[torch.nonzero(is_e).reshape(-1)[torch.randperm(n_e, generator=g)]] = torch.arange(n_e) % k
        return fold, k

    def _refitted(self, ctx: FitContext, fold: Tensor, k: int) -> dict[str, list[Tensor]]:
        """Per estimator candidate, per fold: its post-processed weights on the whole union, fitted
        without the fold's trusted samples (which get weight 0, as do the supplementary samples
        beyond ``refit_supplementary``); a mixture's are made from its source's fits."""
        supp = torch.nonzero(fold == k).reshape(-1)
        cap = self.refit_supplementary
        if cap is not None and len(supp) > cap:
            g = torch.Generator().manual_seed(ctx.seed + 7919 * (self._fits + 53))
            supp = supp[torch.randperm(len(supp), generator=g)[:cap]].sort().values
        keeps = [torch.nonzero((fold != f) & (fold != k)).reshape(-1) for f in range(k)]
        raw: dict[str, list[Tensor]] = {}  # per estimator candidate, per fold: log-ratios on keeps[f], then supp
        for c in self.candidates:
            if c in BASELINES or c in self._mixes:
                continue
            raw[c] = []
            for f in range(k):
                sub = UnionDataset(_Rows(ctx.union, keeps[f]), _Rows(ctx.union, supp))
                sub_ctx = FitContext(sub, input_key=ctx.input_key, target_key=ctx.target_key,
                                     target_embedding=ctx.target_embedding, encode=ctx.encode, device=ctx.device,
                                     seed=ctx.seed + 613 * (f + 1), draw_seed=ctx.draw_seed + 613 * (f + 1),
                                     rank=ctx.rank, world_size=ctx.world_size,
                                     inference_batch_size=ctx.inference_batch_size, table_limit=ctx.table_limit)  # fmt: skip
                raw[c].append(make_estimator(c).fit(sub_ctx).detach().float().cpu())
        out: dict[str, list[Tensor]] = {}
        for c in self.candidates:
            if c in BASELINES:
                continue
            source, share = self._mixes.get(c, (c, None))
            out[c] = []
            for f, log_w in enumerate(raw[source]):
                w = torch.zeros(len(fold))
                w[torch.cat([keeps[f], supp])] = ctx.postprocess(log_w if share is None else DefensiveMixture.mix(log_w, share))
                out[c].append(w)
        return out

    def _scores(self, ctx: FitContext, fold_w: list[list[Tensor]], fold: Tensor, k: int) -> dict[str, dict[str, float]]:
        """Every candidate's mean held-out trusted score, per criterion; ``fold_w``: per candidate,
        the post-processed weights that fold ``f``'s classifier draws by, one per fold (one tensor
        repeated where the candidate was fitted once)."""
        assert ctx.num_classes is not None
        n_c, is_e = ctx.num_classes, ctx.union.is_expert
        n_e = int(is_e.sum())
        # A candidate that leaves no weight outside some fold (every weight under δ, say) trains no
        # classifier there: it scores +inf, and its members draw uniformly so the others train as usual.
        usable = [bool(all(ws[f][(fold != f) & (ws[f] > 0)].numel() for f in range(k))) for ws in fold_w]
        fold_w = [ws if ok else [torch.ones(len(fold))] * k for ws, ok in zip(fold_w, usable)]
        shared = [all(w is ws[0] for w in ws) for ws in fold_w]
        # Every step draws by each distinct tensor once: keep all their sums, not recompute them.
        split = FoldSplit.from_assignment(fold, k + 1, cache_size=len({id(w) for ws in fold_w for w in ws}))
        x0, _ = encoded_batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        members = len(self.candidates) * k
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(ctx.seed + 104729 * (self._fits + 31))
            net = EnsembleMLP(members, x0.shape[-1], self.hidden_sizes, n_c).to(ctx.device)
        opt = torch.optim.Adam(net.parameters(), lr=self.lr)
        member_fold = torch.arange(k)
        for s in range(self.steps):
            gen = ctx.generator(81, self._fits, s)
            idx = torch.cat([split.draw_outside(member_fold, self.batch_size, ws[0], gen) if one else
                             torch.cat([split.draw_outside(member_fold[f:f + 1], self.batch_size, ws[f], gen)
                                        for f in range(k)]) for ws, one in zip(fold_w, shared)])  # fmt: skip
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
        per: dict[str, dict[str, Tensor]] = {}  # per candidate and criterion: each held-out trusted sample's score
        for i, c in enumerate(self.candidates):
            lp = logp[i * k + rows, cols]  # [n_e, C]: each trusted sample read by the member that left it out
            onehot = nn.functional.one_hot(y, n_c).float()
            per[c] = {"logloss": -lp.gather(1, y[:, None]).reshape(-1), "brier": ((lp.exp() - onehot) ** 2).sum(1),
                      "error": (lp.argmax(1) != y).float()}  # fmt: skip
            if not usable[i]:
                per[c] = {m: torch.full_like(v, float("inf")) for m, v in per[c].items()}
        out: dict[str, dict[str, float]] = {c: {m: float(v.mean()) for m, v in per[c].items()} for c in self.candidates}
        for m in CRITERIA:  # the standard error of each candidate's paired difference to the lowest
            low = min(self.candidates, key=lambda c: out[c][m])
            for c in self.candidates:
                d = per[c][m] - per[low][m]
                finite = bool(torch.isfinite(d).all()) and len(d) > 1
                out[c][f"{m}_se"] = float(d.std() / len(d) ** 0.5) if finite else float("inf")
        return out

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "selected": self.selected_, "scores": {c: dict(s) for c, s in self.scores_.items()},
                "inner": {c: e.state_dict() for c, e in self._inner.items()}}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.selected_ = state.get("selected")
        self.scores_ = {c: dict(s) for c, s in state.get("scores", {}).items()}
        self._inner = {}
        for c, inner in state.get("inner", {}).items():
            self._inner[c] = make_estimator(c)
            self._inner[c].load_state_dict(inner)


def _mixed(c: str, candidates: Sequence[str]) -> tuple[str, float] | None:
    """``("X", s)`` for a candidate ``"X@defensive=s"`` whose ``X`` is among ``candidates``, else None."""
    base, *opts = c.split("@")
    share = [o.partition("=")[2] for o in opts if o.startswith("defensive=")]
    source = "@".join([base, *(o for o in opts if not o.startswith("defensive="))])
    if len(share) != 1 or source not in candidates:
        return None
    return source, float(share[0])


class _Rows(_Subset):
    """Some rows of a union as a plain dataset: :class:`_Subset` with the union's ``index`` and
    ``is_expert`` tags dropped, so a smaller union can be built from it."""

    @staticmethod
    def _strip(sample: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in sample.items() if k not in ("index", "is_expert")}

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._strip(dict(super().__getitem__(i)))

    def __getitems__(self, indices: list[int]) -> dict[str, Any]:
        return self._strip(super().__getitems__(indices))
