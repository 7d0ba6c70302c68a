"""Control data for the suite's weight-only cells: the MuJoCo recipe's settings, and a worse demonstrator.

``ENV:SETTING[:SUBSAMPLE]`` cells, e.g. ``Hopper-v5:noisy_expert`` or ``Hopper-v5:worse:1``:

- ``noisy_expert``, ``expert_random``: the MuJoCo recipe's (``recipes.mujoco.train.load_data``);
- ``gaussian``: 10 clean expert trajectories plus ``n_worse`` trajectories of the expert acting with
  Gaussian noise on every action (``a + σ·N(0, 1)``, σ = :data:`GAUSSIAN_SIGMA` of the action box's
  half-width, clipped to the box), recorded as it acted (the corrupted part): noise centred on the
  expert's action, unlike the recipe's uniform random actions;
- ``worse``: the supplementary data are 10 clean expert trajectories plus ``n_worse`` trajectories of
  a weaker *deterministic* policy, recorded as it acted (its own states, its own actions; the
  corrupted part), as in D4RL's medium-expert sets. The committed experts have no earlier
  checkpoints, so the weaker policy is the expert with every weight array perturbed by a fixed
  Gaussian draw, ``θ + σ · mean|θ| · G``: the first draw (σ from :data:`SIGMAS` in turn, draws in a
  sequence seeded by the cell's seed) whose return over two probe episodes lies 25-60% of the way
  from the random policy's to the expert's: a medium policy, neither the expert nor one that falls
  at once (single draws at σ = 0.6 on Hopper scored from 4 to 2900 against the expert's 2150).
- ``other_agent``: 10 clean expert trajectories plus ``n_worse`` trajectories of **another agent**
  (the corrupted part): a SAC actor (SB3, an MLP) where the committed expert is ARS's linear policy
  or another SAC run, trained by ``python -m recipes.mujoco.experts --algo sac --out AGENT_DIR
  --work AGENT_DIR`` (:data:`AGENT_DIR`), acting deterministically: a policy of its own whose actions
  differ from the trusted expert's (how well it does depends on its training steps);
- ``replay``: 10 clean expert trajectories plus the **replay of that agent's training** (the
  corrupted part): every transition it collected while learning, in order, from its random warm-up
  to its last policy, as D4RL's replay sets (``AGENT_DIR/<env>_replay.hdf5``, written by the same
  command).

The trusted data are the first expert trajectory, every ``SUBSAMPLE``-th step (20 unless given: 50
transitions; 1 is the paper's protocol), as in the MuJoCo recipe.

``MinAtar/GAME:SETTING`` cells (trained only, e.g. ``MinAtar/breakout:full_replay``) are the atari
recipe's MinAtar settings on the replay of a DQN learning here (``recipes.atari.minatar``, one
directory per game under :data:`MINATAR_DIR`): the trusted data are its last checkpoint (its
ε-greedy behaviour at the end of training), the supplementary data every earlier checkpoint (the
replay of the agent while it learned); ``noisy_expert`` also makes the actions of the checkpoint just
before the last uniformly random (the corrupted part; ``full_replay`` has no corruption flag, so no
oracle and no weight-mass column).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from torch import Tensor

if TYPE_CHECKING:  # the MuJoCo recipe needs gymnasium: imported where a cell is loaded
    from recipes.mujoco.data import OfflineData

SETTINGS = ("noisy_expert", "expert_random", "gaussian", "worse", "other_agent", "replay")
#: ``MinAtar/GAME:SETTING`` cells: the atari recipe's settings.
MINATAR_SETTINGS = ("full_replay", "noisy_expert")
#: Where ``MinAtar/GAME`` cells read the DQN's checkpoints (``<dir>/<game>``, with its ``scores.json``).
MINATAR_DIR = "runs/robustness_minatar"
#: The suite's MinAtar data: a DQN trained for this many frames, written as this many checkpoints.
MINATAR_FRAMES, MINATAR_CHECKPOINTS = 200_000, 4
#: The policy's L2 coefficient in every MinAtar cell's run, whatever the method (the atari recipe adds
#: one to its ISW-BC runs only, as the published code): the suite compares weightings on one learner.
MINATAR_POLICY_L2 = 0.0
#: Where ``other_agent`` and ``replay`` read the second agent (``<env>.npz``) and its training's
#: replay (``<env>_replay.hdf5``).
AGENT_DIR = "runs/robustness_agent"
#: ``gaussian``: the noise's standard deviation, in half-widths of the action box.
GAUSSIAN_SIGMA = 0.5
#: The perturbation sizes :func:`medium` tries, largest first (the MLP experts need smaller ones).
SIGMAS = (0.6, 0.3, 0.15, 0.08, 0.04)


@dataclass(frozen=True)
class ControlData:
    """One control cell's data (states normalised with the supplementary statistics).

    Attributes:
        offline: the data as the MuJoCo recipe trains on them (with the state statistics);
            :attr:`trusted`, :attr:`supplementary` and :attr:`is_corrupted` are its ``expert``,
            ``supplementary`` (``obs``, ``action`` float32 in [-1, 1], ``is_init`` and the rest of the
            recipe's keys) and ``is_corrupted`` (bool per supplementary transition).
        worse_return: ``worse``, ``gaussian``, ``other_agent``, ``replay``: the corrupted part's mean
            return over its recorded episodes (NaN otherwise).
        expert_return: the committed expert's measured mean return.
        worse_sigma: ``worse``: the perturbation size of the weaker policy; ``gaussian``: the action
            noise's σ (NaN otherwise).
    """

    offline: OfflineData
    worse_return: float = float("nan")
    expert_return: float = float("nan")
    worse_sigma: float = float("nan")

    @property
    def trusted(self) -> dict[str, Tensor]:
        return self.offline.expert

    @property
    def supplementary(self) -> dict[str, Tensor]:
        return self.offline.supplementary

    @property
    def is_corrupted(self) -> Tensor:
        return self.offline.is_corrupted


def parse(spec: str) -> tuple[str, str, int]:
    """``"Hopper-v5:worse:1"`` -> ``("Hopper-v5", "worse", 1)``.

    Raises:
        ValueError: an unknown setting or a subsample that is not a positive whole number.
    """
    env, _, rest = spec.partition(":")
    setting, _, every = rest.partition(":")
    if is_minatar(spec):
        if not env.removeprefix("MinAtar/") or setting not in MINATAR_SETTINGS or every:
            raise ValueError(f"a MinAtar cell looks like MinAtar/breakout:full_replay, SETTING one of "
                             f"{MINATAR_SETTINGS} and no subsample; got {spec!r}")  # fmt: skip
        return env, setting, 1
    if not env or setting not in SETTINGS:
        raise ValueError(f"a control cell looks like Hopper-v5:noisy_expert[:SUBSAMPLE], SETTING one of {SETTINGS}; "
                         f"got {spec!r}")  # fmt: skip
    if every and not (every.isdigit() and int(every) > 0):
        raise ValueError(f"a control cell's SUBSAMPLE is a positive whole number, got {every!r} in {spec!r}")
    return env, setting, int(every or 20)


def is_minatar(spec: str) -> bool:
    """Whether ``spec`` names a MinAtar cell (``MinAtar/GAME:SETTING``)."""
    return spec.startswith("MinAtar/")


def minatar_command(game: str, data_dir: str = MINATAR_DIR) -> str:
    """The command that makes the suite's MinAtar data for ``game`` in ``data_dir``."""
    return (f"python -m recipes.atari.minatar --game {game} --frames {MINATAR_FRAMES} "
            f"--checkpoints {MINATAR_CHECKPOINTS} --out {data_dir}/{game}")  # fmt: skip


def minatar_config(spec: str, method: str, seed: int, estimator: str, data_dir: str = MINATAR_DIR) -> Any:
    """The atari recipe's ``Config`` of one MinAtar cell's run: its benchmark's MinAtar budget
    (``recipes.atari.benchmark.MINATAR``), the last checkpoint trusted, the earlier ones
    supplementary, the one before the last made noisy under ``noisy_expert``; ``estimator`` is
    ``iswbc``'s. Every method's policy has the L2 coefficient :data:`MINATAR_POLICY_L2`.

    Raises:
        FileNotFoundError: the game's data are not in ``data_dir`` (the message has the command).
        ValueError: ``oracle`` on ``full_replay``, which has no corruption to leave out.
    """
    import json
    from pathlib import Path

    from recipes.atari.benchmark import MINATAR
    from recipes.atari.train import Config as AtariConfig

    env, setting, _ = parse(spec)
    game = env.removeprefix("MinAtar/")
    scores = Path(data_dir) / game / "scores.json"
    if not scores.is_file():
        raise FileNotFoundError(f"the {spec} cell reads a DQN's replay, and {scores} is missing; make it with "
                                f"`{minatar_command(game, data_dir)}`")  # fmt: skip
    if method == "oracle" and setting != "noisy_expert":
        raise ValueError(f"{spec} has no corrupted part to leave out: the oracle runs on MinAtar/GAME:noisy_expert only")
    last = int(json.loads(scores.read_text())["meta"]["config"]["checkpoints"]) - 1
    if last < 1:
        raise ValueError(f"{scores.parent} holds one checkpoint: the suite needs a trusted one and earlier ones")
    return AtariConfig(game=game, suite="minatar", data_dir=str(scores.parent), setting=setting, method=method,
                       seed=seed, expert_ckpt=last, supplementary_ckpts=tuple(range(last)), noisy_ckpt=last - 1,
                       estimator=estimator if method == "iswbc" else "factorised", iswbc_l2=MINATAR_POLICY_L2,
                       **MINATAR)  # fmt: skip


def weaker(expert: Any, sigma: float, seed: int, draw: int = 0) -> Any:
    """The expert with every weight array perturbed: ``θ + σ · mean|θ| · G``, G ~ N(0, 1) seeded by (seed, draw)."""
    rng = np.random.default_rng([10_000 + seed, draw])
    weak = copy.deepcopy(expert)
    if hasattr(weak, "weight"):  # LinearExpert
        weak.weight = weak.weight + sigma * np.abs(weak.weight).mean() * rng.standard_normal(weak.weight.shape)
    else:  # MLPExpert
        weak.weights = [w + sigma * np.abs(w).mean() * rng.standard_normal(w.shape) for w in weak.weights]
    return weak


def medium(env: str, expert: Any, seed: int, sigmas: tuple[float, ...] = SIGMAS, band: tuple[float, float] = (0.25, 0.6),
           draws: int = 10) -> tuple[Any, float]:  # fmt: skip
    """The first perturbed expert (:func:`weaker`; each of ``sigmas`` in turn, draws 0, 1, ...) whose return
    over two probe episodes lies within ``band`` of the way from the random policy's return to the
    expert's; returns it and its σ.

    Raises:
        RuntimeError: no draw did (try other ``sigmas``).
    """
    from recipes.mujoco.data import collect, returns

    lo, hi = (expert.random_return + f * (expert.mean_return - expert.random_return) for f in band)
    for sigma in sigmas:
        for draw in range(draws):
            weak = weaker(expert, sigma, seed, draw)
            if lo <= returns(collect(env, weak.act, 2, seed=30_000 + 100 * seed + draw)).mean() <= hi:
                return weak, sigma
    raise RuntimeError(f"no perturbation of the {env} expert at sigma in {sigmas} scored within {band} of it")


def gaussian_policy(act: Any, low: np.ndarray, high: np.ndarray, sigma: float, seed: int) -> Any:
    """``act`` with Gaussian noise of ``sigma`` half-widths of the box ``[low, high]`` on every
    action, clipped to the box; the noise is a seeded sequence."""
    half = (high - low) / 2
    rng = np.random.default_rng([40_000, seed])

    def noisy(obs: np.ndarray) -> np.ndarray:
        return np.clip(act(obs) + sigma * half * rng.standard_normal(half.shape), low, high).astype(np.float32)

    return noisy


def load(spec: str, seed: int, *, n_worse: int = 15, agent_dir: str = AGENT_DIR) -> ControlData:
    """The data of a control cell (see the module docstring), deterministic in ``(spec, seed)``.

    Raises:
        FileNotFoundError: ``other_agent`` or ``replay`` without the second agent's files in
            ``agent_dir`` (the message has the command that makes them).
        ValueError: ``agent_dir`` given for another setting, which would not read it; a MinAtar cell.
    """
    from recipes.mujoco.experts import ensure_minari, load_expert

    env, setting, every = parse(spec)
    if is_minatar(spec):
        raise ValueError(f"{spec} is read by the atari recipe (`minatar_config`), not loaded as MuJoCo data")
    if agent_dir != AGENT_DIR and setting not in ("other_agent", "replay"):
        raise ValueError(f"`agent_dir` is read by the other_agent and replay cells only, not by {spec!r}: drop it")
    expert = load_expert(env)
    if setting not in ("gaussian", "worse", "other_agent", "replay"):
        from recipes.mujoco.train import Config, load_data

        d = load_data(Config(env=env, setting=setting, seed=seed, subsample=every))
        return ControlData(d, expert_return=expert.mean_return)
    from recipes.mujoco.data import collect, load_minari, make_own, returns

    eid, _ = ensure_minari(env)
    source = load_minari(eid)
    if setting == "gaussian":
        import gymnasium as gym

        space = gym.make(env).action_space
        act = gaussian_policy(expert.act, space.low, space.high, GAUSSIAN_SIGMA, seed)
        weak, sigma = collect(env, act, n_worse, seed=50_000 + 100 * seed), GAUSSIAN_SIGMA
    elif setting == "worse":
        policy, sigma = medium(env, expert, seed)
        weak = collect(env, policy.act, n_worse, seed=20_000 + 100 * seed)
    else:
        weak, sigma = _other_agent(env, setting, seed, n_worse, agent_dir), float("nan")
    supp, row = [], 0
    for t in [*source[1:11], *weak]:
        supp.append({**t, "row": np.arange(row, row + len(t["reward"]))})
        row += len(t["reward"])
    corrupted = np.concatenate([np.full(len(t["reward"]), i >= 10) for i, t in enumerate(supp)])
    d = make_own(source[:1], supp, corrupted, subsample=every)
    return ControlData(d, float(returns(weak).mean()), expert.mean_return, sigma)


def _other_agent(env: str, setting: str, seed: int, n_worse: int, agent_dir: str) -> list[dict[str, np.ndarray]]:
    """``other_agent``: ``n_worse`` trajectories of the second agent; ``replay``: its training's replay."""
    from pathlib import Path

    from recipes.mujoco.data import collect, load_hdf5
    from recipes.mujoco.experts import load_expert

    path = Path(agent_dir) / (f"{env}.npz" if setting == "other_agent" else f"{env}_replay.hdf5")
    if not path.is_file():
        raise FileNotFoundError(f"the {setting} cell reads a second agent's files, and {path} is missing; make them "
                                f"with `python -m recipes.mujoco.experts --env {env} --algo sac --steps 40000 "
                                f"--chunk 20000 --work {agent_dir} --out {agent_dir}` (the suite's agent)")  # fmt: skip
    if setting == "replay":
        return load_hdf5(path)
    return collect(env, load_expert(env, agent_dir).act, n_worse, seed=60_000 + 100 * seed)
