"""The factorised ratio ``p_E(y|x) / p_U(y|x)`` from cross-fitted classifier heads, for discrete targets."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from lightning_iswbc.estimators.base import FitContext, RatioEstimator, encoded_batch, encoded_xy, trusted_folds
from lightning_iswbc.estimators.crossfit import CrossFitDiscriminator
from lightning_iswbc.estimators.ensemble import FoldEnsemble, check_common, memorisation_gauge
from lightning_iswbc.functional.channel import fit_label_channel, through_channel

__all__ = ["FactorisedClassifierRatio"]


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
    look-alikes of every trusted sample; ``docs/decisions.md``.)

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
            rounds are weighted (weighted refits suit label-independent flips, forward refits
            systematic ones; ``docs/decisions.md``).
        marginal: keyword arguments of that marginal :class:`CrossFitDiscriminator`.
        repeats: repeated cross-fitting: the whole fit (round 0 and every round) is run on this
            many fold splits, each with its own initialisations and draws, and the log-ratio is
            their mean (a geometric mean of the weights: a sample keeps its weight only where
            every split finds its label plausible). Each split costs one fit; the diagnostics are
            the splits' means, :attr:`round_logloss` per round too, :attr:`refined` the first
            split's and :attr:`channel_matrix` the mean of the splits' channels.
    """

    name = "factorised"

    def __init__(self, folds: int = 5, steps: int = 500, refine_steps: int = 1000, rounds: int = 3, batch_size: int = 64,
                 hidden_sizes: Sequence[int] = (256, 256), lr: float = 1e-3, weight_decay: float = 0.0,
                 select_below: float = 0.5, clip: float = 10.0, marginal_power: float = 0.0,
                 calibrate: bool = False, channel: bool = True, refine: str | None = None,
                 marginal: dict[str, Any] | None = None, repeats: int = 1) -> None:  # fmt: skip
        super().__init__()
        refine = refine or ("auto" if channel else "weighted")
        if refine not in ("auto", "forward", "weighted"):
            raise ValueError(f"`refine` should be 'auto', 'forward' or 'weighted', got {refine!r}")
        if refine != "weighted" and not channel:
            raise ValueError(f"`refine={refine!r}` reads the union's labels through the label-noise channel; "
                             "with `channel=False` use `refine='weighted'`")  # fmt: skip
        check_common(folds, steps, batch_size)
        if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
            raise ValueError(f"`repeats` (fold splits averaged) should be an integer >= 1, got {repeats!r}")
        if rounds < 0 or refine_steps < 1:
            raise ValueError(f"`rounds` should be >= 0 and `refine_steps` >= 1, got {rounds} and {refine_steps}")
        if not 0.0 <= marginal_power <= 1.0:
            raise ValueError(f"`marginal_power` should be in [0, 1], got {marginal_power}")
        if rounds == 0 and (refine_steps != 1000 or select_below != 0.5 or clip != 10.0 or refine not in ("auto", "weighted")):
            raise ValueError("`refine_steps`, `select_below`, `clip` and `refine` configure the refinement rounds, and "
                             "rounds=0 runs none: drop them or set rounds >= 1")  # fmt: skip
        self.folds, self.steps, self.refine_steps, self.rounds = folds, steps, refine_steps, rounds
        self.batch_size, self.hidden_sizes, self.lr, self.weight_decay = batch_size, tuple(hidden_sizes), lr, weight_decay
        self.select_below, self.clip, self.marginal_power = select_below, clip, marginal_power
        self.calibrate, self.channel, self.refine, self.repeats = calibrate, channel, refine, repeats
        self.channel_matrix: Tensor | None = None
        self._label_counts: Tensor | None = None  # the union's label counts, read by the channel's first pass
        self.temperatures = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
        self.marginal = marginal
        if marginal_power == 0 and marginal:
            raise ValueError("`marginal` configures the input-ratio discriminator, which only `marginal_power` > 0 fits; "
                             "set marginal_power or drop `marginal`")  # fmt: skip
        self._marginal_ratio = CrossFitDiscriminator(use_target=False, **(marginal or {}))
        self.round_logloss: list[float] = []
        self.refined: list[str] = []  # each refinement round's kind ("weighted" or "forward")

    def _adopt_parts(self, fresh: RatioEstimator) -> None:
        assert isinstance(fresh, FactorisedClassifierRatio)
        fresh._marginal_ratio.load_state_dict(self._marginal_ratio.state_dict())
        self._marginal_ratio = fresh._marginal_ratio

    def _fit_heads(self, ctx: FitContext, ens: FoldEnsemble, weights: Sequence[Tensor], steps: int,
                   log_channel: Tensor | None = None) -> None:  # fmt: skip
        """Cross-entropy steps on draws ∝ ``weights``; with ``log_channel`` (``log T``), the union's
        supplementary samples are scored through the channel (``log Σ_y p_E(y|x) T[y, ỹ]``: the
        forward-corrected loss) and the trusted ones directly."""
        assert ctx.num_classes is not None
        c = ctx.num_classes
        is_e = ctx.union.is_expert
        for _ in range(steps):
            idx = ens.draw(weights, self.batch_size, ens.generator(ens.steps_done))
            x, y = encoded_batch(ctx, idx)
            logits = ens.net(x).reshape(-1, c)
            y = y.reshape(-1).long()
            if log_channel is None:
                ens.step(nn.functional.cross_entropy(logits, y))
                continue
            lp = torch.log_softmax(logits, -1)
            clean = lp.gather(1, y[:, None]).squeeze(1)
            noisy = through_channel(lp, log_channel, y)
            ens.step(-torch.where(is_e[idx.reshape(-1)].to(lp.device), clean, noisy).mean())

    def _log_probs(self, ens: FoldEnsemble, ctx: FitContext) -> Tensor:
        """``[M, n, len(temperatures)]``: every member's ``log p(y|x)`` at every temperature."""
        temps = torch.tensor(self.temperatures, device=ctx.device)
        m, t = ens.net.members, len(temps)

        def lp(b: dict[str, Any]) -> Tensor:
            x, y = encoded_xy(ctx, b)
            out = ens.net(x.unsqueeze(0).expand(m, *x.shape))
            y = y.reshape(-1).long()
            scaled = torch.log_softmax(out.unsqueeze(-2) / temps[:, None], -1)  # [M, B, T, C]
            idx = y.view(1, -1, 1, 1).expand(m, -1, t, 1)
            return scaled.gather(-1, idx).squeeze(-1).reshape(m, -1, t).permute(1, 0, 2).reshape(-1, m * t)

        flat = ctx.over_union(lp, max(1, ctx.inference_batch_size // m), m * t)  # [n, M·T]
        return flat.reshape(-1, m, t).permute(1, 0, 2)

    def _calibrated(self, ens: FoldEnsemble, lp: Tensor, group: int, on: Tensor) -> tuple[Tensor, float]:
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
        splits, diags, channels, losses, refined = [], [], [], [], []
        for r in range(self.repeats):  # one split's seeds: tags from (fit, repeat); repeats=1 keeps the single fit's
            splits.append(self._fit_split(ctx, base=(self._fits * self.repeats + r) * 16))
            diags.append(self.diagnostics)
            channels.append(self.channel_matrix)
            losses.append(self.round_logloss)
            refined.append(self.refined)
        best_logr = torch.stack(splits).mean(0)
        if self.repeats > 1:
            self.diagnostics = {k: sum(d[k] for d in diags) / len(diags) for k in diags[0]}
            self.diagnostics["disc/repeats"] = float(self.repeats)
            self.round_logloss = [sum(x) / len(x) for x in zip(*losses)]
            self.refined = refined[0]
            if self.channel_matrix is not None:
                self.channel_matrix = torch.stack([c for c in channels if c is not None]).mean(0)
        if self.marginal_power > 0:
            best_logr = best_logr + self.marginal_power * self._marginal_ratio.fit(ctx)
            self.diagnostics |= self._marginal_ratio.diagnostics
        self._fits += 1
        return best_logr

    def _fit_split(self, ctx: FitContext, base: int) -> Tensor:
        """One cross-fitted fit (round 0, the refinement rounds, the round kept) on the fold split
        and seeds of tag ``base``; sets :attr:`diagnostics`, :attr:`channel_matrix`,
        :attr:`round_logloss` and :attr:`refined` to this split's."""
        folds = trusted_folds(ctx, self.folds)
        is_e = ctx.union.is_expert
        x0, _ = encoded_batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        groups = 1 if self.channel else 2
        heads = FoldEnsemble(ctx, folds, groups, x0.shape[-1], self.hidden_sizes, ctx.num_classes, self.lr,
                              self.weight_decay, tag=base + 3)  # fmt: skip
        self._fit_heads(ctx, heads, [is_e.float(), torch.ones(len(is_e))][:groups], self.steps)
        if self.channel:
            logr, in_logr, loss, trusted_loss, t_e = self._channel_ratio(ctx, heads, is_e)
            gauge, t_u = memorisation_gauge(in_logr, logr, is_e.to(logr.device)), float("nan")
            lp_u = None
        else:
            lp = self._log_probs(heads, ctx)
            is_e_d = is_e.to(lp.device)
            lp_e, t_e = self._calibrated(heads, lp, 0, is_e_d)
            lp_u, t_u = self._calibrated(heads, lp, 1, torch.ones_like(is_e_d))
            one = self.temperatures.index(1.0)
            gauge = memorisation_gauge(heads.in_fold(lp[..., one], 0) - heads.in_fold(lp[..., one], 1),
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
                refit = FoldEnsemble(ctx, folds, 1, x0.shape[-1], self.hidden_sizes, ctx.num_classes, self.lr,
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
        return best_logr

    def _channel_ratio(self, ctx: FitContext, ens: FoldEnsemble,
                       is_e: Tensor) -> tuple[Tensor, Tensor, float, float, float]:  # fmt: skip
        """Out-of-fold and in-fold ``log p_E(ỹ|x) − log Σ_y p_E(y|x) T[y, ỹ]`` with ``T`` fitted by EM
        on the out-of-fold ``p_E`` (stored in :attr:`channel_matrix`); the union's held-out
        log-loss under the channel model (the round-selection criterion), the held-out trusted
        log-loss, and the temperature used."""
        assert ctx.num_classes is not None
        c, folds = ctx.num_classes, ens.folds
        fold = ens.split.fold.to(ctx.device)

        def logits(b: dict[str, Any]) -> Tensor:
            x, y = encoded_xy(ctx, b)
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


