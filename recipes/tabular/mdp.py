"""Tabular episodic MDPs with non-stationary transitions, and exact evaluation.

Conventions (Section 3 of the paper): steps are indexed ``h = 0 .. H-1`` here
(``1 .. H`` in the paper). Arrays are laid out time-major:

* ``transitions[h, s, a, s']`` is ``P_h(s' | s, a)``;
* ``rewards[h, s, a]`` is ``r_h(s, a)`` in ``[0, 1]``;
* ``initial[s]`` is ``rho(s)``;
* a policy is ``policy[h, s, a] = pi_h(a | s)``, each row on the simplex.

Everything is computed exactly by dynamic programming; :func:`sample_trajectories`
exists for data collection and for checking the dynamic programme by Monte Carlo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "TabularMDP",
    "cliff_mdp",
    "deterministic_policy",
    "evaluate",
    "evaluate_batch",
    "occupancy",
    "random_mdp",
    "sample_trajectories",
    "standard_imitation_mdp",
    "uniform_policy",
]

_ATOL = 1e-9


@dataclass(frozen=True)
class TabularMDP:
    """An episodic MDP ``(S, A, P, r, H, rho)`` with time-dependent ``P_h`` and ``r_h``.

    Args:
        transitions: ``(H, S, A, S)`` array, ``transitions[h, s, a]`` a distribution
            over next states.
        rewards: ``(H, S, A)`` array with entries in ``[0, 1]``.
        initial: ``(S,)`` initial state distribution ``rho``.

    Raises:
        ValueError: if shapes disagree or a distribution does not sum to one.

    Example:
        >>> mdp = standard_imitation_mdp(num_states=3, num_actions=2, horizon=4)
        >>> mdp.horizon, mdp.num_states, mdp.num_actions
        (4, 3, 2)
    """

    transitions: np.ndarray
    rewards: np.ndarray
    initial: np.ndarray

    def __post_init__(self) -> None:
        p, r, rho = self.transitions, self.rewards, self.initial
        if p.ndim != 4 or p.shape[1] != p.shape[3]:
            raise ValueError(f"`transitions` should have shape (H, S, A, S), got {p.shape}")
        if r.shape != p.shape[:3]:
            raise ValueError(f"`rewards` should have shape {p.shape[:3]} (H, S, A), got {r.shape}")
        if rho.shape != (p.shape[1],):
            raise ValueError(f"`initial` should have shape ({p.shape[1]},), got {rho.shape}")
        if np.any(p < 0) or not np.allclose(p.sum(-1), 1.0, atol=_ATOL):
            raise ValueError("every `transitions[h, s, a]` should be a distribution (>= 0, sums to 1)")
        if np.any(rho < 0) or not np.isclose(rho.sum(), 1.0, atol=_ATOL):
            raise ValueError("`initial` should be a distribution (>= 0, sums to 1)")
        if np.any(r < 0) or np.any(r > 1):
            raise ValueError("`rewards` should lie in [0, 1] (Section 3 of the paper)")

    @property
    def horizon(self) -> int:
        """Number of steps ``H``."""
        return int(self.transitions.shape[0])

    @property
    def num_states(self) -> int:
        """Number of states ``|S|``."""
        return int(self.transitions.shape[1])

    @property
    def num_actions(self) -> int:
        """Number of actions ``|A|``."""
        return int(self.transitions.shape[2])

    def check_policy(self, policy: np.ndarray) -> None:
        """Raise ``ValueError`` unless ``policy`` is an ``(H, S, A)`` stochastic policy."""
        shape = (self.horizon, self.num_states, self.num_actions)
        if policy.shape != shape:
            raise ValueError(f"`policy` should have shape {shape} (H, S, A), got {policy.shape}")
        if np.any(policy < -_ATOL) or not np.allclose(policy.sum(-1), 1.0, atol=1e-6):
            raise ValueError("every `policy[h, s]` should be a distribution over actions")


def uniform_policy(mdp: TabularMDP) -> np.ndarray:
    """The policy that picks every action with probability ``1/|A|``."""
    return np.full((mdp.horizon, mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions)


def deterministic_policy(mdp: TabularMDP, actions: np.ndarray | int) -> np.ndarray:
    """One-hot policy from an action table.

    Args:
        mdp: the MDP (for the shape).
        actions: an action index, or an ``(H, S)`` / ``(S,)`` integer table.

    Returns:
        ``(H, S, A)`` policy with ``pi_h(actions[h, s] | s) = 1``.
    """
    table = np.broadcast_to(np.asarray(actions), (mdp.horizon, mdp.num_states))
    if np.any(table < 0) or np.any(table >= mdp.num_actions):
        raise ValueError(f"actions should lie in [0, {mdp.num_actions}), got {np.unique(table)}")
    return np.eye(mdp.num_actions)[table]


def evaluate(mdp: TabularMDP, policy: np.ndarray) -> float:
    """Exact value ``V(pi)`` by backward dynamic programming (Bellman evaluation).

    ``Q_h = r_h + P_h V_{h+1}`` and ``V_h(s) = sum_a pi_h(a|s) Q_h(s, a)``, ``V_{H} = 0``.

    Example:
        >>> mdp = standard_imitation_mdp(num_states=3, num_actions=2, horizon=5)
        >>> evaluate(mdp, deterministic_policy(mdp, 0)), evaluate(mdp, uniform_policy(mdp))
        (5.0, 2.5)
    """
    mdp.check_policy(policy)
    return float(evaluate_batch(mdp, policy[None])[0])


def evaluate_batch(mdp: TabularMDP, policies: np.ndarray) -> np.ndarray:
    """:func:`evaluate` for a ``(B, H, S, A)`` stack of policies, giving ``(B,)`` values."""
    shape = (mdp.horizon, mdp.num_states, mdp.num_actions)
    if policies.ndim != 4 or policies.shape[1:] != shape:
        raise ValueError(f"`policies` should have shape (B, {', '.join(map(str, shape))}), got {policies.shape}")
    if np.any(policies < -_ATOL) or not np.allclose(policies.sum(-1), 1.0, atol=1e-6):
        raise ValueError("every `policies[b, h, s]` should be a distribution over actions")
    value = np.zeros((policies.shape[0], mdp.num_states))
    for h in reversed(range(mdp.horizon)):
        q = mdp.rewards[h][None] + np.einsum("sat,bt->bsa", mdp.transitions[h], value)
        value = np.einsum("bsa,bsa->bs", policies[:, h], q)
    return value @ mdp.initial


def occupancy(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """State-action distributions ``d_h^pi(s, a) = P(s_h = s, a_h = a | pi)``, shape ``(H, S, A)``.

    Forward recursion ``d_h(s, a) = d_h(s) pi_h(a|s)``, ``d_{h+1}(s') = sum d_h(s,a) P_h(s'|s,a)``;
    ``V(pi) = sum_h <d_h, r_h>`` is the dual form used in the proof of Theorem 2.
    """
    mdp.check_policy(policy)
    out = np.zeros_like(policy)
    state = mdp.initial.copy()
    for h in range(mdp.horizon):
        out[h] = state[:, None] * policy[h]
        state = np.einsum("sa,sat->t", out[h], mdp.transitions[h])
    return out


def _categorical(rng: np.random.Generator, probs: np.ndarray) -> np.ndarray:
    """Draw one index per row of ``probs`` (rows on the simplex) by inverse CDF."""
    cdf = np.cumsum(probs, axis=-1)
    u = rng.random(probs.shape[:-1]) * cdf[..., -1]
    return np.minimum((u[..., None] >= cdf).sum(-1), probs.shape[-1] - 1)


def sample_trajectories(
    mdp: TabularMDP, policy: np.ndarray, num: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll out ``num`` trajectories of ``policy``.

    Returns:
        ``(states, actions, returns)``: integer ``(num, H)`` arrays and the ``(num,)``
        undiscounted returns ``sum_h r_h(s_h, a_h)``.
    """
    mdp.check_policy(policy)
    states = np.zeros((num, mdp.horizon), dtype=np.int64)
    actions = np.zeros((num, mdp.horizon), dtype=np.int64)
    returns = np.zeros(num)
    s = _categorical(rng, np.broadcast_to(mdp.initial, (num, mdp.num_states)))
    for h in range(mdp.horizon):
        a = _categorical(rng, policy[h, s])
        states[:, h], actions[:, h] = s, a
        returns += mdp.rewards[h, s, a]
        s = _categorical(rng, mdp.transitions[h, s, a])
    return states, actions, returns


def standard_imitation_mdp(num_states: int, num_actions: int, horizon: int) -> TabularMDP:
    """The Standard Imitation MDP of [60] used to prove Proposition 1 (Appendix C.3).

    Every state is absorbing (``P_h(s|s,a) = 1``), action ``0`` (the paper's ``a^1``)
    earns reward 1 and every other action 0, and ``rho`` is uniform. With ``pi^E = a^1``
    and ``pi^beta = a^2`` one has ``V(pi^E) = H`` and ``V(pi^beta) = 0``.
    """
    _check_sizes(num_states, num_actions, horizon)
    eye = np.eye(num_states)
    transitions = np.broadcast_to(eye[None, :, None, :], (horizon, num_states, num_actions, num_states))
    rewards = np.zeros((horizon, num_states, num_actions))
    rewards[:, :, 0] = 1.0
    return TabularMDP(transitions.copy(), rewards, np.full(num_states, 1.0 / num_states))


def cliff_mdp(num_states: int, num_actions: int, horizon: int) -> TabularMDP:
    """A compounding-errors instance: one wrong action loses the rest of the episode.

    States ``0 .. S-2`` are good, state ``S-1`` is an absorbing bad state with reward 0.
    In a good state action ``0`` earns 1 and moves to a good state drawn uniformly;
    any other action earns 0 and moves to the bad state. So a mistake at step ``h``
    costs ``H - h``, which is where the ``H^2`` of Theorem 1 comes from. ``rho`` is
    uniform over the good states.
    """
    _check_sizes(num_states, num_actions, horizon)
    if num_states < 2:
        raise ValueError(f"`num_states` should be >= 2 (good states plus a bad one), got {num_states}")
    good, bad = num_states - 1, num_states - 1
    transitions = np.zeros((horizon, num_states, num_actions, num_states))
    transitions[:, :good, 0, :good] = 1.0 / good
    transitions[:, :good, 1:, bad] = 1.0
    transitions[:, bad, :, bad] = 1.0
    rewards = np.zeros((horizon, num_states, num_actions))
    rewards[:, :good, 0] = 1.0
    initial = np.zeros(num_states)
    initial[:good] = 1.0 / good
    return TabularMDP(transitions, rewards, initial)


def random_mdp(num_states: int, num_actions: int, horizon: int, rng: np.random.Generator) -> TabularMDP:
    """An MDP with Dirichlet(1) transitions and initial state, uniform rewards in [0, 1]."""
    _check_sizes(num_states, num_actions, horizon)
    transitions = rng.dirichlet(np.ones(num_states), size=(horizon, num_states, num_actions))
    rewards = rng.random((horizon, num_states, num_actions))
    return TabularMDP(transitions, rewards, rng.dirichlet(np.ones(num_states)))


def _check_sizes(num_states: int, num_actions: int, horizon: int) -> None:
    for name, value in (("num_states", num_states), ("num_actions", num_actions), ("horizon", horizon)):
        if value < 1:
            raise ValueError(f"`{name}` should be >= 1, got {value}")
    if num_actions < 2:
        raise ValueError(f"`num_actions` should be >= 2 (a good and a bad action), got {num_actions}")
