"""MuJoCo recipe: data generation and loading, the policy's likelihood, every method's
training step, and the benchmark command run tiny in a subprocess."""

from __future__ import annotations

import csv
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")

import lightning as L  # noqa: E402
from recipe_checks import LOGGERS, assert_logged, assert_round_trip, needs  # noqa: E402

from recipes.mujoco.data import (  # noqa: E402
    collect,
    load_hdf5,
    make_setting,
    random_policy,
    to_hdf5,
)
from recipes.mujoco.experts import LinearExpert  # noqa: E402
from recipes.mujoco.policy import BoundedGaussian, PolicyModule, TanhGaussian  # noqa: E402
from recipes.mujoco.train import Config, build  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
ENV = "Hopper-v5"


def tiny_expert(path: Path) -> LinearExpert:
    """A fixed random linear policy standing in for a trained expert (episodes end fast)."""
    e = LinearExpert(
        weight=np.random.default_rng(0).normal(0, 0.3, (3, 11)),
        obs_mean=np.zeros(11),
        obs_var=np.ones(11),
        mean_return=1000.0,
        std_return=0.0,
        random_return=-20.0,
    )
    path.mkdir(parents=True, exist_ok=True)
    e.save(path / f"{ENV}.npz")
    return e


@pytest.fixture(scope="module")
def trajs(tmp_path_factory):
    expert = tiny_expert(tmp_path_factory.mktemp("experts"))
    return collect(ENV, expert.act, 16, seed=0, max_steps=40), collect(ENV, random_policy(ENV, 0), 10, seed=500)


def test_linear_expert_roundtrip_and_clip(tmp_path):
    e = tiny_expert(tmp_path)
    back = LinearExpert.load(tmp_path / f"{ENV}.npz")
    obs = np.random.default_rng(1).normal(0, 50, (7, 11))
    np.testing.assert_allclose(back.act(obs), e.act(obs))
    assert back.mean_return == 1000.0 and np.abs(back.act(obs)).max() <= 1.0


def test_action_scale_probe_matches_rollouts_and_zero_actions_cost_nothing(tmp_path):
    from recipes.mujoco.experts import action_scale_probe, rollout_returns

    e = tiny_expert(tmp_path)
    full, none = action_scale_probe(ENV, e.act, [1.0, 0.0], n_episodes=2, seed=7)
    assert full["return"] == pytest.approx(rollout_returns(ENV, e.act, 2, seed=7).mean())
    assert full["ctrl_cost_per_step"] > 0 and none["ctrl_cost_per_step"] == 0.0
    assert none["min_length"] <= none["length"]


def test_mlp_expert_roundtrip_matches_torch_and_loads_by_kind(tmp_path):
    from recipes.mujoco.experts import MLPExpert, load_expert

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(11, 16), torch.nn.ReLU(), torch.nn.Linear(16, 16), torch.nn.ReLU(),
                              torch.nn.Linear(16, 3))  # fmt: skip
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    e = MLPExpert([m.weight.detach().double().numpy() for m in lin], [m.bias.detach().double().numpy() for m in lin],
                  mean_return=900.0, std_return=5.0, random_return=-3.0)  # fmt: skip
    e.save(tmp_path / f"{ENV}.npz")
    back = load_expert(ENV, tmp_path)
    assert isinstance(back, MLPExpert) and back.mean_return == 900.0 and back.random_return == -3.0
    obs = np.random.default_rng(2).normal(0, 1, (5, 11))
    with torch.no_grad():
        ref = torch.tanh(net(torch.as_tensor(obs, dtype=torch.float32))).numpy()
    np.testing.assert_allclose(back.act(obs), ref, atol=1e-5)
    tiny_expert(tmp_path)  # a linear expert file (no `kind`) still loads as linear
    assert isinstance(load_expert(ENV, tmp_path), LinearExpert)


def test_collect_splits_at_termination_and_time_limit(trajs):
    expert, _ = trajs
    for t in expert:
        n = len(t["reward"])
        assert n <= 40 and t["obs"].shape == (n, 11) and t["action"].shape == (n, 3)
        assert not t["terminal"][:-1].any()  # termination only at the end
        np.testing.assert_array_equal(t["obs"][1:], t["next_obs"][:-1])


def test_minari_roundtrip(trajs, tmp_path, monkeypatch):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    from recipes.mujoco.data import load_minari, to_minari

    to_minari("test/hopper/expert-v0", trajs[0], ENV)
    back = load_minari("test/hopper/expert-v0")
    assert len(back) == len(trajs[0])
    for a, b in zip(trajs[0], back):
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-6)


def test_ensure_minari_regenerates_after_the_expert_changes(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    import minari

    from recipes.mujoco.data import minari_ids
    from recipes.mujoco.experts import ensure_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    experts = tmp_path / "experts"
    e = tiny_expert(experts)
    eid, _ = ensure_minari(ENV, n_expert=2, n_random=1, expert_dir=experts)
    assert minari.load_dataset(eid).storage.metadata["ref_max_score"] == 1000.0
    with warnings.catch_warnings(record=True) as seen:  # unchanged expert: kept
        warnings.simplefilter("always")
        ensure_minari(ENV, n_expert=2, n_random=1, expert_dir=experts)
    assert not [w for w in seen if "another expert" in str(w.message)]
    e.mean_return = 1234.0
    e.save(experts / f"{ENV}.npz")
    with pytest.warns(UserWarning, match="another expert"):
        assert ensure_minari(ENV, n_expert=2, n_random=1, expert_dir=experts) == minari_ids(ENV)
    assert minari.load_dataset(eid).storage.metadata["ref_max_score"] == 1234.0


def test_hdf5_roundtrip_and_old_layout(trajs, tmp_path):
    pytest.importorskip("h5py")
    import h5py

    to_hdf5(tmp_path / "d.hdf5", trajs[0])
    back = load_hdf5(tmp_path / "d.hdf5")
    assert [len(t["reward"]) for t in back] == [len(t["reward"]) for t in trajs[0]]
    for a, b in zip(trajs[0], back):
        for k in a:
            np.testing.assert_allclose(a[k], b[k])
    with h5py.File(tmp_path / "d.hdf5", "a") as f:  # D4RL's older files have no next_observations
        del f["next_observations"]
    old, new = load_hdf5(tmp_path / "d.hdf5"), trajs[0]
    assert len(old) == len(new)
    for a, b in zip(old, new):
        n = len(a["reward"])
        assert n == len(b["reward"]) - (0 if b["terminal"][-1] else 1)
        np.testing.assert_allclose(a["next_obs"][: n - 1], b["next_obs"][: n - 1])
        np.testing.assert_allclose(a["action"], b["action"][:n])


def test_settings_counts_flags_and_errors(trajs):
    expert, rand = trajs
    d = make_setting("noisy_expert", expert, rand, subsample=4, seed=0)
    n0 = len(expert[0]["reward"])
    assert len(d.expert["obs"]) == len(range(0, n0, 4))
    lens = [len(t["reward"]) for t in expert[1:16]]
    assert len(d.is_corrupted) == sum(lens) and int(d.is_corrupted.sum()) == sum(lens[10:])
    clean_actions = torch.as_tensor(np.concatenate([t["action"] for t in expert[1:11]]))
    torch.testing.assert_close(d.supplementary["action"][~d.is_corrupted], clean_actions)
    assert not torch.allclose(
        d.supplementary["action"][d.is_corrupted], torch.as_tensor(np.concatenate([t["action"] for t in expert[11:16]]))
    )
    # States are normalised with the supplementary statistics.
    torch.testing.assert_close(d.supplementary["obs"].mean(0), torch.zeros(11), atol=1e-4, rtol=0)
    assert len(d.oracle_expert()["obs"]) == len(d.expert["obs"]) + int((~d.is_corrupted).sum())
    r = make_setting("expert_random", expert, rand)
    assert int(r.is_corrupted.sum()) == sum(len(t["reward"]) for t in rand)
    with pytest.raises(ValueError, match="`setting` should be one of"):
        make_setting("full", expert, rand)
    with pytest.raises(ValueError, match="needs 16 expert trajectories"):
        make_setting("noisy_expert", expert[:5], rand)


def test_sb3_replay_buffer_becomes_full_replay_trajectories_in_order(tmp_path):
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3 import SAC

    from recipes.mujoco.experts import sb3_replay_trajectories, write_replay

    env = gym.make(ENV, max_episode_steps=25)  # short episodes: several time-limit cuts
    model = SAC("MlpPolicy", env, learning_starts=200, buffer_size=500, seed=0, device="cpu",
                policy_kwargs={"net_arch": [8]})  # fmt: skip
    model.learn(total_timesteps=120)  # all random warm-up: no gradient step, fast
    trajs = sb3_replay_trajectories(model.replay_buffer)
    assert sum(len(t["reward"]) for t in trajs) == 120
    buf = model.replay_buffer
    np.testing.assert_allclose(np.concatenate([t["obs"] for t in trajs]), buf.observations[:120, 0])  # order kept
    for t in trajs[:-1]:  # finished episodes: ended by a fall (terminal) or by the limit (not terminal)
        assert len(t["reward"]) <= 25 and not t["terminal"][:-1].any()
        assert t["terminal"][-1] or len(t["reward"]) == 25
        np.testing.assert_allclose(t["obs"][1:], t["next_obs"][:-1])
    assert any(len(t["reward"]) == 25 and not t["terminal"][-1] for t in trajs[:-1])  # timeouts are not terminals
    assert sum(len(t["reward"]) for t in sb3_replay_trajectories(buf, max_transitions=50)) == 50
    write_replay(buf, tmp_path / "r.hdf5")
    back = load_hdf5(tmp_path / "r.hdf5")
    assert [len(t["reward"]) for t in back] == [len(t["reward"]) for t in trajs]
    buf.full = True
    with pytest.raises(ValueError, match="wrapped around"):
        sb3_replay_trajectories(buf)


def test_full_replay_setting_has_no_oracle_and_a_clear_missing_file_error(trajs, tmp_path):
    from recipes.mujoco.train import load_data

    expert, rand = trajs
    d = make_setting("full_replay", expert, rand, replay_trajs=rand + expert[5:], max_replay=60)
    assert len(d.supplementary["obs"]) == 60 and not d.is_corrupted.any()
    torch.testing.assert_close(d.supplementary["action"][:10], torch.as_tensor(rand[0]["action"][:10]))
    assert int(d.supplementary["is_init"].sum()) >= 2
    with pytest.raises(ValueError, match="oracle needs known corruption"):
        build(Config(setting="full_replay", method="oracle"), d)
    build(Config(setting="full_replay", method="iswbc"), d)
    with pytest.raises(ValueError, match="needs `replay_trajs`"):
        make_setting("full_replay", expert, rand)
    to_hdf5(tmp_path / "x_expert.hdf5", expert)
    to_hdf5(tmp_path / "x_random.hdf5", rand)
    with pytest.raises(FileNotFoundError, match="--algo sac"):
        load_data(Config(setting="full_replay", data=str(tmp_path / "x")))
    to_hdf5(tmp_path / "x_replay.hdf5", rand)
    assert len(load_data(Config(setting="full_replay", data=str(tmp_path / "x"))).supplementary["obs"]) == sum(
        len(t["reward"]) for t in rand
    )


def test_log_prob_matches_torch_distributions():
    from torch.distributions import Normal, TransformedDistribution
    from torch.distributions.transforms import TanhTransform

    torch.manual_seed(0)
    pi = TanhGaussian(5, 3, hidden=(16, 16))
    obs, act = torch.randn(64, 5), torch.rand(64, 3) * 1.8 - 0.9
    mean, log_std = pi(obs)
    ref = TransformedDistribution(Normal(mean, log_std.exp()), TanhTransform()).log_prob(act).sum(-1)
    torch.testing.assert_close(pi.log_prob(obs, act), ref, atol=1e-4, rtol=1e-4)
    saturated = pi.log_prob(obs, torch.sign(torch.randn(64, 3)))  # expert actions at ±1 (clipped)
    assert torch.isfinite(saturated).all()
    assert torch.equal(pi.act(obs), torch.tanh(mean))


def test_bounded_gaussian_is_a_gaussian_on_the_action_and_fits_saturated_actions():
    from torch.distributions import Normal

    torch.manual_seed(0)
    pi = BoundedGaussian(5, 3, hidden=(16, 16))
    obs, act = torch.randn(64, 5), torch.rand(64, 3) * 2 - 1
    mean, log_std = pi(obs)
    torch.testing.assert_close(pi.log_prob(obs, act), Normal(torch.tanh(mean), log_std.exp()).log_prob(act).sum(-1))
    assert torch.equal(pi.act(obs), torch.tanh(mean))
    # An expert that saturates: the targets are ±1 exactly. The fit puts the mean at the bound and
    # its gradients stay finite; the tanh-Gaussian's residuals there are atanh(1 − 1e-6) ≈ 7.3.
    target = torch.sign(obs[:, :3])
    opt = torch.optim.Adam(pi.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss = -pi.log_prob(obs, target).mean()
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in pi.parameters() if p.grad is not None)
        opt.step()
    assert float((pi.act(obs) - target).abs().mean()) < 0.05
    with pytest.raises(ValueError, match="should be one of"):
        PolicyModule(5, 3, policy="beta")
    assert isinstance(PolicyModule(5, 3, policy="bounded_gaussian").policy, BoundedGaussian)


def test_evaluate_reports_action_size_and_length():
    from recipes.mujoco.policy import evaluate

    stats: dict[str, float] = {}
    half = evaluate(ENV, lambda obs: np.full((len(obs), 3), 0.5, np.float32), 2, seed=3, stats=stats)
    assert stats["action_sq"] == pytest.approx(0.75) and 1 <= stats["length"] <= 1000
    zero: dict[str, float] = {}
    evaluate(ENV, lambda obs: np.zeros((len(obs), 3), np.float32), 2, seed=3, stats=zero)
    assert zero["action_sq"] == 0.0 and len(half) == 2


@pytest.mark.parametrize("method", ["bc", "nbcu", "iswbc", "iswbc_paper", "oracle", "demodice", "dwbc"])
def test_each_method_trains(trajs, method):
    d = make_setting("noisy_expert", *trajs, subsample=2)
    cfg = Config(method=method, steps=4, batch_size=32, eval_every=4)
    module, loader, callbacks = build(cfg, d)
    before = [p.detach().clone() for p in module.parameters()]
    L.Trainer(
        max_steps=4,
        callbacks=callbacks,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    ).fit(module, loader)
    assert any(not torch.equal(a, b) for a, b in zip(before, module.parameters()))
    if method in ("iswbc", "iswbc_paper", "demodice"):
        w = callbacks[0].weights
        assert w is not None and len(w) == len(loader.dataset) and (w >= 0).all()
    n_train = len(loader.dataset)
    expected = {"bc": len(d.expert["obs"]), "oracle": len(d.oracle_expert()["obs"])}
    assert n_train == expected.get(method, len(d.expert["obs"]) + len(d.supplementary["obs"]))


def test_default_estimator_takes_options_from_the_config(trajs):
    d = make_setting("noisy_expert", *trajs, subsample=2)
    cfg = Config(method="iswbc", steps=2, batch_size=32, eval_every=2,
                 estimator="conditional@marginal_power=0.5@steps=3@folds=2@hidden_sizes=8@batch_size=8")  # fmt: skip
    _, _, callbacks = build(cfg, d)
    est = callbacks[0].estimator
    assert est.marginal_power == 0.5 and est.joint.steps == 3 and est.joint.hidden_sizes == (8,)
    from lightning_iswbc.estimators import EPISODIC_DEFAULT, FitContext

    _, _, (default,) = build(Config(method="iswbc"), d)
    ctx = FitContext(default.union, expert=d.expert)
    assert default.estimator.choose(ctx) == EPISODIC_DEFAULT  # its data mark episode starts (is_init)
    _, _, (paper,) = build(Config(method="iswbc_paper", gp_coef=0.5), d)
    assert (paper.schedule, paper.estimator.gradient_penalty, paper.estimator.gp_coef) == ("joint", "interpolates", 0.5)


def test_policy_distribution_comes_from_the_config(trajs):
    d = make_setting("noisy_expert", *trajs, subsample=2)
    assert type(build(Config(method="nbcu"), d)[0].policy) is TanhGaussian  # the published code's
    assert type(build(Config(method="nbcu", policy="bounded_gaussian"), d)[0].policy) is BoundedGaussian


def test_resample_draws_batches_by_weight_and_only_for_iswbc(trajs):
    from lightning_iswbc import ImportanceWeightedSampler

    d = make_setting("noisy_expert", *trajs, subsample=2)
    _, loader, (cb,) = build(Config(method="iswbc", resample=True, steps=4, batch_size=32, eval_every=4), d)
    assert isinstance(loader.sampler, ImportanceWeightedSampler) and cb.sampler is loader.sampler
    with pytest.raises(ValueError, match="method 'nbcu' has none to apply"):
        build(Config(method="nbcu", resample=True), d)


def test_benchmark_command_tiny_and_resumable(tmp_path):
    pytest.importorskip("minari")
    pytest.importorskip("matplotlib")
    tiny_expert(tmp_path / "experts")
    cmd = [
        sys.executable,
        "-m",
        "recipes.mujoco.benchmark",
        "--methods",
        "bc,iswbc",
        "--estimator",
        "conditional@steps=10@folds=2@hidden_sizes=8@batch_size=16",
        "--seeds",
        "0",
        "--steps",
        "200",
        "--eval-every",
        "100",
        "--eval-episodes",
        "2",
        "--final-evals",
        "2",
        "--subsample",
        "2",
        "--expert-dir",
        str(tmp_path / "experts"),
        "--out",
        str(tmp_path / "out"),
    ]
    env = {"MINARI_DATASETS_PATH": str(tmp_path / "minari"), "PATH": "", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    with open(tmp_path / "out" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted(r["method"] for r in rows) == ["bc", "iswbc"]
    for col in ("env", "setting", "method", "seed", "steps", "return", "normalized_score", "wall_s", "train_steps_per_s",
                "eval_action_sq", "eval_length"):  # fmt: skip
        assert all(r[col] != "" for r in rows), col
    assert rows[0]["steps"] == "200"
    for f in ("results.md", "curves.png", "weights.png"):
        assert (tmp_path / "out" / f).stat().st_size > 0
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| Hopper-v5 (ours) | Hopper-v5 (paper) |" in md and "| noisy_expert | 200 | iswbc |" in md
    # The methods paired over the seeds: one seed here, so a difference without a standard error.
    assert "| env | setting | steps | method | return (mean ± sample std) | − best | − oracle |" in md
    assert "(1 seed) |" in md and "Pairs more than 2 standard errors apart: none" in md
    for noise in ("GPU available", "Tip", "LeafSpec", "eval_env"):  # one quiet view: a bar and a line per run
        assert noise not in res.stdout + res.stderr, noise
    assert "runs: 2/2" in res.stderr and "Hopper-v5 noisy_expert iswbc s0: return" in res.stdout + res.stderr
    assert_logged(tmp_path / "out" / "logs", "csv", "mujoco", ["Hopper-v5_noisy_expert_bc_s0", "Hopper-v5_noisy_expert_iswbc_s0"],
                  ["train/nll", "eval/return", "final/normalized_score"])  # fmt: skip
    assert "seeds:\n- 0\nsteps: 200\n" in (tmp_path / "out" / "config.yaml").read_text()
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert again.returncode == 0 and "0 runs to do" in again.stdout
    other = [a if a != "200" else "300" for a in cmd]  # other --steps into the same --out: refused
    res = subprocess.run(other, cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode != 0 and "was run with other settings (steps=200)" in res.stderr


@pytest.fixture(scope="module")
def tiny_env(tmp_path_factory):
    """Experts for the train command, and a Minari folder its runs share."""
    pytest.importorskip("minari")
    root = tmp_path_factory.mktemp("mujoco_cmd")
    tiny_expert(root / "experts")
    return root


@pytest.mark.parametrize("logger", LOGGERS)
def test_train_command_logs_and_its_config_round_trips(tiny_env, tmp_path, monkeypatch, logger):
    needs(logger)
    from recipes.mujoco.train import main

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tiny_env / "minari"))
    monkeypatch.setenv("WANDB_MODE", "offline")
    args = ["--method", "iswbc", "--estimator", "conditional@steps=10@folds=2@hidden_sizes=8@batch_size=16", "--steps",
            "20", "--eval-every", "10", "--eval-episodes", "1", "--final-evals", "1", "--subsample", "2", "--batch-size",
            "32", "--expert-dir", str(tiny_env / "experts"), "--logger", logger]  # fmt: skip
    res = main([*args, "--out", str(tmp_path / "a")])
    name = "Hopper-v5_noisy_expert_iswbc_s0"
    assert (tmp_path / "a" / f"{name}.json").exists() and res["steps"] == 20
    assert_logged(tmp_path / "a" / "logs", logger, "mujoco", [name],
                  ["train/nll", "eval/return", "weights/ess", "final/return"])  # fmt: skip
    if logger == "csv":
        assert_round_trip(main, tmp_path / "a", tmp_path / "b")


# ----------------------------------------------------------------------------- your own data
def _own_files(folder: Path, obs_dim: int = 11, act_dim: int = 3, high: float = 1.0, old_layout: bool = False) -> None:
    """``my_expert.hdf5``, ``my_mixed.hdf5`` and ``my_mixed_mask.npy`` (the README's example names):
    random D4RL-style data of a task's shapes, the mixed file's second half flagged corrupted."""
    pytest.importorskip("h5py")
    import h5py

    rng = np.random.default_rng(0)

    def traj(n: int, terminal: bool) -> dict[str, np.ndarray]:
        obs = rng.normal(0, 1, (n + 1, obs_dim)).astype(np.float32)
        return {"obs": obs[:-1], "next_obs": obs[1:], "action": rng.uniform(-high, high, (n, act_dim)).astype(np.float32),
                "reward": rng.normal(1, 0.1, n).astype(np.float32), "terminal": np.arange(n) == n - 1 if terminal else
                np.zeros(n, bool)}  # fmt: skip

    folder.mkdir(parents=True, exist_ok=True)
    to_hdf5(folder / "my_expert.hdf5", [traj(30, False), traj(30, False)])
    to_hdf5(folder / "my_mixed.hdf5", [traj(30, True), traj(30, False), traj(30, True), traj(30, False)])
    if old_layout:
        with h5py.File(folder / "my_mixed.hdf5", "a") as f:
            del f["next_observations"]
    np.save(folder / "my_mixed_mask.npy", np.arange(120) >= 60)


def _readme_commands(marker: str) -> list[list[str]]:
    """The bash commands of recipes/mujoco/README.md that contain ``marker``, split into arguments."""
    import shlex

    text = (ROOT / "recipes" / "mujoco" / "README.md").read_text().replace("\\\n", " ")
    return [shlex.split(line.split("#")[0])[3:] for line in text.splitlines() if line.startswith("python -m") and marker in line]


TINY_OWN = ["--steps", "20", "--eval-every", "10", "--eval-episodes", "1", "--final-evals", "1", "--batch-size", "32",
            "--estimator", "conditional@steps=10@folds=2@hidden_sizes=8@batch_size=16", "--logger", "none"]  # fmt: skip


def test_own_data_train_command_of_the_readme(tmp_path, monkeypatch):
    from recipes.mujoco.train import main

    _own_files(tmp_path)
    monkeypatch.chdir(tmp_path)
    (cmd,) = [c for c in _readme_commands("--supplementary") if "--env" in c]
    res = main([*cmd, *TINY_OWN, "--out", str(tmp_path / "out")])
    assert res["setting"] == "own" and res["n_expert"] == 60 and res["n_supplementary"] == 120
    assert (res["expert_return"], res["random_return"]) == (3000.0, 16.0)
    assert res["normalized_score"] == pytest.approx((res["return"] - 16) / (3000 - 16))
    assert len(res["weights"]["corrupted"]) == 60 and np.isfinite(res["weights_auc_clean_vs_corrupted"])
    assert (tmp_path / "out" / "Hopper-v5_own_iswbc_s0.json").exists()


def test_own_data_benchmark_command_of_the_readme(tmp_path, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    from recipes.mujoco.benchmark import main

    _own_files(tmp_path)
    monkeypatch.chdir(tmp_path)
    (cmd,) = [c for c in _readme_commands("--supplementary") if "--envs" in c]
    main([*cmd, *TINY_OWN, "--seeds", "0", "--methods", "bc,oracle", "--no-progress", "--out", "grid"])
    rows = list(csv.DictReader((tmp_path / "grid" / "results.csv").open()))
    assert sorted((r["setting"], r["method"]) for r in rows) == [("own", "bc"), ("own", "oracle")]
    assert "| Hopper-v5 | own | 20 | oracle |" in (tmp_path / "grid" / "results.md").read_text()
    # Without a mask the oracle has nothing to leave out: skipped, said why; the random return is
    # measured once, before any run.
    nomask = [a for a in cmd if "mask" not in a]
    main([*nomask, *TINY_OWN, "--random-return", "0", "--seeds", "0", "--methods", "bc,oracle", "--out", "grid2"])
    out = capsys.readouterr().out
    assert "skipped: oracle on Hopper-v5 own (the oracle needs to know the corrupted transitions" in out
    assert [r["method"] for r in csv.DictReader((tmp_path / "grid2" / "results.csv").open())] == ["bc"]


def test_own_data_is_checked_before_training(tmp_path):
    from recipes.mujoco.train import Config, load_data, resolve

    _own_files(tmp_path)
    e, s, m = (str(tmp_path / f) for f in ("my_expert.hdf5", "my_mixed.hdf5", "my_mixed_mask.npy"))
    with pytest.raises(ValueError, match="needs both --expert FILE and --supplementary FILE; got --expert only"):
        resolve(Config(expert=e))
    with pytest.raises(ValueError, match="--setting expert_random builds its data from our experts"):
        resolve(Config(expert=e, supplementary=s, setting="expert_random"))
    with pytest.raises(ValueError, match="pass --expert FILE --supplementary FILE"):
        resolve(Config(setting="own"))
    with pytest.raises(ValueError, match="--corrupted-mask flags transitions of your --supplementary file"):
        resolve(Config(corrupted_mask=m))
    assert (resolve(Config()).setting, resolve(Config()).subsample) == ("noisy_expert", 20)
    own = resolve(Config(expert=e, supplementary=s))
    assert (own.setting, own.subsample) == ("own", 1)
    with pytest.raises(ValueError, match=r"states \(11,\).*but Walker2d-v5 has \(17,\).*is --env the task"):
        load_data(Config(env="Walker2d-v5", expert=e, supplementary=s))
    np.save(tmp_path / "short.npy", np.zeros(119, bool))
    with pytest.raises(ValueError, match="has 119 entries but .*my_mixed.hdf5 holds 120 transitions"):
        load_data(Config(expert=e, supplementary=s, corrupted_mask=str(tmp_path / "short.npy")))
    (tmp_path / "bad.txt").write_text("0\n2\n" * 60)
    with pytest.raises(ValueError, match=r"0/1 or true/false.*\['2'\]"):
        load_data(Config(expert=e, supplementary=s, corrupted_mask=str(tmp_path / "bad.txt")))
    with pytest.raises(FileNotFoundError, match="no HDF5 file at"):
        load_data(Config(expert=str(tmp_path / "nope.hdf5"), supplementary=s))
    _own_files(tmp_path / "wide", high=1.5)
    with pytest.raises(ValueError, match=r"actions lie outside Hopper-v5's action box \[-1, 1\]"):
        load_data(Config(expert=str(tmp_path / "wide" / "my_expert.hdf5"), supplementary=s))


def test_own_mask_follows_the_rows_an_old_layout_file_keeps(tmp_path):
    from recipes.mujoco.train import Config, load_data

    _own_files(tmp_path, old_layout=True)  # no next_observations: unfinished episodes lose their last row
    (tmp_path / "mask.txt").write_text("\n".join("1" if i % 2 else "0" for i in range(120)))
    d = load_data(Config(expert=str(tmp_path / "my_expert.hdf5"), supplementary=str(tmp_path / "my_mixed.hdf5"),
                         corrupted_mask=str(tmp_path / "mask.txt")))  # fmt: skip
    kept = [r for start, n, ends in ((0, 30, True), (30, 30, False), (60, 30, True), (90, 30, False))
            for r in range(start, start + n - (0 if ends else 1))]  # fmt: skip
    assert len(d.supplementary["obs"]) == 118
    assert d.is_corrupted.tolist() == [r % 2 == 1 for r in kept]


def test_own_data_on_a_task_whose_actions_are_not_unit_box(tmp_path):
    """Pendulum-v1 (actions in [-2, 2]): the data are rescaled to the tanh policy's [-1, 1], the
    policy plays in [-2, 2], and the anchors are the expert file's return and a measured random one."""
    from recipes.mujoco.train import Config, anchors, build, load_data

    _own_files(tmp_path, obs_dim=3, act_dim=1, high=2.0)
    cfg = Config(env="Pendulum-v1", method="bc", expert=str(tmp_path / "my_expert.hdf5"),
                 supplementary=str(tmp_path / "my_mixed.hdf5"))  # fmt: skip
    d = load_data(cfg)
    raw = load_hdf5(tmp_path / "my_expert.hdf5")
    np.testing.assert_allclose(d.expert["action"].numpy(), np.concatenate([t["action"] for t in raw]) / 2, atol=1e-6)
    assert d.action_low.tolist() == [-2.0] and d.action_high.tolist() == [2.0]
    module, _, _ = build(cfg, d)
    with torch.no_grad():
        module.policy.mean.bias.fill_(50.0)  # tanh saturates: the largest action the policy can play
    assert module.act(np.zeros((2, 3), np.float32)) == pytest.approx(np.full((2, 1), 2.0), abs=1e-4)
    expert_return, random_return = anchors(cfg, d)
    assert expert_return == pytest.approx(np.mean([t["reward"].sum() for t in raw]))
    assert np.isfinite(random_return) and random_return < 0  # Pendulum's rewards are costs


def test_recipes_run_from_any_folder(tmp_path):
    """``import recipes`` works outside the clone (installed beside the package)."""
    env = {"PATH": "", "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-m", "recipes.mujoco.train", "--help"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120, env=env)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert "--supplementary" in res.stdout and "--corrupted-mask" in res.stdout
