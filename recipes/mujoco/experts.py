"""Linear ARS experts for the MuJoCo v5 tasks, trained here (nothing can be downloaded).

Augmented Random Search (Mania et al., 2018) with sb3-contrib's ``ARS`` and a linear
policy on normalised observations. A trained expert is exported to a small ``.npz``
(weight matrix + observation mean/variance + measured returns) so that data
generation needs only NumPy, not sb3.

Retrain (resumable: checkpoints in ``--work``; log in ``--work/<env>.log``)::

    nice -n 10 python -m recipes.mujoco.experts --env Hopper-v5 --steps 2000000

Hyperparameters follow the ARS paper's Table 9 (directions, top directions, step
size, noise) with ``alive_bonus_offset=-1`` for the tasks with an alive bonus: ARS
searches without it, otherwise it learns to stand still.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from recipes.mujoco.data import collect, minari_ids, random_policy, split_episodes, to_hdf5, to_minari

EXPERT_DIR = Path(__file__).parent / "experts"

#: env -> (n_delta, n_top, learning_rate, delta_std, alive_bonus_offset)
ARS_HPARAMS: dict[str, tuple[int, int, float, float, float]] = {
    "Hopper-v5": (8, 4, 0.02, 0.025, -1.0),
    "HalfCheetah-v5": (32, 4, 0.02, 0.03, 0.0),
    "Walker2d-v5": (40, 30, 0.03, 0.025, -1.0),
    "Ant-v5": (60, 20, 0.015, 0.025, -1.0),
}


@dataclass
class LinearExpert:
    """A linear policy ``a = clip(W · clip((s - mean) / sqrt(var + eps), ±clip_obs), -1, 1)``.

    Attributes:
        weight: ``[act_dim, obs_dim]`` matrix.
        obs_mean: observation mean used by VecNormalize during training.
        obs_var: observation variance used by VecNormalize.
        clip_obs: VecNormalize's clip on normalised observations.
        epsilon: VecNormalize's epsilon.
        mean_return: measured mean return (deterministic, ``n_episodes`` seeds).
        std_return: its standard deviation.
        random_return: mean return of the uniform-random policy.
    """

    weight: np.ndarray
    obs_mean: np.ndarray
    obs_var: np.ndarray
    clip_obs: float = 10.0
    epsilon: float = 1e-8
    mean_return: float = float("nan")
    std_return: float = float("nan")
    random_return: float = float("nan")

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action for one observation (or a batch)."""
        z = np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon), -self.clip_obs, self.clip_obs)
        return np.clip(z @ self.weight.T, -1.0, 1.0).astype(np.float32)

    def save(self, path: str | Path) -> None:
        """Write the expert to ``path`` (``.npz``)."""
        np.savez(path, **{k: np.asarray(v) for k, v in self.__dict__.items()})

    @classmethod
    def load(cls, path: str | Path) -> LinearExpert:
        """Read an expert written by :meth:`save`."""
        with np.load(path) as f:
            kw = {k: f[k] for k in f.files}
        return cls(**{k: (v if v.ndim else float(v)) for k, v in kw.items()})


@dataclass
class MLPExpert:
    """A deterministic MLP policy ``a = tanh(W_k relu(... relu(W_0 s + b_0) ...) + b_k)``: the
    mean action of an SB3 SAC actor (for the tasks where linear ARS did not learn to move
    in the time we had).

    Attributes:
        weights: the layers' weight matrices ``[out, in]``, first layer first.
        biases: their biases.
        mean_return, std_return, random_return: as for :class:`LinearExpert`.
    """

    weights: list[np.ndarray]
    biases: list[np.ndarray]
    mean_return: float = float("nan")
    std_return: float = float("nan")
    random_return: float = float("nan")

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action for one observation (or a batch)."""
        h = np.asarray(obs, np.float64)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < len(self.weights) - 1:
                h = np.maximum(h, 0.0)
        return np.tanh(h).astype(np.float32)

    def save(self, path: str | Path) -> None:
        """Write the expert to ``path`` (``.npz``, ``kind="mlp"``)."""
        arrays = {f"w{i}": w for i, w in enumerate(self.weights)} | {f"b{i}": b for i, b in enumerate(self.biases)}
        np.savez(path, kind=np.asarray("mlp"), mean_return=self.mean_return, std_return=self.std_return,
                 random_return=self.random_return, **arrays)  # fmt: skip

    @classmethod
    def load(cls, path: str | Path) -> MLPExpert:
        """Read an expert written by :meth:`save`."""
        with np.load(path) as f:
            n = sum(1 for k in f.files if k.startswith("w"))
            return cls([f[f"w{i}"] for i in range(n)], [f[f"b{i}"] for i in range(n)], float(f["mean_return"]),
                       float(f["std_return"]), float(f["random_return"]))  # fmt: skip


def load_expert(env_id: str, directory: str | Path = EXPERT_DIR) -> LinearExpert | MLPExpert:
    """Load the committed expert of ``env_id`` (e.g. ``Hopper-v5``)."""
    path = Path(directory) / f"{env_id}.npz"
    if not path.exists():
        raise FileNotFoundError(f"No expert at {path}; train it with `python -m recipes.mujoco.experts --env {env_id}`")
    with np.load(path) as f:
        kind = str(f["kind"]) if "kind" in f.files else "linear"
    return MLPExpert.load(path) if kind == "mlp" else LinearExpert.load(path)


def rollouts(env_id: str, policy, n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Play ``policy(obs) -> action`` for ``n_episodes`` episodes seeded ``seed + i``: each
    episode's return, length and control cost per step (``-info["reward_ctrl"]``)."""
    env = gym.make(env_id)
    rets, lens, ctrl = [], [], []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        total, cost, n, done = 0.0, 0.0, 0, False
        while not done:
            obs, r, term, trunc, info = env.step(policy(obs))
            total, cost, n, done = total + float(r), cost - float(info.get("reward_ctrl", 0.0)), n + 1, term or trunc
        rets.append(total)
        lens.append(n)
        ctrl.append(cost / n)
    env.close()
    return np.asarray(rets), np.asarray(lens), np.asarray(ctrl)


def rollout_returns(env_id: str, policy, n_episodes: int, seed: int) -> np.ndarray:
    """Returns of ``policy(obs) -> action`` over ``n_episodes`` episodes seeded ``seed + i``."""
    return rollouts(env_id, policy, n_episodes, seed)[0]


def action_scale_probe(env_id: str, policy, scales: list[float], n_episodes: int, seed: int) -> list[dict[str, float]]:
    """Play ``scale * policy(obs)`` for each scale (:func:`rollouts`): mean/std return, mean and
    shortest episode length, mean control cost per step. It tells whether an expert acts harder
    than its task rewards: on Ant-v5 the committed SAC expert scores more with its actions
    shrunk (README, "Experts")."""
    rows = []
    for scale in scales:
        rets, lens, ctrl = rollouts(env_id, lambda obs, s=scale: s * policy(obs), n_episodes, seed)
        rows.append({"scale": scale, "return": float(rets.mean()), "return_std": float(rets.std()),
                     "length": float(lens.mean()), "min_length": float(lens.min()),
                     "ctrl_cost_per_step": float(ctrl.mean())})  # fmt: skip
    return rows


def random_returns(env_id: str, n_episodes: int, seed: int) -> np.ndarray:
    """Returns of the uniform-random policy on [-1, 1]^d (all four tasks have this action box)."""
    rng = np.random.default_rng(seed)
    dim = gym.make(env_id).action_space.shape[0]
    return rollout_returns(env_id, lambda _: rng.uniform(-1, 1, dim).astype(np.float32), n_episodes, seed)


def train(env_id: str, steps: int, work: Path, chunk: int, seed: int) -> LinearExpert:
    """Train (or resume) ARS on ``env_id`` up to ``steps`` env steps; return the exported expert."""
    from sb3_contrib import ARS
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    work.mkdir(parents=True, exist_ok=True)
    ckpt, norm_path, log = work / f"{env_id}.zip", work / f"{env_id}_vecnorm.pkl", work / f"{env_id}.log"
    venv = make_vec_env(env_id, n_envs=1, seed=seed)
    if ckpt.exists():
        venv = VecNormalize.load(str(norm_path), venv)
        model = ARS.load(str(ckpt), env=venv)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False)
        n_delta, n_top, lr, std, offset = ARS_HPARAMS[env_id]
        model = ARS(
            "LinearPolicy",
            venv,
            n_delta=n_delta,
            n_top=n_top,
            learning_rate=lr,
            delta_std=std,
            alive_bonus_offset=offset,
            seed=seed,
            verbose=0,
        )
    t0 = time.time()
    while model.num_timesteps < steps:
        model.learn(total_timesteps=chunk, reset_num_timesteps=False)
        model.save(str(ckpt))
        venv.save(str(norm_path))
        expert = export(model, venv)
        ret = rollout_returns(env_id, expert.act, 3, seed=10_000).mean()
        with open(log, "a") as f:
            f.write(f"{env_id} steps={model.num_timesteps} wall={time.time() - t0:.0f}s eval3={ret:.1f}\n")
    return export(model, venv)


def train_sac(env_id: str, steps: int, work: Path, chunk: int, seed: int) -> MLPExpert:
    """Train (or resume) SB3's SAC (default hyperparameters, 10k random warm-up steps) on
    ``env_id`` up to ``steps`` env steps; return the actor's mean action as an :class:`MLPExpert`.

    Also writes ``work/<env>_replay.hdf5``: every transition of the training run in order,
    the data of the ``full_replay`` setting.
    """
    from stable_baselines3 import SAC

    work.mkdir(parents=True, exist_ok=True)
    ckpt, buf, log = work / f"{env_id}_sac.zip", work / f"{env_id}_sac_buffer.pkl", work / f"{env_id}.log"
    env = gym.make(env_id)
    if ckpt.exists():
        model = SAC.load(str(ckpt), env=env)
        if buf.exists():
            model.load_replay_buffer(str(buf))
    else:
        model = SAC("MlpPolicy", env, learning_starts=10_000, seed=seed, verbose=0, device="cpu")
    t0 = time.time()
    while model.num_timesteps < steps:
        model.learn(total_timesteps=chunk, reset_num_timesteps=False)
        model.save(str(ckpt))
        model.save_replay_buffer(str(buf))
        expert = export_sac(model)
        ret = rollout_returns(env_id, expert.act, 3, seed=10_000).mean()
        with open(log, "a") as f:
            f.write(f"{env_id} sac steps={model.num_timesteps} wall={time.time() - t0:.0f}s eval3={ret:.1f}\n")
    write_replay(model.replay_buffer, work / f"{env_id}_replay.hdf5")
    return export_sac(model)


def sb3_replay_trajectories(buffer, max_transitions: int | None = None) -> list[dict[str, np.ndarray]]:
    """The transitions of an SB3 ``ReplayBuffer`` in the order they were collected (the
    "full replay" data: everything SAC saw, its random warm-up included), split into
    trajectories at ``done``; ``terminal`` is ``done`` without the time-limit truncations.

    Raises:
        ValueError: on a buffer that has wrapped around (its order is lost) or holds
            several environments.
    """

    if buffer.full:
        raise ValueError("the replay buffer has wrapped around, its first transitions are lost; "
                         "train with a buffer_size of at least the number of steps")  # fmt: skip
    if buffer.n_envs != 1:
        raise ValueError(f"expected a single-environment replay buffer, got n_envs={buffer.n_envs}")
    if buffer.next_observations is None:  # optimize_memory_usage: next obs is the next row
        raise ValueError("replay buffers with optimize_memory_usage=True are not supported")
    n = buffer.pos if max_transitions is None else min(buffer.pos, max_transitions)
    done = buffer.dones[:n, 0].astype(bool)
    cols = {
        "obs": buffer.observations[:n, 0],
        "next_obs": buffer.next_observations[:n, 0],
        "action": buffer.actions[:n, 0],
        "reward": buffer.rewards[:n, 0],
    }
    cols = {k: np.asarray(v, np.float32) for k, v in cols.items()}
    cols["terminal"] = done & ~buffer.timeouts[:n, 0].astype(bool)
    return split_episodes(cols, done)


def write_replay(buffer, path: Path) -> None:
    """Write :func:`sb3_replay_trajectories` as a D4RL-style HDF5 file (atomically)."""

    tmp = path.with_suffix(".tmp.hdf5")
    to_hdf5(tmp, sb3_replay_trajectories(buffer))
    tmp.replace(path)


def export_sac(model) -> MLPExpert:
    """The SAC actor's ``latent_pi`` + ``mu`` layers as an :class:`MLPExpert`."""
    actor = model.policy.actor
    linears = [m for m in actor.latent_pi.modules() if hasattr(m, "weight")] + [actor.mu]
    return MLPExpert([m.weight.detach().cpu().numpy().astype(np.float64) for m in linears],
                     [m.bias.detach().cpu().numpy().astype(np.float64) for m in linears])  # fmt: skip


def export(model, venv) -> LinearExpert:
    """The sb3 model's linear map and VecNormalize statistics as a :class:`LinearExpert`."""
    (layer,) = [m for m in model.policy.action_net.modules() if hasattr(m, "weight")]
    return LinearExpert(
        weight=layer.weight.detach().cpu().numpy().astype(np.float64),
        obs_mean=venv.obs_rms.mean.copy(),
        obs_var=venv.obs_rms.var.copy(),
        clip_obs=float(venv.clip_obs),
        epsilon=float(venv.epsilon),
    )


# ----------------------------------------------------------------------------- datasets
def ensure_minari(
    env_id: str, n_expert: int = 16, n_random: int = 10, seed: int = 0, expert_dir: str | Path | None = None
) -> tuple[str, str]:
    """Generate (once) the expert-source and random-source datasets of ``env_id``.

    Uses a file lock so that parallel benchmark processes create each dataset once.
    """
    import fcntl

    import minari

    root = Path(os.environ.setdefault("MINARI_DATASETS_PATH", str(Path("runs/minari").absolute())))
    root.mkdir(parents=True, exist_ok=True)
    eid, rid = minari_ids(env_id)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        local = set(minari.list_local_datasets())
        expert = load_expert(env_id, expert_dir or EXPERT_DIR)
        if eid in local:
            # A retrained expert makes the stored rollouts stale: regenerate them (the random
            # source does not depend on the expert).
            stored = minari.load_dataset(eid).storage.metadata.get("ref_max_score")
            if stored is None or not np.isclose(float(stored), expert.mean_return):
                warnings.warn(
                    f"{eid} was written by another expert (its ref_max_score {stored} != the expert's "
                    f"{expert.mean_return:.1f}); regenerating it",
                    stacklevel=2,
                )
                minari.delete_dataset(eid)
                local.discard(eid)
        if eid not in local:
            to_minari(
                eid,
                collect(env_id, expert.act, n_expert, seed=seed),
                env_id,
                algorithm_name="SAC (MLP, mean action)" if isinstance(expert, MLPExpert) else "ARS (linear)",
                ref_min_score=expert.random_return,
                ref_max_score=expert.mean_return,
            )
        if rid not in local:
            to_minari(
                rid,
                collect(env_id, random_policy(env_id, seed), n_random, seed=seed + 500),
                env_id,
                algorithm_name="uniform random",
            )
    return eid, rid


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, choices=sorted(ARS_HPARAMS))
    p.add_argument("--steps", type=int, default=2_000_000, help="total environment steps of ARS")
    p.add_argument("--chunk", type=int, default=100_000, help="env steps between checkpoints/log lines")
    p.add_argument("--work", type=Path, default=Path("runs/mujoco_experts"), help="checkpoints and logs")
    p.add_argument("--episodes", type=int, default=10, help="episodes for the measured returns")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--algo", choices=("ars", "sac"), default="ars",
                   help="ars: a linear policy (sb3-contrib ARS); sac: an MLP actor (SB3 SAC, slower, for tasks ARS "
                        "does not learn in the time)")
    p.add_argument("--out", type=Path, default=EXPERT_DIR)
    p.add_argument("--probe-action-scales", metavar="S1,S2,...",
                   help="train nothing: play the committed expert with its actions multiplied by each scale "
                        "(--episodes episodes, the benchmark's evaluation seeds 2021..) and print a table")  # fmt: skip
    args = p.parse_args()
    if args.probe_action_scales:
        try:
            scales = [float(s) for s in args.probe_action_scales.split(",")]
        except ValueError:
            p.error(f"--probe-action-scales takes numbers separated by commas, got {args.probe_action_scales!r}")
        expert = load_expert(args.env, args.out)
        print("| scale | return | episode length (min) | control cost / step |\n|---|---|---|---|")
        for r in action_scale_probe(args.env, expert.act, scales, args.episodes, seed=2021):
            print(f"| {r['scale']:g} | {r['return']:.0f} ± {r['return_std']:.0f} | {r['length']:.0f} "
                  f"({r['min_length']:.0f}) | {r['ctrl_cost_per_step']:.3g} |", flush=True)  # fmt: skip
        return
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    trainer = train_sac if args.algo == "sac" else train
    expert = trainer(args.env, args.steps, args.work, args.chunk, args.seed)
    rets = rollout_returns(args.env, expert.act, args.episodes, seed=1_000)
    expert.mean_return, expert.std_return = float(rets.mean()), float(rets.std())
    expert.random_return = float(random_returns(args.env, args.episodes, seed=1_000).mean())
    args.out.mkdir(parents=True, exist_ok=True)
    expert.save(args.out / f"{args.env}.npz")
    print(
        f"{args.env}: expert {expert.mean_return:.1f} ± {expert.std_return:.1f} over {args.episodes} episodes, "
        f"random {expert.random_return:.1f}"
    )


if __name__ == "__main__":
    main()
