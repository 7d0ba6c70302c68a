"""Closed-form tabular learners: BC (Eq. 8), NBCU (Eq. 9) and ISW-BC (Eq. 3-6).

All policies are tabular, so each learner maximises a weighted log-likelihood
``sum_{h,s,a} m_h(s, a) log pi_h(a|s)`` whose maximiser is ``pi_h(a|s) = m_h(s,a) / m_h(s)``
on states with ``m_h(s) > 0``. On the other states every policy is optimal and,
as in Eq. (8)-(9), the learner plays uniformly.

Discriminator convention (Eq. 4-6): the expert side is labelled 1 and the union
side 0, so ``c_h(s, a)`` is high on expert-like pairs. The derivation used
throughout is, once::

    logit  x = <phi_h(s, a), theta_h>            (linear discriminator, Eq. 6)
    c      = sigmoid(x)                           (probability "expert")
    ratio  c / (1 - c) = exp(x)                   (estimates d^E_h / d^U_h, Eq. 5)
    weight w_h(s, a) = exp(x), kept where w >= delta (Eq. 3)

With one-hot features (tabular discriminator) the optimum is
``c = d^E / (d^E + d^U)`` and the weight is exactly ``d^E / d^U`` (Proposition 2).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit, log_expit

from recipes.tabular.data import CountData

__all__ = [
    "DEFAULT_L2",
    "action_onehot_features",
    "bc_policy",
    "fit_linear_discriminator",
    "isw_bc_policy",
    "linear_discriminator_logits",
    "linear_discriminator_loss",
    "linear_discriminator_weights",
    "mle_policy",
    "nbcu_policy",
    "tabular_discriminator_weights",
    "weighted_bc_policy",
]

DEFAULT_L2 = 1e-6
"""Ridge strength of the linear discriminator. When expert and union pairs are
linearly separable along some direction (always true for a union-only pair), the
unregularised loss (6) has no minimiser: it only approaches its infimum as the
logit goes to -inf. ``l2 * ||theta||^2 / 2`` makes the minimiser exist and be unique;
at ``1e-6`` it moves bounded coordinates by about 1e-6 and sends separable logits
to about -15 (weights about 1e-6 instead of 0)."""


def mle_policy(weighted_counts: np.ndarray) -> np.ndarray:
    """Maximiser of ``sum m_h(s,a) log pi_h(a|s)``: normalise per state, uniform where ``m_h(s) = 0``.

    Args:
        weighted_counts: ``(H, S, A)`` non-negative ``m_h(s, a)``.

    Raises:
        ValueError: if a weight is negative or not finite.
    """
    m = np.asarray(weighted_counts, dtype=float)
    if not np.all(np.isfinite(m)) or np.any(m < 0):
        raise ValueError("weighted counts should be finite and >= 0")
    total = m.sum(-1, keepdims=True)
    uniform = np.full_like(m, 1.0 / m.shape[-1])
    return np.where(total > 0, m / np.where(total > 0, total, 1.0), uniform)


def bc_policy(data: CountData) -> np.ndarray:
    """BC on the expert data only, Eq. (8): ``n^E_h(s,a) / n^E_h(s)``.

    Example:
        >>> counts = np.array([[[3, 1], [0, 0]]])  # H=1, S=2, A=2
        >>> bc_policy(CountData(counts, np.zeros_like(counts), 4, 0))[0].tolist()
        [[0.75, 0.25], [0.5, 0.5]]
    """
    return mle_policy(data.expert)


def nbcu_policy(data: CountData) -> np.ndarray:
    """NBCU, Eq. (9): BC on the union ``D^U = D^E + D^S``."""
    return mle_policy(data.union)


def weighted_bc_policy(data: CountData, weights: np.ndarray, delta: float = 0.0) -> np.ndarray:
    """Weighted BC of Eq. (3): maximiser of ``sum d^U_h w_h I[w_h >= delta] log pi_h``.

    Args:
        data: the counts; ``d^U_h = n^U_h / |D^U|``.
        weights: ``(H, S, A)`` weights ``w_h(s, a) >= 0``; entries on pairs absent
            from ``D^U`` are ignored.
        delta: selection threshold ``delta >= 0``; pairs with ``w < delta`` are dropped.

    Raises:
        ValueError: if ``delta < 0`` or a weight is negative or not finite.
    """
    if delta < 0:
        raise ValueError(f"`delta` should be >= 0, got {delta}")
    w = np.asarray(weights, dtype=float)
    if w.shape != data.union.shape:
        raise ValueError(f"`weights` should have shape {data.union.shape} (H, S, A), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("`weights` should be finite and >= 0")
    d_union = data.union / max(data.num_total, 1)
    return mle_policy(d_union * w * (w >= delta))


def tabular_discriminator_weights(data: CountData) -> np.ndarray:
    """Weights of the optimal tabular discriminator (Appendix D.1).

    ``c*_h = d^E_h / (d^E_h + d^U_h)`` so ``w_h = c*/(1-c*) = d^E_h / d^U_h`` where
    ``d^U_h > 0`` (``D^E`` is inside ``D^U``, so ``c* < 1`` there); 0 elsewhere, where it
    never enters Eq. (3) because ``d^U_h = 0``.
    """
    d_expert = data.expert / max(data.num_expert, 1)
    d_union = data.union / max(data.num_total, 1)
    return np.divide(d_expert, d_union, out=np.zeros_like(d_expert, dtype=float), where=d_union > 0)


def action_onehot_features(num_states: int, num_actions: int) -> np.ndarray:
    """``phi(s, a) = e_a``: ``d = |A| < |S||A|`` features shared across states.

    This is the "good feature" of Theorem 3 for MDPs whose expert plays the same
    action everywhere (the Standard Imitation and cliff MDPs): a pair seen only in
    ``D^S`` borrows the expert evidence about its action from other states, which a
    tabular discriminator cannot do (Proposition 2).
    """
    return np.broadcast_to(np.eye(num_actions)[None], (num_states, num_actions, num_actions)).copy()


def _design(features: np.ndarray, horizon: int) -> np.ndarray:
    """Broadcast ``(S, A, d)`` or ``(H, S, A, d)`` features to ``(H, S*A, d)``."""
    if features.ndim == 3:
        features = np.broadcast_to(features[None], (horizon, *features.shape))
    if features.ndim != 4 or features.shape[0] != horizon:
        raise ValueError(f"`features` should have shape (S, A, d) or ({horizon}, S, A, d), got {features.shape}")
    return features.reshape(horizon, -1, features.shape[-1])


def linear_discriminator_loss(
    theta: np.ndarray, features: np.ndarray, d_expert: np.ndarray, d_union: np.ndarray, l2: float = 0.0
) -> tuple[float, np.ndarray, np.ndarray]:
    """Loss (6) summed over steps, plus ``l2/2 ||theta||^2``, with gradient and Hessian.

    ``L_h(theta_h) = sum d^E_h g(-x) + sum d^U_h g(x)``, ``x = <phi_h, theta_h>``,
    ``g(x) = log(1 + e^x)``; ``g'(x) = sigmoid(x)`` and ``g'' = sigmoid(x) sigmoid(-x)``.

    Args:
        theta: ``(H, d)`` parameters (or ``(d,)`` with ``H = 1``).
        features: ``(S, A, d)`` or ``(H, S, A, d)``.
        d_expert: ``(H, S, A)`` empirical ``d^E_h``.
        d_union: ``(H, S, A)`` empirical ``d^U_h``.
        l2: ridge strength.

    Returns:
        ``(loss, gradient (H, d), hessian (H, d, d))``; the Hessian is block diagonal
        because steps do not share parameters.
    """
    theta = np.atleast_2d(theta)
    horizon = theta.shape[0]
    phi = _design(features, horizon)
    p_e, p_u = d_expert.reshape(horizon, -1), d_union.reshape(horizon, -1)
    x = np.einsum("hnd,hd->hn", phi, theta)
    loss = -(p_e * log_expit(x)).sum() - (p_u * log_expit(-x)).sum() + 0.5 * l2 * (theta**2).sum()
    grad = np.einsum("hnd,hn->hd", phi, -p_e * expit(-x) + p_u * expit(x)) + l2 * theta
    curv = (p_e + p_u) * expit(x) * expit(-x)
    hess = np.einsum("hnd,hn,hne->hde", phi, curv, phi) + l2 * np.eye(theta.shape[1])[None]
    return float(loss), grad, hess


def fit_linear_discriminator(
    data: CountData, features: np.ndarray, l2: float = DEFAULT_L2, gtol: float = 1e-10
) -> np.ndarray:
    """Solve Eq. (6) for every step to optimality.

    The loss is convex (strictly, with ``l2 > 0``) and smooth, so a trust-region
    Newton method with the exact Hessian reaches ``||grad|| <= gtol`` in a handful
    of steps; steps are independent and are solved jointly as one block-diagonal problem.

    Args:
        data: the counts.
        features: ``(S, A, d)`` or ``(H, S, A, d)`` feature map ``phi_h(s, a)``.
        l2: ridge strength, see :data:`DEFAULT_L2`; must be > 0 unless the data
            are known to be non-separable.
        gtol: gradient-norm tolerance.

    Returns:
        ``(H, d)`` optimal ``theta*``.

    Raises:
        ValueError: if ``l2 < 0``, or if the solver does not reach ``gtol``.
    """
    if l2 < 0:
        raise ValueError(f"`l2` should be >= 0, got {l2}")
    horizon = data.expert.shape[0]
    dim = features.shape[-1]
    d_expert = data.expert / max(data.num_expert, 1)
    d_union = data.union / max(data.num_total, 1)

    def fun(flat: np.ndarray) -> tuple[float, np.ndarray]:
        loss, grad, _ = linear_discriminator_loss(flat.reshape(horizon, dim), features, d_expert, d_union, l2)
        return loss, grad.ravel()

    def hess(flat: np.ndarray) -> np.ndarray:
        _, _, blocks = linear_discriminator_loss(flat.reshape(horizon, dim), features, d_expert, d_union, l2)
        full = np.zeros((horizon * dim, horizon * dim))
        for h in range(horizon):
            full[h * dim : (h + 1) * dim, h * dim : (h + 1) * dim] = blocks[h]
        return full

    result = minimize(fun, np.zeros(horizon * dim), jac=True, hess=hess, method="trust-exact", options={"gtol": gtol})
    grad_norm = float(np.linalg.norm(fun(result.x)[1]))
    if grad_norm > 100 * gtol:
        raise ValueError(f"discriminator did not converge (||grad|| = {grad_norm:.2e}); increase `l2`")
    return result.x.reshape(horizon, dim)


def linear_discriminator_logits(theta: np.ndarray, features: np.ndarray) -> np.ndarray:
    """``<phi_h(s, a), theta_h>``, shape ``(H, S, A)``; high means "expert"."""
    horizon = theta.shape[0]
    phi = features if features.ndim == 4 else np.broadcast_to(features[None], (horizon, *features.shape))
    return np.einsum("hsad,hd->hsa", phi, theta)


def linear_discriminator_weights(theta: np.ndarray, features: np.ndarray) -> np.ndarray:
    """``w_h(s, a) = c/(1-c) = exp(<phi_h(s, a), theta_h>)``, shape ``(H, S, A)``."""
    return np.exp(linear_discriminator_logits(theta, features))


def isw_bc_policy(
    data: CountData, features: np.ndarray, delta: float = 0.0, l2: float = DEFAULT_L2
) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 with a linear-feature discriminator.

    Returns:
        ``(policy, theta*)``.
    """
    theta = fit_linear_discriminator(data, features, l2=l2)
    return weighted_bc_policy(data, linear_discriminator_weights(theta, features), delta), theta
