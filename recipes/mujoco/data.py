"""Trajectories, the paper's data settings, and the two on-disk formats (Minari, D4RL HDF5).

A trajectory is a dict of NumPy arrays: ``obs [T, d]``, ``next_obs [T, d]``,
``action [T, a]``, ``reward [T]``, ``terminal [T]`` (true termination, not the 1000-step
time limit). Episodes are split at termination and at 1000 steps (Gymnasium's limit).

Settings are *built at load time* from two sources, so the same code runs on our
generated data and on the public Minari data sets (``mujoco/hopper/expert-v0`` as the
expert source, ``mujoco/hopper/simple-v0`` as a random-ish source):

- ``expert``: 1 expert trajectory as expert data; the supplementary data is empty of
  anything else, so only BC applies (kept for the paper's first column).
- ``noisy_expert``: supplementary = 10 clean expert trajectories + 5 expert
  trajectories whose actions are replaced by U[-1, 1] (flagged as corrupted).
- ``expert_random``: supplementary = 10 expert + 10 random-policy trajectories
  (the random ones flagged as corrupted).
- ``full_replay``: supplementary = the data the expert's own training produced, in order
  (SAC's replay buffer, ``recipes.mujoco.experts.write_replay``), up to
  ``max_replay`` transitions; nothing is flagged (no corruption is known, so there is no
  oracle).
- ``own`` (:func:`make_own`): your own two sources, a D4RL-style HDF5 file or a Minari
  dataset ID each, used as they are; an optional mask flags the corrupted supplementary
  transitions (then the oracle applies).

Scarce expert data (calibration): the single expert trajectory is subsampled every
``subsample``-th step (GAIL's protocol; default 20 → 50 of 1000 transitions), because a
linear ARS expert is so easy to clone that BC on a whole trajectory nearly matches it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

Trajectory = dict[str, np.ndarray]
SETTINGS = ("expert", "noisy_expert", "expert_random", "full_replay")
KEYS = ("obs", "next_obs", "action", "reward", "terminal")


def collect(env_id: str, policy, n_episodes: int, seed: int, max_steps: int = 1000) -> list[Trajectory]:
    """Roll out ``policy(obs) -> action`` for ``n_episodes`` episodes seeded ``seed + i``."""
    env = gym.make(env_id, max_episode_steps=max_steps)
    out = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        env.action_space.seed(seed + i)
        rows: dict[str, list] = {k: [] for k in KEYS}
        done = False
        while not done:
            a = np.asarray(policy(obs), dtype=np.float32)
            nxt, r, term, trunc, _ = env.step(a)
            for k, v in zip(KEYS, (obs, nxt, a, r, term)):
                rows[k].append(v)
            obs, done = nxt, term or trunc
        out.append({k: np.asarray(v, dtype=np.bool_ if k == "terminal" else np.float32) for k, v in rows.items()})
    env.close()
    return out


def random_policy(env_id: str, seed: int):
    """The uniform policy on the action box, seeded."""
    space = gym.make(env_id).action_space
    rng = np.random.default_rng(seed)
    return lambda _obs: rng.uniform(space.low, space.high).astype(np.float32)


def returns(trajs: list[Trajectory]) -> np.ndarray:
    """Undiscounted return of each trajectory."""
    return np.asarray([t["reward"].sum() for t in trajs])


# ----------------------------------------------------------------------------- Minari
def to_minari(dataset_id: str, trajs: list[Trajectory], env_id: str, **metadata):
    """Write ``trajs`` as a local Minari dataset (no JAX needed: buffers built from arrays).

    The dataset lands under ``$MINARI_DATASETS_PATH`` (set it to a local folder).
    """
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    buffers = [
        EpisodeBuffer(
            id=i,
            observations=np.concatenate([t["obs"], t["next_obs"][-1:]]),
            actions=t["action"],
            rewards=t["reward"].astype(np.float64),
            terminations=t["terminal"],
            truncations=np.r_[np.zeros(len(t["reward"]) - 1, bool), not t["terminal"][-1]],
            infos={},
        )
        for i, t in enumerate(trajs)
    ]
    return minari.create_dataset_from_buffers(dataset_id=dataset_id, buffer=buffers, env=env_id, **metadata)


def load_minari(dataset_id: str) -> list[Trajectory]:
    """Trajectories of a local Minari dataset (ours, or a downloaded public one)."""
    import minari

    root = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
    out, rows = [], 0
    try:
        for ep in minari.load_dataset(dataset_id).iterate_episodes():  # converted one at a time: no second copy
            o = np.asarray(ep.observations, dtype=np.float32)
            n = len(ep.actions)
            out.append(
                {
                    "obs": o[:-1],
                    "next_obs": o[1:],
                    "action": np.asarray(ep.actions, dtype=np.float32),
                    "reward": np.asarray(ep.rewards, dtype=np.float32),
                    "terminal": np.asarray(ep.terminations, dtype=np.bool_),
                    "row": np.arange(rows, rows + n),  # the transition's place in the dataset, episode by episode
                }
            )
            rows += n
    except FileNotFoundError:
        raise FileNotFoundError(
            f"the Minari dataset {dataset_id!r} is not in MINARI_DATASETS_PATH ({root}): download it with "
            f"`minari download {dataset_id}` where there is network, or point MINARI_DATASETS_PATH at the folder holding it"
        ) from None
    except Exception as err:  # a truncated or foreign file inside the dataset folder
        raise ValueError(
            f"cannot read the Minari dataset {dataset_id!r} in {root} ({type(err).__name__}: {err}); "
            "delete its folder and write or download it again"
        ) from err
    if not out:
        raise ValueError(f"the Minari dataset {dataset_id!r} has no episodes")
    return out


def minari_ids(env_id: str, namespace: str = "iswbc") -> tuple[str, str]:
    """Our dataset IDs for ``env_id``: ``(expert source, random source)``."""
    name = env_id.split("-")[0].lower()
    return f"{namespace}/{name}/expert-v0", f"{namespace}/{name}/random-v0"


# ----------------------------------------------------------------------------- HDF5
def to_hdf5(path: str | Path, trajs: list[Trajectory]) -> None:
    """Write ``trajs`` flat in D4RL's layout (``observations``, ``actions``, ``rewards``,
    ``terminals``, ``timeouts``, ``next_observations``)."""
    import h5py

    cat = {k: np.concatenate([t[k] for t in trajs]) for k in KEYS}
    timeouts = np.concatenate([np.r_[np.zeros(len(t["reward"]) - 1, bool), not t["terminal"][-1]] for t in trajs])
    with h5py.File(path, "w") as f:
        for name, key in (
            ("observations", "obs"),
            ("next_observations", "next_obs"),
            ("actions", "action"),
            ("rewards", "reward"),
            ("terminals", "terminal"),
        ):
            f.create_dataset(name, data=cat[key])
        f.create_dataset("timeouts", data=timeouts)


def load_hdf5(path: str | Path) -> list[Trajectory]:
    """Trajectories of a D4RL-style HDF5 file, split at ``terminals | timeouts``.

    ``next_observations`` is used when present. D4RL's older files lack it: then the next
    row's observation is used within an episode, and an episode's last transition is
    dropped unless it terminates (its successor state is unknown; after a termination
    it is never used).
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no HDF5 file at {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path} is not a readable HDF5 file (truncated or another format?): {err}") from err
    with f:
        missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in f]
        if missing:
            raise KeyError(f"{path} lacks the D4RL keys {missing} (it has {sorted(f.keys())[:20]})")
        try:
            obs = np.asarray(f["observations"], np.float32)
            act = np.asarray(f["actions"], np.float32)
            rew = np.asarray(f["rewards"], np.float32).reshape(-1)
            term = np.asarray(f["terminals"], bool).reshape(-1)
            tout = np.asarray(f["timeouts"], bool).reshape(-1) if "timeouts" in f else np.zeros_like(term)
            nxt = np.asarray(f["next_observations"], np.float32) if "next_observations" in f else None
        except (TypeError, ValueError, OSError) as err:
            raise ValueError(f"{path}: a D4RL column is not numeric or cannot be read ({err})") from err
    lengths = {"observations": len(obs), "actions": len(act), "rewards": len(rew), "terminals": len(term),
               "timeouts": len(tout)} | ({"next_observations": len(nxt)} if nxt is not None else {})  # fmt: skip
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: the D4RL columns should have one length, got {lengths}")
    if len(obs) == 0:
        raise ValueError(f"{path} holds no transitions")
    if obs.ndim != 2 or act.ndim != 2:
        raise ValueError(f"{path}: observations and actions should be 2-D [n, dim], got {obs.shape} and {act.shape}")
    cols = {"obs": obs, "action": act, "reward": rew, "terminal": term, "row": np.arange(len(obs))}
    if nxt is not None:
        return split_episodes(cols | {"next_obs": nxt}, term | tout)
    out = []
    for t in split_episodes(cols, term | tout):
        t["next_obs"] = np.concatenate([t["obs"][1:], t["obs"][-1:]])
        if not t["terminal"][-1]:
            t = {k: v[:-1] for k, v in t.items()}
        if len(t["reward"]):
            out.append(t)
    return out


def split_episodes(columns: dict[str, np.ndarray], done: np.ndarray) -> list[Trajectory]:
    """Cut flat, equally long ``columns`` into trajectories after every ``done`` row; rows
    after the last ``done`` form a last, unfinished trajectory."""
    ends = np.flatnonzero(done).tolist()
    n = len(done)
    if n and (not ends or ends[-1] != n - 1):
        ends.append(n - 1)
    out, start = [], 0
    for e in ends:
        out.append({k: v[start : e + 1] for k, v in columns.items()})
        start = e + 1
    return out


# ----------------------------------------------------------------------------- settings
@dataclass
class OfflineData:
    """The tensors one run trains on (states already normalised with supplementary stats).

    Attributes:
        expert: dict of tensors (``obs``, ``action``, ``next_obs``, ``is_init``, ``done``).
        supplementary: the same keys.
        is_corrupted: bool flags over the supplementary samples.
        obs_mean: supplementary state mean (apply to the environment's states too).
        obs_std: supplementary state std + 1e-3.
        action_low / action_high: the environment's action box, where it is not [-1, 1]: the
            actions here are rescaled to [-1, 1] and the policy scales its own back.
        expert_source_return: setting ``own``: the mean return of the expert source's episodes
            (before subsampling), the default 100% of the normalised score.
    """

    expert: dict[str, Tensor]
    supplementary: dict[str, Tensor]
    is_corrupted: Tensor
    obs_mean: np.ndarray
    obs_std: np.ndarray
    action_low: np.ndarray | None = None
    action_high: np.ndarray | None = None
    expert_source_return: float = float("nan")

    def oracle_expert(self) -> dict[str, Tensor]:
        """Expert data plus the clean part of the supplementary data (the oracle's set)."""
        clean = ~self.is_corrupted
        return {k: torch.cat([v, self.supplementary[k][clean]]) for k, v in self.expert.items()}


def make_setting(
    setting: str,
    expert_trajs: list[Trajectory],
    random_trajs: list[Trajectory],
    subsample: int = 20,
    n_clean: int = 10,
    n_noisy: int = 5,
    n_random: int = 10,
    seed: int = 0,
    replay_trajs: list[Trajectory] | None = None,
    max_replay: int = 1_000_000,
) -> OfflineData:
    """Build one of :data:`SETTINGS` from an expert source and a random source (and, for
    ``full_replay``, the expert's training data ``replay_trajs``).

    Trajectory 0 of the expert source is the expert data (every ``subsample``-th step,
    starting at step 0); trajectories ``1 .. n_clean + n_noisy`` are supplementary
    (``full_replay``: the first ``max_replay`` transitions of ``replay_trajs`` instead).

    Raises:
        ValueError: on an unknown setting or too few source trajectories.
    """
    if setting not in SETTINGS:
        raise ValueError(f"`setting` should be one of {SETTINGS}, got {setting!r}")
    if setting == "full_replay":
        if not replay_trajs:
            raise ValueError("setting 'full_replay' needs `replay_trajs`, the expert's training data "
                             "(recipes.mujoco.experts --algo sac writes them)")  # fmt: skip
        if max_replay < 1:
            raise ValueError(f"`max_replay` should be >= 1, got {max_replay}")
    need = 1 + (0 if setting == "full_replay" else n_clean) + (n_noisy if setting == "noisy_expert" else 0)
    if len(expert_trajs) < need:
        raise ValueError(f"setting {setting!r} needs {need} expert trajectories, the source has {len(expert_trajs)}")
    if setting == "expert_random" and len(random_trajs) < n_random:
        raise ValueError(f"setting 'expert_random' needs {n_random} random trajectories, got {len(random_trajs)}")
    if subsample < 1:
        raise ValueError(f"`subsample` should be >= 1, got {subsample}")
    rng = np.random.default_rng(seed)
    expert = [{k: v[::subsample] for k, v in _with_flags(expert_trajs[0]).items()}]
    if setting == "full_replay":
        supp, left = [], max_replay
        for t in replay_trajs or []:
            if left <= 0:
                break
            supp.append(_with_flags({k: v[:left] for k, v in t.items()}))
            left -= len(supp[-1]["reward"])
        bad = [False] * len(supp)
    else:
        supp, bad = [_with_flags(t) for t in expert_trajs[1 : 1 + n_clean]], [False] * n_clean
    if setting == "noisy_expert":
        for t in expert_trajs[1 + n_clean : need]:
            t = _with_flags(t)
            t["action"] = rng.uniform(-1, 1, t["action"].shape).astype(np.float32)
            supp.append(t)
            bad.append(True)
    elif setting == "expert_random":
        supp += [_with_flags(t) for t in random_trajs[:n_random]]
        bad += [True] * n_random
    s_obs = np.concatenate([t["obs"] for t in supp])
    mean, std = s_obs.mean(0), s_obs.std(0) + 1e-3
    flags = torch.as_tensor(np.concatenate([np.full(len(t["reward"]), b) for t, b in zip(supp, bad)]))
    return OfflineData(_tensors(expert, mean, std), _tensors(supp, mean, std), flags, mean, std)


# ----------------------------------------------------------------------------- your own data
def _is_file(src: str) -> bool:
    """A source names a D4RL-style ``.hdf5``/``.h5`` file (or any existing file), else a Minari dataset ID."""
    return src.endswith((".hdf5", ".h5")) or Path(src).is_file()


def load_source(src: str) -> list[Trajectory]:
    """Trajectories of ``src``: a D4RL-style ``.hdf5``/``.h5`` file (or any existing file), else a
    Minari dataset ID. Each trajectory carries ``row``, its transitions' places in the source."""
    return load_hdf5(src) if _is_file(src) else load_minari(src)


def source_rows(src: str, trajs: list[Trajectory]) -> int:
    """How many transitions ``src`` holds: an HDF5 file's rows (some of which ``load_hdf5`` may
    drop), a Minari dataset's transitions."""
    if _is_file(src):
        import h5py

        with h5py.File(src, "r") as f:
            return len(f["observations"])
    return int(sum(len(t["reward"]) for t in trajs))


def load_mask(path: str | Path, n_rows: int, what: str) -> np.ndarray:
    """A corruption mask: one 0/1 (or true/false) per transition of ``what``, in its order.

    ``.npy`` (a bool or integer array), else text with one value per line (``np.loadtxt``).

    Raises:
        FileNotFoundError, ValueError: a missing file, another length than ``n_rows``, values other than 0/1.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no corruption mask at {path}")
    try:
        raw = np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path, dtype=str, ndmin=1)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path} is not a readable mask (.npy, or text with one 0/1 per line): {err}") from err
    raw = np.asarray(raw).reshape(-1)
    if raw.dtype.kind in "US":
        lookup = {"0": False, "1": True, "false": False, "true": True}
        bad = sorted({str(v) for v in raw if str(v).lower() not in lookup})
        if bad:
            raise ValueError(f"{path}: a mask holds 0/1 or true/false, one per transition; found {bad[:5]}")
        mask = np.array([lookup[str(v).lower()] for v in raw], dtype=bool)
    elif raw.dtype.kind in "biuf" and np.isin(raw, (0, 1)).all():
        mask = raw.astype(bool)
    else:
        raise ValueError(f"{path}: a mask holds 0/1 or true/false, one per transition; found values {np.unique(raw)[:5]}")
    if len(mask) != n_rows:
        raise ValueError(f"{path} has {len(mask)} entries but {what} holds {n_rows} transitions: "
                         "the mask needs one entry per transition, in the file's order")  # fmt: skip
    return mask


def make_own(
    expert_trajs: list[Trajectory],
    supplementary_trajs: list[Trajectory],
    corrupted: np.ndarray | None = None,
    subsample: int = 1,
) -> OfflineData:
    """Setting ``own``: your expert trajectories (every ``subsample``-th step of each) as the
    expert data and your supplementary trajectories, as they are, as the supplementary data.

    Args:
        expert_trajs / supplementary_trajs: e.g. from :func:`load_source`.
        corrupted: optional flags over the supplementary source's transitions (indexed by each
            trajectory's ``row``; see :func:`load_mask`): enables the oracle and the weights' AUCs.
        subsample: keep every n-th step of each expert trajectory.
    """
    if subsample < 1:
        raise ValueError(f"`subsample` should be >= 1, got {subsample}")
    expert = [_with_flags({k: v[::subsample] for k, v in t.items()}) for t in expert_trajs]
    supp = [_with_flags(t) for t in supplementary_trajs]
    if not expert or not supp:
        raise ValueError("own data needs at least one expert and one supplementary transition")
    s_obs = np.concatenate([t["obs"] for t in supp])
    mean, std = s_obs.mean(0), s_obs.std(0) + 1e-3
    rows = np.concatenate([t.get("row", np.zeros(len(t["reward"]), int)) for t in supp])
    flags = torch.as_tensor(corrupted[rows] if corrupted is not None else np.zeros(len(rows), bool))
    return OfflineData(_tensors(expert, mean, std), _tensors(supp, mean, std), flags, mean, std,
                       expert_source_return=float(returns(expert_trajs).mean()))  # fmt: skip


def _with_flags(t: Trajectory) -> Trajectory:
    t = dict(t)
    t["is_init"] = np.arange(len(t["reward"])) == 0
    return t


def _tensors(trajs: list[Trajectory], mean: np.ndarray, std: np.ndarray) -> dict[str, Tensor]:
    cat = {k: np.concatenate([t[k] for t in trajs]) for k in ("obs", "next_obs", "action", "terminal", "is_init")}
    return {
        "obs": torch.as_tensor((cat["obs"] - mean) / std, dtype=torch.float32),
        "next_obs": torch.as_tensor((cat["next_obs"] - mean) / std, dtype=torch.float32),
        "action": torch.as_tensor(cat["action"], dtype=torch.float32),
        "done": torch.as_tensor(cat["terminal"], dtype=torch.float32),
        "is_init": torch.as_tensor(cat["is_init"]),
    }
