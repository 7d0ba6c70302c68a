"""Expert and supplementary data sets under Assumption 1 and Assumption 3.

Tabular learners only see counts, so a data set is stored as per-step visit
counts ``n_h(s, a)`` of the expert data ``D^E`` and of the union ``D^U = D^E + D^S``.
The empirical distributions of the paper are ``d^E_h = n^E_h / |D^E|`` and
``d^U_h = n^U_h / |D^U|`` (each normalised by its own number of trajectories,
as in Example 1 and the proof of Lemma 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recipes.tabular.mdp import TabularMDP, sample_trajectories

__all__ = ["CountData", "counts_from_trajectories", "sample_assumption1", "sample_poison"]


@dataclass(frozen=True)
class CountData:
    """Visit counts of one draw of ``(D^E, D^S)``.

    Attributes:
        expert: ``(H, S, A)`` counts ``n^E_h(s, a)`` of the expert trajectories.
        supplementary: ``(H, S, A)`` counts ``n^S_h(s, a)`` of the supplementary ones.
        num_expert: ``|D^E|``, a Binomial(N_tot, eta) draw under Assumption 1.
        num_supplementary: ``|D^S| = N_tot - |D^E|``.
    """

    expert: np.ndarray
    supplementary: np.ndarray
    num_expert: int
    num_supplementary: int

    @property
    def union(self) -> np.ndarray:
        """Counts ``n^U_h(s, a)`` of the union data set."""
        return self.expert + self.supplementary

    @property
    def num_total(self) -> int:
        """``N_tot = |D^U|``."""
        return self.num_expert + self.num_supplementary


def counts_from_trajectories(states: np.ndarray, actions: np.ndarray, num_states: int, num_actions: int) -> np.ndarray:
    """``(H, S, A)`` visit counts of ``(N, H)`` integer state and action arrays."""
    horizon = states.shape[1]
    flat = (np.arange(horizon)[None] * num_states + states) * num_actions + actions
    counts = np.bincount(flat.ravel(), minlength=horizon * num_states * num_actions)
    return counts.reshape(horizon, num_states, num_actions)


def _check_draw(eta: float, num_total: int) -> None:
    if not 0.0 <= eta <= 1.0:
        raise ValueError(f"`eta` (expert fraction) should be in [0, 1], got {eta}")
    if int(num_total) != num_total or num_total < 1:
        raise ValueError(f"`num_total` (N_tot) should be an integer >= 1, got {num_total}")


def sample_assumption1(
    mdp: TabularMDP,
    expert: np.ndarray,
    behaviour: np.ndarray,
    eta: float,
    num_total: int,
    rng: np.random.Generator,
) -> CountData:
    """Draw data under Assumption 1.

    Each of ``N_tot`` independent trials rolls out ``pi^E`` with probability ``eta``
    (the trajectory goes to ``D^E``) and ``pi^beta`` otherwise (it goes to ``D^S``).

    Args:
        mdp: the environment.
        expert: ``(H, S, A)`` expert policy ``pi^E``.
        behaviour: ``(H, S, A)`` behaviour policy ``pi^beta``.
        eta: probability of an expert trial, in ``[0, 1]``.
        num_total: ``N_tot >= 1``.
        rng: the random generator; the draw is a pure function of its state.

    Raises:
        ValueError: if ``eta`` is outside ``[0, 1]`` or ``num_total < 1``.

    Example:
        >>> from recipes.tabular.mdp import standard_imitation_mdp, deterministic_policy
        >>> mdp = standard_imitation_mdp(4, 2, 3)
        >>> data = sample_assumption1(mdp, deterministic_policy(mdp, 0), deterministic_policy(mdp, 1),
        ...                           0.5, 10, np.random.default_rng(0))
        >>> data.num_total, int(data.union.sum())
        (10, 30)
    """
    _check_draw(eta, num_total)
    num_expert = int(rng.binomial(num_total, eta))
    s_e, a_e, _ = sample_trajectories(mdp, expert, num_expert, rng)
    s_b, a_b, _ = sample_trajectories(mdp, behaviour, num_total - num_expert, rng)
    size = (mdp.num_states, mdp.num_actions)
    return CountData(
        counts_from_trajectories(s_e, a_e, *size),
        counts_from_trajectories(s_b, a_b, *size),
        num_expert,
        num_total - num_expert,
    )


def sample_poison(
    mdp: TabularMDP,
    expert: np.ndarray,
    eta: float,
    eta_clean: float,
    num_total: int,
    rng: np.random.Generator,
) -> CountData:
    """Draw data under Assumption 3 (poison setting, Appendix E.2).

    Every trial rolls out ``pi^E``. With probability ``eta`` the trajectory goes to
    ``D^E``; otherwise it goes to ``D^S`` and, with probability ``1 - eta_clean``
    (``1 - eta'`` in the paper), all its action labels are replaced by uniform random
    actions. States are kept: the proof of Theorem 5 uses ``d^U_h(s) = d^E_h(s)``, so the
    corruption is of the recorded labels, not of the dynamics.

    Raises:
        ValueError: if ``eta`` or ``eta_clean`` is outside ``[0, 1]`` or ``num_total < 1``.
    """
    _check_draw(eta, num_total)
    if not 0.0 <= eta_clean <= 1.0:
        raise ValueError(f"`eta_clean` (eta', clean fraction of D^S) should be in [0, 1], got {eta_clean}")
    states, actions, _ = sample_trajectories(mdp, expert, num_total, rng)
    is_expert = rng.random(num_total) < eta
    poisoned = ~is_expert & (rng.random(num_total) >= eta_clean)
    noise = rng.integers(0, mdp.num_actions, size=actions.shape)
    actions = np.where(poisoned[:, None], noise, actions)
    size = (mdp.num_states, mdp.num_actions)
    return CountData(
        counts_from_trajectories(states[is_expert], actions[is_expert], *size),
        counts_from_trajectories(states[~is_expert], actions[~is_expert], *size),
        int(is_expert.sum()),
        int((~is_expert).sum()),
    )
