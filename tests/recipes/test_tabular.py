"""Tests of the tabular theory check (recipes/tabular): closed forms, DP, paper numbers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from recipe_checks import assert_round_trip
from scipy.optimize import minimize
from scipy.special import log_softmax

from recipes.tabular.data import CountData, counts_from_trajectories, sample_assumption1, sample_poison
from recipes.tabular.experiments import make_setting, mixture_policy, monte_carlo
from recipes.tabular.learners import (
    action_onehot_features,
    bc_policy,
    fit_linear_discriminator,
    linear_discriminator_loss,
    linear_discriminator_weights,
    nbcu_policy,
    tabular_discriminator_weights,
    weighted_bc_policy,
)
from recipes.tabular.mdp import (
    TabularMDP,
    deterministic_policy,
    evaluate,
    occupancy,
    random_mdp,
    sample_trajectories,
    standard_imitation_mdp,
)
from recipes.tabular.theory import EXAMPLE1_PAPER, example1, max_margin_direction

ROOT = Path(__file__).resolve().parents[2]


def _random_policy(rng: np.random.Generator, horizon: int, states: int, actions: int) -> np.ndarray:
    return rng.dirichlet(np.ones(actions), size=(horizon, states))


def _random_data(seed: int, horizon: int = 3, states: int = 4, actions: int = 3, num_total: int = 12) -> CountData:
    rng = np.random.default_rng(seed)
    mdp = random_mdp(states, actions, horizon, rng)
    expert = deterministic_policy(mdp, rng.integers(0, actions, size=(horizon, states)))
    return sample_assumption1(mdp, expert, _random_policy(rng, horizon, states, actions), 0.4, num_total, rng)


# --- Proposition 2 ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_prop2_tabular_discriminator_gives_bc(seed: int) -> None:
    data = _random_data(seed)
    weights = tabular_discriminator_weights(data)
    d_expert, d_union = data.expert / data.num_expert, data.union / data.num_total
    # D^U w = D^E pair by pair (Appendix D.1), hence the weighted objective (3) is BC's (1).
    np.testing.assert_allclose(d_union * weights, d_expert, rtol=1e-13, atol=0)
    np.testing.assert_allclose(weighted_bc_policy(data, weights, delta=0.0), bc_policy(data), rtol=0, atol=1e-13)


def test_prop2_numerical_onehot_discriminator_matches_closed_form() -> None:
    data = _random_data(1)
    horizon, states, actions = data.expert.shape
    onehot = np.eye(states * actions).reshape(states, actions, states * actions)
    theta = fit_linear_discriminator(data, onehot, l2=1e-10)
    weights = linear_discriminator_weights(theta, onehot)
    # The logistic optimum is c* = d^E/(d^E+d^U) wherever d^E > 0 (bounded coordinates) ...
    seen = data.expert > 0
    np.testing.assert_allclose(weights[seen], tabular_discriminator_weights(data)[seen], rtol=1e-6)
    # ... and union-only pairs are the separable direction: weight -> 0 (only as fast as the ridge allows).
    assert weights[(data.union > 0) & ~seen].max() < 1e-6
    expert_states = data.expert.sum(-1) > 0
    np.testing.assert_allclose(
        weighted_bc_policy(data, weights)[expert_states], bc_policy(data)[expert_states], atol=1e-6
    )


# --- closed forms against brute-force likelihood maximisation --------------------------------


def _brute_force(weighted_counts: np.ndarray) -> np.ndarray:
    """argmax over softmax logits of sum m log pi, by BFGS."""
    shape = weighted_counts.shape

    def neg(z: np.ndarray) -> tuple[float, np.ndarray]:
        logits = z.reshape(shape)
        logp = log_softmax(logits, axis=-1)
        grad = -(weighted_counts - weighted_counts.sum(-1, keepdims=True) * np.exp(logp))
        return -float((weighted_counts * logp).sum()), grad.ravel()

    result = minimize(neg, np.zeros(weighted_counts.size), jac=True, method="BFGS", options={"gtol": 1e-12})
    return np.exp(log_softmax(result.x.reshape(shape), axis=-1))


def _objective(weighted_counts: np.ndarray, policy: np.ndarray) -> float:
    return float(np.sum(weighted_counts * np.log(np.where(weighted_counts > 0, policy, 1.0))))


@pytest.mark.parametrize("learner", ["bc", "nbcu", "weighted"])
def test_closed_forms_match_brute_force(learner: str) -> None:
    data = _random_data(3, horizon=2, states=2, actions=3, num_total=8)
    weights = np.random.default_rng(4).uniform(0.0, 2.0, size=data.union.shape)
    delta = 0.5
    if learner == "bc":
        closed, m = bc_policy(data), data.expert.astype(float)
    elif learner == "nbcu":
        closed, m = nbcu_policy(data), data.union.astype(float)
    else:
        closed = weighted_bc_policy(data, weights, delta)
        m = data.union / data.num_total * weights * (weights >= delta)
    brute = _brute_force(m)
    visited = m.sum(-1) > 0
    assert visited.any()
    np.testing.assert_allclose(closed[visited], brute[visited], atol=1e-4)
    assert _objective(m, closed) >= _objective(m, brute) - 1e-9
    # Unvisited states carry no likelihood; the convention there is uniform (Eq. 8-9).
    np.testing.assert_allclose(closed[~visited], 1.0 / m.shape[-1])


# --- dynamic programming against Monte Carlo -------------------------------------------------


def test_policy_evaluation_matches_monte_carlo() -> None:
    rng = np.random.default_rng(0)
    mdp = random_mdp(4, 3, 5, rng)
    policy = _random_policy(rng, 5, 4, 3)
    states, actions, returns = sample_trajectories(mdp, policy, 100_000, np.random.default_rng(1))
    se = returns.std() / np.sqrt(returns.size)
    assert abs(returns.mean() - evaluate(mdp, policy)) < 4 * se
    d = occupancy(mdp, policy)
    empirical = counts_from_trajectories(states, actions, 4, 3) / returns.size
    np.testing.assert_allclose(empirical, d, atol=4 * np.sqrt(0.25 / returns.size))
    # The dual form V = sum_h <d_h, r_h> used in the proof of Theorem 2.
    assert np.isclose((d * mdp.rewards).sum(), evaluate(mdp, policy), rtol=1e-12)


def test_standard_imitation_mdp_values() -> None:
    mdp = standard_imitation_mdp(5, 3, 7)
    assert np.isclose(evaluate(mdp, deterministic_policy(mdp, 0)), 7.0, rtol=1e-14)
    assert evaluate(mdp, deterministic_policy(mdp, 1)) == 0.0
    np.testing.assert_allclose(mdp.initial, 0.2)
    assert np.all(mdp.transitions[:, np.arange(5), :, np.arange(5)] == 1.0)


def test_mixture_policy_value_is_eq11() -> None:
    rng = np.random.default_rng(5)
    mdp = random_mdp(4, 3, 4, rng)
    expert, behaviour = deterministic_policy(mdp, rng.integers(0, 3, (4, 4))), _random_policy(rng, 4, 4, 3)
    eta = 0.3
    gap = evaluate(mdp, expert) - evaluate(mdp, mixture_policy(mdp, [expert, behaviour], [eta, 1 - eta]))
    assert np.isclose(gap, (1 - eta) * (evaluate(mdp, expert) - evaluate(mdp, behaviour)), rtol=1e-10)


# --- the discriminator of Eq. (6) ------------------------------------------------------------


def test_linear_discriminator_gradient_and_optimality() -> None:
    data = _random_data(2)
    features = np.random.default_rng(3).normal(size=(4, 3, 2))
    d_e, d_u = data.expert / data.num_expert, data.union / data.num_total
    theta = np.random.default_rng(4).normal(size=(3, 2))
    loss, grad, hess = linear_discriminator_loss(theta, features, d_e, d_u, l2=0.1)
    eps = 1e-6
    for idx in np.ndindex(theta.shape):
        step = np.zeros_like(theta)
        step[idx] = eps
        plus, g_plus, _ = linear_discriminator_loss(theta + step, features, d_e, d_u, l2=0.1)
        minus, g_minus, _ = linear_discriminator_loss(theta - step, features, d_e, d_u, l2=0.1)
        assert np.isclose((plus - minus) / (2 * eps), grad[idx], atol=1e-7)
        np.testing.assert_allclose((g_plus - g_minus)[idx[0]] / (2 * eps), hess[idx[0], :, idx[1]], atol=1e-6)
    theta_star = fit_linear_discriminator(data, features, l2=1e-3)
    assert np.abs(linear_discriminator_loss(theta_star, features, d_e, d_u, l2=1e-3)[1]).max() < 1e-9


# --- Example 1 (Appendix D.5) ----------------------------------------------------------------


def test_example1_against_paper() -> None:
    check = example1()
    paper = EXAMPLE1_PAPER
    np.testing.assert_allclose(check.theta_star, [paper["theta_star_1"], paper["theta_star_2"]], atol=5e-4)
    assert abs(check.loss_theta_star - paper["loss_theta_star"]) < 5e-4
    assert abs(check.loss_theta_bar - paper["loss_theta_bar"]) < 5e-4
    np.testing.assert_allclose(check.theta_bar, [-np.sqrt(2) / 2, np.sqrt(2) / 2], atol=1e-6)
    assert np.isclose(check.margin_theta_bar, np.sqrt(2) / 2, atol=1e-6)
    assert np.isclose(check.lipschitz_L, np.sqrt(2) / 2, atol=1e-12)
    assert abs(check.tau - paper["tau"]) < 5e-4
    assert np.isclose(check.rhs, 1.0, atol=1e-6)
    # The paper's 0.520 is sqrt(2 (1.309 - 1.287) / 0.163) from rounded inputs; unrounded it is 0.5224.
    assert abs(np.sqrt(2 * (1.309 - 1.287) / 0.163) - paper["lhs_sqrt_2gap_over_tau"]) < 5e-4
    assert abs(check.lhs - paper["lhs_sqrt_2gap_over_tau"]) < 5e-3
    assert check.holds and check.margin_theta_star > 0
    # Lemma 2's conclusion itself: the true distance is below the bound.
    assert check.distance <= check.lhs


def test_max_margin_rejects_non_separable() -> None:
    with pytest.raises(ValueError, match="not linearly separable"):
        max_margin_direction(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([[0.0, 0.0]]))


# --- Theorem 2 / Proposition 1 and the poison setting ---------------------------------------


def test_nbcu_gap_approaches_proposition1_limit() -> None:
    eta, horizon = 0.3, 4
    setting = make_setting("prop1", 5, 2, horizon)
    (row,) = monte_carlo(setting, [eta], [2000], replicates=40, delta=0.1, seed=0)
    limit = (1 - eta) * horizon  # (1 - eta)(V(pi^E) - V(pi^beta)) with V^E = H, V^beta = 0
    assert np.isclose(row["ref/nbcu_limit"], limit)
    assert abs(row["gap/NBCU"] - limit) < 4 * row["se/NBCU"] + 1e-3
    assert row["gap/BC"] < 1e-9 and row["gap/ISW-BC d>0"] < 1e-9
    assert row["check/prop2_max_abs"] < 1e-12


def test_isw_bc_beats_bc_and_nbcu_in_poison_setting() -> None:
    setting = make_setting("poison", 11, 3, 6, eta_clean=0.5)
    (row,) = monte_carlo(setting, [0.1], [100], replicates=30, delta=0.1, seed=0)
    assert row["gap/ISW-BC d>0"] + 2 * row["se/ISW-BC d>0"] < row["gap/BC"] - 2 * row["se/BC"]
    assert row["gap/ISW-BC d>0"] < row["gap/NBCU"] - 4 * row["se/NBCU"]
    assert row["disc/margin_positive"] == 1.0


def test_poison_keeps_expert_states() -> None:
    mdp = standard_imitation_mdp(3, 4, 5)
    expert = deterministic_policy(mdp, 0)
    data = sample_poison(mdp, expert, eta=0.0, eta_clean=0.0, num_total=4000, rng=np.random.default_rng(0))
    assert data.num_expert == 0
    # Every label in D^S is uniform, so each action appears about 1/|A| of the time.
    np.testing.assert_allclose(data.supplementary.sum((0, 1)) / data.supplementary.sum(), 0.25, atol=0.02)


def test_action_features_are_not_tabular() -> None:
    assert action_onehot_features(5, 3).shape == (5, 3, 3)


# --- validation ------------------------------------------------------------------------------


def test_bad_inputs_raise() -> None:
    mdp = standard_imitation_mdp(3, 2, 2)
    pi = deterministic_policy(mdp, 0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"`eta` \(expert fraction\) should be in \[0, 1\], got 1.5"):
        sample_assumption1(mdp, pi, pi, 1.5, 10, rng)
    with pytest.raises(ValueError, match=r"`eta` .* got -0.1"):
        sample_poison(mdp, pi, -0.1, 0.5, 10, rng)
    with pytest.raises(ValueError, match=r"`num_total` \(N_tot\) should be an integer >= 1, got 0"):
        sample_assumption1(mdp, pi, pi, 0.5, 0, rng)
    with pytest.raises(ValueError, match="`eta_clean`"):
        sample_poison(mdp, pi, 0.5, 2.0, 10, rng)
    data = sample_assumption1(mdp, pi, pi, 0.5, 4, rng)
    with pytest.raises(ValueError, match="`delta` should be >= 0"):
        weighted_bc_policy(data, np.ones_like(data.union, dtype=float), delta=-1.0)
    with pytest.raises(ValueError, match="`weights` should be finite and >= 0"):
        weighted_bc_policy(data, -np.ones_like(data.union, dtype=float))
    with pytest.raises(ValueError, match="`rewards` should lie in"):
        TabularMDP(mdp.transitions, 2 * np.ones_like(mdp.rewards), mdp.initial)
    with pytest.raises(ValueError, match=r"`policy` should have shape"):
        evaluate(mdp, np.ones((2, 3, 3)) / 3)
    with pytest.raises(ValueError, match="setting should be 'prop1' or 'poison'"):
        make_setting("d4rl", 3, 2, 2)
    with pytest.raises(ValueError, match="`replicates` should be >= 1"):
        monte_carlo(make_setting("prop1", 3, 2, 2), [0.5], [10], replicates=0, delta=0.1)


# --- the one command -------------------------------------------------------------------------


def test_quick_command_writes_everything(tmp_path: Path) -> None:
    out = tmp_path / "tabular"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, "-m", "recipes.tabular.run", "--quick", "--out", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Example 1" in proc.stdout and "| lhs_sqrt_2gap_over_tau | 0.5224 | 0.520 |" in proc.stdout
    for name in [
        "example1.csv",
        "monte_carlo.csv",
        "bc_shape.csv",
        "results.md",
        "gap_vs_n_prop1.png",
        "gap_vs_n_poison.png",
        "nbcu_limit.png",
        "bc_shape.png",
    ]:
        assert (out / name).stat().st_size > 0, name


def test_command_rejects_bad_flags(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "recipes.tabular.run", "--quick", "--seeds", "0", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0 and "--seeds should be >= 1" in proc.stderr


def test_config_round_trips_and_field_flags_win(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from recipes.tabular.run import main

    monkeypatch.setenv("MPLBACKEND", "Agg")
    tiny = ["--quick", "--seeds", "3", "--replicates", "2", "--etas", "0.5", "--num-totals", "5", "--no-progress"]
    main([*tiny, "--shape-sizes", "[[3, 2]]", "--shape-num-experts", "2", "--out", str(tmp_path / "a")])
    saved = yaml.safe_load((tmp_path / "a" / "config.yaml").read_text())
    # --quick's sizes, --seeds for both experiments, and each field's own flag over both.
    assert (saved["replicates"], saved["shape_replicates"], saved["horizon"]) == (2, 3, 3)
    assert saved["etas"] == [0.5] and saved["shape_sizes"] == [[3, 2]] and saved["quick"] is True
    assert_round_trip(main, tmp_path / "a", tmp_path / "b")
    for name in ("example1.csv", "monte_carlo.csv", "bc_shape.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text(), name
