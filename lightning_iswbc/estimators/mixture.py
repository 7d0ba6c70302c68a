"""The action-noise mixture: the union's action at a state is the trusted policy's, or noise."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from lightning_iswbc.estimators.base import FitContext, RatioEstimator, encoded_batch, encoded_xy, trusted_folds
from lightning_iswbc.estimators.ensemble import FoldEnsemble, check_common, memorisation_gauge

__all__ = ["MixtureActionRatio"]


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
            the model's own noise, no corruption flag (the union's held-out likelihood cannot
            choose it; ``docs/decisions.md``).
        max_leak: the share of uniform actions ``outlier="auto"`` lets pass as clean beyond the
            plain heads' (read only with ``outlier="auto"``).
        refit_floor: in the EM rounds every union sample is drawn for ``π_E`` with at least this
            ``P(clean)``, and the gate's noise target is at most ``1 − refit_floor``, so clean
            samples at states the trusted set does not cover (an episode's first steps) can be
            learnt and come back; 0: plain EM. In every round a floor also lets some noise back in,
            in the first round only (``floor_rounds=1``) much less (``docs/decisions.md``).
        floor_rounds: the floor applies to the first this many EM rounds only (0: to all; read
            only with ``refit_floor`` > 0).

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
        check_common(folds, steps, batch_size)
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
        if outlier != "auto" and max_leak != 0.01:
            raise ValueError(f"`max_leak` is read only by outlier='auto', got outlier={outlier!r}: "
                             "drop max_leak or set outlier='auto'")
        if refit_floor == 0 and floor_rounds != 0:
            raise ValueError("`floor_rounds` limits the EM floor, which is off (refit_floor=0): "
                             "set refit_floor > 0 or drop floor_rounds")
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

    def _fit_heads(self, ctx: FitContext, ens: FoldEnsemble, clean: Tensor, steps: int, noisy: Tensor | None) -> None:
        """``steps`` of the Gaussian NLL on draws ∝ ``clean`` and, given ``noisy`` (a ``P(noise)`` per
        union sample), the gate's cross-entropy against it on uniform draws."""
        bce = nn.functional.binary_cross_entropy_with_logits
        ones = torch.ones(len(clean))
        for _ in range(steps):
            g = ens.generator(ens.steps_done)
            x, a = encoded_batch(ctx, ens.draw([clean], self.batch_size, g))
            if noisy is None:
                loss = -self._gaussian(ens.net(x), a.float()).mean()
            else:  # the gate's uniform draws go through the same forward pass
                idx = ens.draw([ones], self.batch_size, g)
                xu, _ = encoded_batch(ctx, idx)
                out = ens.net(torch.cat([x, xu], 1))
                b = x.shape[1]
                loss = -self._gaussian(out[:, :b], a.float()).mean() + bce(out[:, b:, -1], noisy[idx].to(xu.device))
            ens.step(loss)

    def _pass(self, ctx: FitContext, ens: FoldEnsemble, width: int, d: int) -> tuple[Tensor, Tensor, Tensor]:
        """Out-of-fold and in-fold network outputs ``[n, width]`` and the actions ``[n, d]`` of every union sample."""
        fold, k = ens.split.fold.to(ctx.device), ens.folds

        def chunk(b: dict[str, Any]) -> Tensor:
            x, a = encoded_xy(ctx, b)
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
        folds = trusted_folds(ctx, self.folds)
        is_e = ctx.union.is_expert
        x0, a0 = encoded_batch(ctx, torch.zeros(1, 1, dtype=torch.long))
        d = a0.reshape(1, -1).shape[-1]
        width = 2 * d + (1 if self.gate else 0)
        base = self._fits * 16
        ens = FoldEnsemble(ctx, folds, 1, x0.shape[-1], self.hidden_sizes, width, self.lr, self.weight_decay,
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
            refit = FoldEnsemble(ctx, folds, 1, x0.shape[-1], self.hidden_sizes, width, self.lr, self.weight_decay,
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
            "disc/memorisation": memorisation_gauge(in_lclean, lclean, is_e_d),
        }
        self._fits += 1
        return (lclean + shift).clamp(min=-30.0)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "noise_fraction": self.noise_fraction, "round_loglik": list(self.round_loglik)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.noise_fraction = float(state.get("noise_fraction", float("nan")))
        self.round_loglik = list(state.get("round_loglik", []))


