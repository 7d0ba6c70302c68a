"""Theorem 3 quantities (margin, L_h, tau_h) and Example 1 of Appendix D.5.

Notation of Section 5.2: positives are the expert-style pairs ``D^E_h + D^{S,1}_h``
(expert state, expert action), negatives are ``D^{S,2}_h``. For a parameter ``theta``

* margin ``Delta_h(theta) = min_pos <theta, phi> - max_neg <theta, phi>``;
* ``theta_bar`` is the unit vector with the largest margin (Assumption 2);
* ``L_h = ||phi(s^1,a^1) - phi(s^2,a^2)||`` at the arg-min positive / arg-max negative
  of ``theta*`` (Lemma 1, as used in the proof of Theorem 3);
* ``tau_h`` is the smallest Hessian eigenvalue of ``L_h`` on the segment
  ``[theta*, theta_bar]`` (proof of Lemma 2);
* Theorem 3 asks ``sqrt(2 (L_h(theta_bar) - L_h(theta*)) / tau_h) < Delta_h(theta_bar) / L_h``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from recipes.tabular.data import CountData
from recipes.tabular.learners import fit_linear_discriminator, linear_discriminator_loss

__all__ = [
    "EXAMPLE1_PAPER",
    "Theorem3Check",
    "example1",
    "example1_data",
    "example1_rows",
    "expert_style_mask",
    "margin",
    "max_margin_direction",
    "theorem3_check",
]

EXAMPLE1_PAPER: dict[str, float] = {
    "theta_star_1": -0.310,
    "theta_star_2": 0.993,
    "loss_theta_star": 1.287,
    "loss_theta_bar": 1.309,
    "theta_bar_1": -np.sqrt(2) / 2,
    "theta_bar_2": np.sqrt(2) / 2,
    "margin_theta_bar": np.sqrt(2) / 2,
    "lipschitz_L": np.sqrt(2) / 2,
    "tau": 0.163,
    "lhs_sqrt_2gap_over_tau": 0.520,
    "rhs_margin_over_L": 1.0,
}
"""The numbers printed in Appendix D.5 (three decimals there; exact where the paper gives a closed form)."""


def margin(theta: np.ndarray, positives: np.ndarray, negatives: np.ndarray) -> float:
    """``Delta(theta) = min_pos <theta, phi> - max_neg <theta, phi>`` for ``(n, d)`` feature rows."""
    return float((positives @ theta).min() - (negatives @ theta).max())


def max_margin_direction(positives: np.ndarray, negatives: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit ``theta_bar`` maximising :func:`margin`, and that margin.

    Maximising ``min_pos - max_neg`` over unit vectors is the hard-margin SVM with a
    free offset ``b``: minimise ``||u||^2 / 2`` subject to ``<u, p> - b >= 1`` and
    ``<u, q> - b <= -1``; then ``theta_bar = u / ||u||`` and ``Delta = 2 / ||u||``.

    Raises:
        ValueError: if the two sets are not linearly separable (Assumption 2 fails).
    """
    dim = positives.shape[1]
    rows = np.vstack(
        [np.hstack([positives, -np.ones((len(positives), 1))]), np.hstack([-negatives, np.ones((len(negatives), 1))])]
    )
    constraint = {"type": "ineq", "fun": lambda z: rows @ z - 1.0, "jac": lambda z: rows}
    start = np.zeros(dim + 1)
    start[:dim] = positives.mean(0) - negatives.mean(0)
    result = minimize(
        lambda z: 0.5 * z[:dim] @ z[:dim],
        start,
        jac=lambda z: np.r_[z[:dim], 0.0],
        constraints=[constraint],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    if not result.success or np.any(rows @ result.x < 1.0 - 1e-6):
        raise ValueError("positives and negatives are not linearly separable: Assumption 2 does not hold")
    u = result.x[:dim]
    norm = float(np.linalg.norm(u))
    return u / norm, 2.0 / norm


def expert_style_mask(expert_occupancy: np.ndarray, expert_policy: np.ndarray) -> np.ndarray:
    """``(H, S, A)`` mask of expert-style pairs: ``d^E_h(s) > 0`` and ``a = pi^E_h(s)`` (Assumption 2)."""
    state_visited = expert_occupancy.sum(-1, keepdims=True) > 0
    return state_visited & (expert_policy > 0.5)


@dataclass(frozen=True)
class Theorem3Check:
    """Every quantity of Theorem 3 at one step ``h``."""

    theta_star: np.ndarray
    theta_bar: np.ndarray
    loss_theta_star: float
    loss_theta_bar: float
    margin_theta_bar: float
    margin_theta_star: float
    lipschitz_L: float
    tau: float
    distance: float

    @property
    def lhs(self) -> float:
        """``sqrt(2 (L(theta_bar) - L(theta*)) / tau)``, Lemma 2's bound on ``||theta_bar - theta*||``."""
        return float(np.sqrt(2.0 * (self.loss_theta_bar - self.loss_theta_star) / self.tau))

    @property
    def rhs(self) -> float:
        """``Delta(theta_bar) / L_h``."""
        return self.margin_theta_bar / self.lipschitz_L

    @property
    def holds(self) -> bool:
        """Whether the feature condition of Theorem 3 holds (then ``Delta(theta*) > 0``)."""
        return self.lhs < self.rhs


def theorem3_check(
    data: CountData,
    features: np.ndarray,
    positive_mask: np.ndarray,
    step: int = 0,
    l2: float = 0.0,
    grid: int = 2001,
) -> Theorem3Check:
    """Compute Theorem 3's quantities at ``step`` for the pairs present in ``D^U``.

    Args:
        data: the counts (``H`` steps).
        features: ``(S, A, d)`` feature map.
        positive_mask: ``(H, S, A)`` expert-style mask (see :func:`expert_style_mask`).
        step: which ``h``.
        l2: ridge strength for ``theta*`` (0 reproduces the paper's unregularised loss).
        grid: points on ``[theta*, theta_bar]`` where the Hessian is checked; the
            endpoints are always included (the paper's argument puts the minimum there).
    """
    present = data.union[step] > 0
    phi = features.reshape(-1, features.shape[-1])
    pos = phi[(present & positive_mask[step]).ravel()]
    neg = phi[(present & ~positive_mask[step]).ravel()]
    theta_star = fit_linear_discriminator(data, features, l2=l2)[step]
    theta_bar, margin_bar = max_margin_direction(pos, neg)
    d_e = (data.expert / max(data.num_expert, 1))[step][None]
    d_u = (data.union / max(data.num_total, 1))[step][None]

    def loss(theta: np.ndarray) -> float:
        return linear_discriminator_loss(theta[None], features, d_e, d_u, l2)[0]

    lipschitz = float(np.linalg.norm(pos[np.argmin(pos @ theta_star)] - neg[np.argmax(neg @ theta_star)]))
    ts = np.linspace(0.0, 1.0, grid)
    tau = min(
        np.linalg.eigvalsh(
            linear_discriminator_loss((theta_star + t * (theta_bar - theta_star))[None], features, d_e, d_u, l2)[2][0]
        )[0]
        for t in ts
    )
    return Theorem3Check(
        theta_star,
        theta_bar,
        loss(theta_star),
        loss(theta_bar),
        margin_bar,
        margin(theta_star, pos, neg),
        lipschitz,
        float(tau),
        float(np.linalg.norm(theta_bar - theta_star)),
    )


def example1_data() -> tuple[CountData, np.ndarray, np.ndarray]:
    """Example 1 as counts: four pairs ``(s^(i), a^(i))``, one state each, one action.

    ``D^E = {1, 4}``, ``D^S = {2, 3}``, ``D^{S,1} = {2}``, ``D^{S,2} = {3}``; features
    ``(0, 1)``, ``(-1/2, 0)``, ``(0, -1/2)``, ``(-1, 0)``. So ``d^E = 1/2`` on pairs 1 and 4
    and ``d^U = 1/4`` on all four, as in the paper's expression of ``L_h``.

    Returns:
        ``(data, features (4, 1, 2), positive_mask (1, 4, 1))``.
    """
    expert = np.array([1, 0, 0, 1]).reshape(1, 4, 1)
    supplementary = np.array([0, 1, 1, 0]).reshape(1, 4, 1)
    features = np.array([[0.0, 1.0], [-0.5, 0.0], [0.0, -0.5], [-1.0, 0.0]]).reshape(4, 1, 2)
    positive = np.array([True, True, False, True]).reshape(1, 4, 1)
    return CountData(expert, supplementary, 2, 2), features, positive


def example1() -> Theorem3Check:
    """Example 1 computed: the unregularised loss has a finite minimiser here, so ``l2 = 0``.

    Example:
        >>> check = example1()
        >>> round(check.lhs, 3), round(check.rhs, 3), check.holds
        (0.522, 1.0, True)
    """
    data, features, positive = example1_data()
    return theorem3_check(data, features, positive, step=0, l2=0.0)


def example1_rows(check: Theorem3Check) -> list[tuple[str, float, float]]:
    """``(quantity, computed, paper)`` rows for printing Example 1 beside Appendix D.5."""
    computed = {
        "theta_star_1": check.theta_star[0],
        "theta_star_2": check.theta_star[1],
        "loss_theta_star": check.loss_theta_star,
        "loss_theta_bar": check.loss_theta_bar,
        "theta_bar_1": check.theta_bar[0],
        "theta_bar_2": check.theta_bar[1],
        "margin_theta_bar": check.margin_theta_bar,
        "lipschitz_L": check.lipschitz_L,
        "tau": check.tau,
        "lhs_sqrt_2gap_over_tau": check.lhs,
        "rhs_margin_over_L": check.rhs,
    }
    return [(name, float(computed[name]), float(value)) for name, value in EXAMPLE1_PAPER.items()]
