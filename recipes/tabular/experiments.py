"""Monte Carlo over data sets: imitation gaps of BC, NBCU and ISW-BC, exactly evaluated.

Every data set is drawn from its own generator ``default_rng([seed, i_eta, i_n, r])``,
so each row is a pure function of the configuration. Each learned policy is
evaluated exactly by dynamic programming; only the data are random.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import numpy as np

from recipes.tabular.data import CountData, sample_assumption1, sample_poison
from recipes.tabular.learners import (
    DEFAULT_L2,
    action_onehot_features,
    bc_policy,
    fit_linear_discriminator,
    linear_discriminator_logits,
    mle_policy,
    nbcu_policy,
    tabular_discriminator_weights,
    weighted_bc_policy,
)
from recipes.tabular.mdp import (
    TabularMDP,
    cliff_mdp,
    deterministic_policy,
    evaluate,
    evaluate_batch,
    occupancy,
    standard_imitation_mdp,
    uniform_policy,
)
from recipes.tabular.theory import expert_style_mask

__all__ = [
    "LEARNERS",
    "Setting",
    "bc_shape",
    "bc_shape_cells",
    "mixture_policy",
    "monte_carlo",
    "monte_carlo_cells",
    "make_setting",
]

LEARNERS = ("BC", "NBCU", "ISW-BC d=0", "ISW-BC d>0")
"""Column names: ISW-BC with the linear discriminator at ``delta = 0`` and at the configured ``delta > 0``."""

CellHook = Callable[[str], AbstractContextManager[object]]
"""``cell(label)`` wraps the work of one cell (a progress bar's ``GridProgress.run``)."""


def _no_hook(label: str) -> AbstractContextManager[object]:
    return contextlib.nullcontext()


def monte_carlo_cells(name: str, etas: Sequence[float], num_totals: Sequence[int]) -> list[str]:
    """The labels of :func:`monte_carlo`'s cells, in the order it runs them."""
    return [f"{name} eta={eta:g} N_tot={n}" for eta in etas for n in num_totals]


def bc_shape_cells(sizes: Sequence[tuple[int, int]], num_experts: Sequence[int]) -> list[str]:
    """The labels of :func:`bc_shape`'s cells, in the order it runs them."""
    return [f"BC shape |S|={s} H={h} N_E={n}" for s, h in sizes for n in num_experts]


@dataclass(frozen=True)
class Setting:
    """An environment plus a data-collection rule.

    Attributes:
        name: ``"prop1"`` (Assumption 1 on the Standard Imitation MDP, ``pi^beta = a^2``)
            or ``"poison"`` (Assumption 3 on the cliff MDP).
        mdp: the environment.
        expert: deterministic ``pi^E`` (action ``a^1`` everywhere).
        behaviour: ``pi^beta`` under Assumption 1; for the poison rule, the policy
            that labels a poisoned trajectory (uniform).
        eta_clean: ``eta'`` of Assumption 3 (unused for ``prop1``).
    """

    name: str
    mdp: TabularMDP
    expert: np.ndarray
    behaviour: np.ndarray
    eta_clean: float = 1.0

    def sample(self, eta: float, num_total: int, rng: np.random.Generator) -> CountData:
        """One draw of ``(D^E, D^S)``."""
        if self.name == "poison":
            return sample_poison(self.mdp, self.expert, eta, self.eta_clean, num_total, rng)
        return sample_assumption1(self.mdp, self.expert, self.behaviour, eta, num_total, rng)

    def population_union_policy(self, eta: float) -> np.ndarray:
        """``pi^mix`` of Eq. (10): the policy NBCU converges to as ``N_tot -> inf``."""
        corrupt = (1.0 - eta) * (1.0 - self.eta_clean) if self.name == "poison" else 1.0 - eta
        return mixture_policy(
            self.mdp, [self.expert, self.behaviour], [1.0 - corrupt, corrupt], same_states=self.name == "poison"
        )


def mixture_policy(
    mdp: TabularMDP, policies: Sequence[np.ndarray], probs: Sequence[float], same_states: bool = False
) -> np.ndarray:
    """``pi^mix_h(a|s) = d^mix_h(s, a) / d^mix_h(s)`` with ``d^mix = sum_k p_k d^{pi_k}`` (Eq. 10).

    With ``same_states`` the state distribution is that of ``policies[0]`` and only the
    action labels are mixed, as in Assumption 3 (then ``pi^mix = sum_k p_k pi_k``).
    """
    if same_states:
        d_state = occupancy(mdp, policies[0]).sum(-1, keepdims=True)
        d_mix = sum(p * d_state * pi for p, pi in zip(probs, policies, strict=True))
    else:
        d_mix = sum(p * occupancy(mdp, pi) for p, pi in zip(probs, policies, strict=True))
    return mle_policy(d_mix)


def make_setting(name: str, num_states: int, num_actions: int, horizon: int, eta_clean: float = 0.5) -> Setting:
    """Build ``"prop1"`` or ``"poison"`` (see :class:`Setting`).

    Raises:
        ValueError: for an unknown name.
    """
    if name == "prop1":
        mdp = standard_imitation_mdp(num_states, num_actions, horizon)
        return Setting(name, mdp, deterministic_policy(mdp, 0), deterministic_policy(mdp, 1))
    if name == "poison":
        if not 0.0 <= eta_clean <= 1.0:
            raise ValueError(f"`eta_clean` should be in [0, 1], got {eta_clean}")
        mdp = cliff_mdp(num_states, num_actions, horizon)
        return Setting(name, mdp, deterministic_policy(mdp, 0), uniform_policy(mdp), eta_clean)
    raise ValueError(f"setting should be 'prop1' or 'poison', got {name!r}")


def _learn(
    data: CountData, features: np.ndarray, delta: float, l2: float, positive: np.ndarray
) -> tuple[list[np.ndarray], float, list[bool]]:
    """The four policies on one data set, plus the Proposition 2 and Theorem 3 diagnostics."""
    theta = fit_linear_discriminator(data, features, l2=l2)
    logits = linear_discriminator_logits(theta, features)
    weights = np.exp(logits)
    bc = bc_policy(data)
    policies = [bc, nbcu_policy(data), weighted_bc_policy(data, weights, 0.0), weighted_bc_policy(data, weights, delta)]
    prop2 = float(np.abs(weighted_bc_policy(data, tabular_discriminator_weights(data), 0.0) - bc).max())
    # Delta_h(theta*) > 0 on the pairs present at step h: the learned discriminator ranks
    # every expert-style pair above every other one, which is what Theorem 3 concludes.
    present = data.union > 0
    separated: list[bool] = []
    for h in range(data.union.shape[0]):
        pos, neg = logits[h][present[h] & positive[h]], logits[h][present[h] & ~positive[h]]
        if pos.size and neg.size:
            separated.append(bool(pos.min() > neg.max()))
    return policies, prop2, separated


def monte_carlo(
    setting: Setting,
    etas: Sequence[float],
    num_totals: Sequence[int],
    replicates: int,
    delta: float,
    seed: int = 0,
    l2: float = DEFAULT_L2,
    cell: CellHook = _no_hook,
) -> list[dict[str, Any]]:
    """Mean imitation gap ``V(pi^E) - V(pi)`` per learner over ``replicates`` data sets.

    Each ``(eta, N_tot)`` cell runs inside ``cell(label)``, ``label`` from :func:`monte_carlo_cells`.

    Returns:
        One row per ``(eta, N_tot)`` with, per learner, ``gap/<name>`` and ``se/<name>``
        (standard error), the NBCU population gap ``ref/nbcu_limit = V(pi^E) - V(pi^mix)``,
        the mean ``|D^E|``, ``check/prop2_max_abs`` (largest |pi_tabular-ISW - pi_BC|) and
        ``disc/margin_positive`` (fraction of steps with ``Delta_h(theta*) > 0``).

    Raises:
        ValueError: if ``replicates < 1``, an ``eta`` is outside [0, 1] or an ``N_tot < 1``.
    """
    if replicates < 1:
        raise ValueError(f"`replicates` should be >= 1, got {replicates}")
    mdp = setting.mdp
    features = action_onehot_features(mdp.num_states, mdp.num_actions)
    positive = expert_style_mask(occupancy(mdp, setting.expert), setting.expert)
    v_expert = evaluate(mdp, setting.expert)
    rows: list[dict[str, Any]] = []
    labels = iter(monte_carlo_cells(setting.name, etas, num_totals))
    for i, eta in enumerate(etas):
        limit = v_expert - evaluate(mdp, setting.population_union_policy(eta))
        for j, num_total in enumerate(num_totals):
            with cell(next(labels)):
                batch: list[list[np.ndarray]] = []
                separated: list[bool] = []
                n_expert: list[int] = []
                prop2 = 0.0
                for r in range(replicates):
                    data = setting.sample(eta, num_total, np.random.default_rng([seed, i, j, r]))
                    policies, p2, sep = _learn(data, features, delta, l2, positive)
                    batch.append(policies)
                    prop2 = max(prop2, p2)
                    separated += sep
                    n_expert.append(data.num_expert)
                gaps = v_expert - evaluate_batch(mdp, np.asarray(batch).reshape(-1, *setting.expert.shape))
                gaps = gaps.reshape(replicates, len(LEARNERS))
                row: dict[str, Any] = {
                    "setting": setting.name,
                    "eta": float(eta),
                    "N_tot": int(num_total),
                    "N_E_mean": float(np.mean(n_expert)),
                    "ref/nbcu_limit": float(limit),
                }
                for k, name in enumerate(LEARNERS):
                    row[f"gap/{name}"] = float(gaps[:, k].mean())
                    row[f"se/{name}"] = float(gaps[:, k].std(ddof=1) / np.sqrt(replicates)) if replicates > 1 else 0.0
                row["check/prop2_max_abs"] = prop2
                row["disc/margin_positive"] = float(np.mean(separated)) if separated else float("nan")
                rows.append(row)
    return rows


def bc_shape(
    sizes: Sequence[tuple[int, int]],
    num_experts: Sequence[int],
    num_actions: int,
    replicates: int,
    seed: int = 0,
    cell: CellHook = _no_hook,
) -> list[dict[str, Any]]:
    """BC's gap on the cliff MDP against ``N_E`` for several ``(|S|, H)`` (Theorem 1).

    All trajectories are expert ones (``eta = 1``), so ``|D^E| = N_E`` exactly. Each
    ``(|S|, H, N_E)`` cell runs inside ``cell(label)``, ``label`` from :func:`bc_shape_cells`.

    Returns:
        Rows with ``gap``, ``se``, the bound ``min(H, 4|S|H^2 / (9 N_E))`` of Appendix C.1
        and ``gap_scaled = gap * N_E / (|S| H^2)``, which Theorem 1 says stays bounded.
    """
    rows: list[dict[str, Any]] = []
    labels = iter(bc_shape_cells(sizes, num_experts))
    for i, (num_states, horizon) in enumerate(sizes):
        mdp = cliff_mdp(num_states, num_actions, horizon)
        expert = deterministic_policy(mdp, 0)
        v_expert = evaluate(mdp, expert)
        for j, n in enumerate(num_experts):
            with cell(next(labels)):
                draws = (
                    sample_assumption1(mdp, expert, expert, 1.0, n, np.random.default_rng([seed, 7, i, j, r]))
                    for r in range(replicates)
                )
                policies = [bc_policy(data) for data in draws]
                gaps = v_expert - evaluate_batch(mdp, np.asarray(policies))
                gap = float(gaps.mean())
                rows.append(
                    {
                        "S": num_states,
                        "H": horizon,
                        "N_E": int(n),
                        "gap": gap,
                        "se": float(gaps.std(ddof=1) / np.sqrt(replicates)) if replicates > 1 else 0.0,
                        "bound": float(min(horizon, 4 * num_states * horizon**2 / (9 * n))),
                        "gap_scaled": gap * n / (num_states * horizon**2),
                    }
                )
    return rows
