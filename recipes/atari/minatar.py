"""MinAtar replay data made the way the DQN Replay Dataset was made: a DQN learns online, and
the transitions it collects are written, slice by slice, as replay checkpoints.

Checkpoint ``k`` (``0 .. checkpoints - 1``) holds the transitions the agent collected during
the ``k``-th ``frames / checkpoints`` steps of its training (its ε-greedy behaviour, as in
Agarwal et al., 2020), in the on-disk layout of :mod:`recipes.atari.replay`: frames are
MinAtar's ``10 x 10 x C`` binary states stored channels-first as ``uint8 [n, C, 10, 10]``
(0/1), one per transition, with no frame stacking, so they are read with ``stack=1``::

    from recipes.atari.replay import load_setting
    data = load_setting("data/minatar/breakout", expert_ckpt=9, supplementary_ckpts=(5, 6, 7, 8),
                        noisy_ckpt=5, first=None, stack=1)   # states uint8 [C, 10, 10]

Actions are indices into the game's minimal action set (as in the ALE recipe; Breakout:
no-op, left, right). ``scores.json`` beside the checkpoints holds, under ``ckpt{k}``, the
agent's greedy score (``mean``: ε = 0, MinAtar's sticky actions on, over ``--eval-episodes``
episodes, each capped at ``--eval-max-steps``) when slice ``k`` ends, and the scores of the
ε-greedy episodes that ended during the slice (``behaviour_mean``); under ``random`` the
score of the uniform random policy; under ``meta`` the game, action set, frame shape and
every hyperparameter.

The DQN is the one of the MinAtar paper (Young & Tian, 2019, and its ``examples/dqn.py``):
one conv layer of 16 3x3 filters, stride 1, ReLU, a fully connected layer of 128 ReLU
units, a linear Q head; replay buffer 100k, batch 32, one update per step, Huber loss,
γ = 0.99, target network copied every 1000 updates, centred RMSProp (lr 2.5e-4,
squared-gradient momentum 0.95, min squared gradient 0.01), uniform random actions for the
first 5000 steps (replay start), then ε from 1.0 down to 0.1 linearly over the next 100k
steps; MinAtar's defaults: sticky actions 0.1, difficulty ramping on. Where this differs from
the paper's code: it acts in the minimal action set rather than all six actions (many of the
six are the same move; equal actions make cloned labels unpredictable from the states, as
``recipes/atari/generate.py`` found), and the episode in progress when a slice ends is cut
there (every slice starts a fresh, seeded episode) so that a resumed run and an
uninterrupted one are the same run.

Why not stable-baselines3's DQN (installed with sb3-contrib): checkpoint ``k`` must be the
transitions of slice ``k`` in this layout, and the run must resume exactly. SB3 would need a
callback to record each step, a ``learn`` call per slice whose exploration schedule follows
the ``total_timesteps`` of each call, model and replay buffer saved in two separate pickles
(not one atomic state), and an environment wrapper; a compact DQN (below) keeps the whole
state in one ``state.pt`` of tensors, loaded with ``weights_only=True``.

Resuming: after each checkpoint the whole training state (online and target networks,
optimiser, replay buffer, RNG, step and update counters) is written atomically to
``state.pt``; the checkpoint files are written first, so a crash at any point loses at most
the slice in progress, which a rerun of the same command plays again, identically. A run may
be extended with a larger ``--frames`` if ``frames / checkpoints`` stays the same.

MinAtar is GPL-3.0: it is an optional extra (``pip install -e .[minatar]``), imported here
only, lazily; the ``lightning_iswbc`` package never imports it.

Usage (one core; ``nice`` so it does not starve other work)::

    nice -n 10 python -m recipes.atari.minatar --game breakout --frames 3000000 --checkpoints 10 \\
        --out data/minatar/breakout
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from recipes.atari.replay import checkpoint_exists, write_checkpoint

GAMES = ("asterix", "breakout", "freeway", "seaquest", "space_invaders")
STATE_FILE = "state.pt"
SCORES_FILE = "scores.json"


@dataclass
class Config:
    """One DQN run; the defaults are the MinAtar paper's (see the module docstring)."""

    game: str = "breakout"
    frames: int = 3_000_000
    checkpoints: int = 10
    seed: int = 0
    buffer_size: int = 100_000
    batch_size: int = 32
    lr: float = 2.5e-4
    rms_alpha: float = 0.95  # squared-gradient momentum
    rms_eps: float = 0.01  # min squared gradient
    gamma: float = 0.99
    target_update: int = 1000  # updates between target-network copies
    replay_start: int = 5000
    eps_start: float = 1.0
    eps_end: float = 0.1
    eps_frames: int = 100_000
    sticky_action_prob: float = 0.1
    eval_episodes: int = 20
    eval_max_steps: int = 10_000
    log_every: int = 50_000

    @property
    def slice_frames(self) -> int:
        return self.frames // self.checkpoints


# Fields that may differ when a run resumes (a longer run with the same slice length, or logging).
_RESUMABLE = {"frames", "checkpoints", "log_every"}


def normalise_game(name: str) -> str:
    g = name.lower().replace("-", "_")
    g = {"spaceinvaders": "space_invaders"}.get(g, g)
    if g not in GAMES:
        raise ValueError(f"unknown MinAtar game {name!r}; one of {GAMES}")
    return g


def make_env(game: str, seed: int, sticky_action_prob: float = 0.1):
    """A seeded MinAtar environment (imported lazily: MinAtar is an optional, GPL-3.0 extra)."""
    try:
        from minatar import Environment
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("MinAtar is not installed: pip install -e '.[minatar]' (GPL-3.0)") from err
    env = Environment(game, sticky_action_prob=sticky_action_prob)
    env.seed(seed)
    env.reset()
    return env


def observe(env) -> np.ndarray:
    """The state as ``uint8 [C, 10, 10]`` (MinAtar gives ``bool [10, 10, C]``)."""
    return np.ascontiguousarray(env.state().transpose(2, 0, 1), dtype=np.uint8)


class QNetwork(nn.Module):
    """MinAtar's DQN network: conv 16 3x3 stride 1, FC 128, linear Q head (input ``[n, C, 10, 10]``)."""

    def __init__(self, in_channels: int, num_actions: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, 16, kernel_size=3, stride=1)
        self.fc = nn.Linear(16 * 8 * 8, 128)
        self.head = nn.Linear(128, num_actions)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(self.conv(x.float()))
        return self.head(F.relu(self.fc(x.flatten(1))))


class Buffer:
    """The DQN's circular replay buffer (``uint8`` states and next states), as tensors."""

    def __init__(self, capacity: int, shape: tuple[int, ...]) -> None:
        self.obs = torch.zeros((capacity, *shape), dtype=torch.uint8)
        self.next_obs = torch.zeros((capacity, *shape), dtype=torch.uint8)
        self.action = torch.zeros(capacity, dtype=torch.long)
        self.reward = torch.zeros(capacity, dtype=torch.float32)
        self.done = torch.zeros(capacity, dtype=torch.bool)
        self.capacity, self.ptr, self.size = capacity, 0, 0

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, done: bool) -> None:
        i = self.ptr
        self.obs[i] = torch.from_numpy(obs)
        self.next_obs[i] = torch.from_numpy(next_obs)
        self.action[i], self.reward[i], self.done[i] = action, reward, done
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int, generator: torch.Generator) -> tuple[Tensor, ...]:
        idx = torch.randint(self.size, (n,), generator=generator)
        return self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.done[idx]

    def state_dict(self) -> dict:
        n = self.size  # only the filled part is saved
        return {"obs": self.obs[:n].clone(), "next_obs": self.next_obs[:n].clone(), "action": self.action[:n].clone(),
                "reward": self.reward[:n].clone(), "done": self.done[:n].clone(), "ptr": self.ptr, "size": n}  # fmt: skip

    def load_state_dict(self, d: dict) -> None:
        n = d["size"]
        for k in ("obs", "next_obs", "action", "reward", "done"):
            getattr(self, k)[:n] = d[k]
        self.ptr, self.size = d["ptr"], n


class DQN:
    """Online and target Q networks, centred RMSProp, the replay buffer and the RNG of one run."""

    def __init__(self, cfg: Config, in_channels: int, num_actions: int) -> None:
        self.cfg, self.num_actions = cfg, num_actions
        torch.manual_seed(cfg.seed)
        self.q = QNetwork(in_channels, num_actions)
        self.target = QNetwork(in_channels, num_actions)
        self.target.load_state_dict(self.q.state_dict())
        self.opt = torch.optim.RMSprop(self.q.parameters(), lr=cfg.lr, alpha=cfg.rms_alpha, eps=cfg.rms_eps, centered=True)
        self.buffer = Buffer(cfg.buffer_size, (in_channels, 10, 10))
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self.step = 0  # environment steps so far
        self.updates = 0
        self.next_ckpt = 0

    def epsilon(self) -> float:
        c = self.cfg
        if self.step < c.replay_start:
            return 1.0
        frac = min(1.0, (self.step - c.replay_start) / max(1, c.eps_frames))
        return c.eps_start + frac * (c.eps_end - c.eps_start)

    def greedy(self, obs: np.ndarray) -> int:
        with torch.inference_mode():
            return int(self.q(torch.from_numpy(obs)[None]).argmax(1))

    def act(self, obs: np.ndarray) -> int:
        if float(torch.rand((), generator=self.rng)) < self.epsilon():
            return int(torch.randint(self.num_actions, (), generator=self.rng))
        return self.greedy(obs)

    def update(self) -> float:
        c = self.cfg
        s, a, r, s2, d = self.buffer.sample(c.batch_size, self.rng)
        with torch.no_grad():
            target = r + c.gamma * (~d).float() * self.target(s2).max(1).values
        q = self.q(s).gather(1, a[:, None]).squeeze(1)
        loss = F.smooth_l1_loss(q, target)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.updates += 1
        if self.updates % c.target_update == 0:
            self.target.load_state_dict(self.q.state_dict())
        return float(loss.detach())

    def state_dict(self) -> dict:
        return {"config": asdict(self.cfg), "q": self.q.state_dict(), "target": self.target.state_dict(),
                "opt": self.opt.state_dict(), "buffer": self.buffer.state_dict(), "rng": self.rng.get_state(),
                "step": self.step, "updates": self.updates, "next_ckpt": self.next_ckpt}  # fmt: skip

    def load_state_dict(self, d: dict) -> None:
        self.q.load_state_dict(d["q"])
        self.target.load_state_dict(d["target"])
        self.opt.load_state_dict(d["opt"])
        self.buffer.load_state_dict(d["buffer"])
        self.rng.set_state(d["rng"])
        self.step, self.updates, self.next_ckpt = d["step"], d["updates"], d["next_ckpt"]


def play(policy, game: str, episodes: int, seed: int, max_steps: int, sticky: float) -> tuple[list[float], int]:
    """Scores of ``episodes`` episodes of ``policy(obs) -> action index``, and how many hit ``max_steps``."""
    env = make_env(game, seed, sticky)
    actions = env.minimal_action_set()
    scores, capped = [], 0
    for _ in range(episodes):
        env.reset()
        total, done, t = 0.0, False, 0
        while not done and t < max_steps:
            r, done = env.act(actions[policy(observe(env))])
            total += float(r)
            t += 1
        capped += not done
        scores.append(total)
    return scores, capped


def num_actions(game: str) -> int:
    """Size of the game's minimal action set (the DQN's actions, and the data's, index it)."""
    return len(make_env(normalise_game(game), 0).minimal_action_set())


@torch.no_grad()
def evaluate(policy: nn.Module, game: str, *, episodes: int = 20, max_steps: int = 10_000, seed: int = 0,
             sticky: float = Config.sticky_action_prob) -> list[float]:  # fmt: skip
    """Scores of ``policy`` acting greedily (argmax of its logits over the minimal action set).

    ``policy(obs)`` takes ``uint8 [n, C, 10, 10]`` and returns logits ``[n, actions]``; the
    episodes are played as the DQN's greedy scores in ``scores.json`` are (:func:`play`:
    sticky actions 0.1, difficulty ramping, each episode cut at ``max_steps``).
    """
    device = next(policy.parameters()).device
    was_training = policy.training
    policy.eval()

    def act(obs: np.ndarray) -> int:
        return int(policy(torch.from_numpy(obs).to(device)[None]).argmax(1))

    scores, _ = play(act, normalise_game(game), episodes, seed, max_steps, sticky)
    policy.train(was_training)
    return scores


def _write_json(path: str, obj: dict) -> None:
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(path + ".tmp", path)


def _check_config(saved: dict, cfg: Config) -> None:
    diff = {k: (saved.get(k), v) for k, v in asdict(cfg).items() if k not in _RESUMABLE and saved.get(k) != v}
    saved_slice = saved["frames"] // saved["checkpoints"]
    if saved_slice != cfg.slice_frames:
        diff["frames / checkpoints"] = (saved_slice, cfg.slice_frames)
    if diff:
        raise SystemExit(f"the run in this directory was made with other settings (saved, asked): {diff}; "
                         "use another --out or the same settings")  # fmt: skip


def train(cfg: Config, out: str) -> dict:
    """Train (or resume) the DQN until ``cfg.checkpoints`` checkpoints are in ``out``; the scores."""
    torch.set_num_threads(1)
    cfg.game = normalise_game(cfg.game)
    if cfg.slice_frames < 1:
        raise ValueError(f"`frames` ({cfg.frames}) should be >= `checkpoints` ({cfg.checkpoints})")
    os.makedirs(out, exist_ok=True)
    probe = make_env(cfg.game, cfg.seed, cfg.sticky_action_prob)
    action_set = [int(a) for a in probe.minimal_action_set()]
    channels = probe.state_shape()[2]
    agent = DQN(cfg, channels, len(action_set))
    state_path, scores_path = os.path.join(out, STATE_FILE), os.path.join(out, SCORES_FILE)
    if os.path.exists(state_path):
        saved = torch.load(state_path, weights_only=True)
        _check_config(saved["config"], cfg)
        agent.load_state_dict(saved)
        print(f"resuming {cfg.game} at step {agent.step} (checkpoint {agent.next_ckpt})", flush=True)
    scores: dict = {}
    if os.path.exists(scores_path):
        with open(scores_path) as f:
            scores = json.load(f)
    scores["meta"] = {"game": cfg.game, "minimal_action_set": action_set, "num_actions": len(action_set),
                      "frame_shape": [channels, 10, 10], "stack": 1, "config": asdict(cfg)}  # fmt: skip
    if "random" not in scores:
        rng = np.random.default_rng(cfg.seed)
        rs, _ = play(lambda _: int(rng.integers(len(action_set))), cfg.game, cfg.eval_episodes, cfg.seed + 10_000,
                     cfg.eval_max_steps, cfg.sticky_action_prob)  # fmt: skip
        scores["random"] = {"scores": rs, "mean": float(np.mean(rs))}
    _write_json(scores_path, scores)

    n = cfg.slice_frames
    while agent.next_ckpt < cfg.checkpoints:
        k = agent.next_ckpt
        t0 = time.time()
        env = make_env(cfg.game, cfg.seed * 1_000_003 + k, cfg.sticky_action_prob)  # a fresh episode per slice
        obs_buf = np.zeros((n, channels, 10, 10), np.uint8)
        act_buf = np.zeros(n, np.int32)
        rew_buf = np.zeros(n, np.float32)
        term_buf = np.zeros(n, np.uint8)
        episodes, total, losses = [], 0.0, deque(maxlen=1000)
        obs = observe(env)
        for i in range(n):
            a = agent.act(obs)
            r, done = env.act(action_set[a])
            nxt = observe(env)
            obs_buf[i], act_buf[i], rew_buf[i], term_buf[i] = obs, a, r, done
            agent.buffer.add(obs, a, float(r), nxt, bool(done))
            agent.step += 1
            total += float(r)
            if done:
                episodes.append(total)
                total = 0.0
                env.reset()
                nxt = observe(env)
            obs = nxt
            if agent.step >= cfg.replay_start:
                losses.append(agent.update())
            if cfg.log_every and agent.step % cfg.log_every == 0:
                recent = episodes[-20:]
                print(f"{cfg.game} step {agent.step}: eps {agent.epsilon():.3f}, last {len(recent)} episodes mean "
                      f"{np.mean(recent) if recent else float('nan'):.2f}, loss {np.mean(losses) if losses else 0:.4f}, "
                      f"{(i + 1) / (time.time() - t0):.0f} steps/s", flush=True)  # fmt: skip
        seconds = time.time() - t0
        write_checkpoint(out, k, obs_buf, act_buf, rew_buf, term_buf, frame_shape=(channels, 10, 10))
        gs, capped = play(agent.greedy, cfg.game, cfg.eval_episodes, cfg.seed * 1_000_003 + 500_000 + k,
                          cfg.eval_max_steps, cfg.sticky_action_prob)  # fmt: skip
        scores[f"ckpt{k}"] = {
            "frames": agent.step,
            "transitions": n,
            "mean": float(np.mean(gs)),
            "greedy_scores": gs,
            "greedy_capped_episodes": capped,
            "behaviour_mean": float(np.mean(episodes)) if episodes else None,
            "behaviour_episodes": len(episodes),
            "epsilon_end": agent.epsilon(),
            "steps_per_s": n / seconds,
            "seconds": seconds,
            "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        }
        _write_json(scores_path, scores)
        agent.next_ckpt = k + 1
        tmp = state_path + ".tmp"
        torch.save(agent.state_dict(), tmp)
        os.replace(tmp, state_path)
        print(f"{cfg.game} checkpoint {k} (step {agent.step}): greedy {scores[f'ckpt{k}']['mean']:.2f} over "
              f"{len(gs)} episodes, behaviour {scores[f'ckpt{k}']['behaviour_mean']}, {n / seconds:.0f} steps/s, "
              f"random {scores['random']['mean']:.2f}", flush=True)  # fmt: skip
    for k in range(cfg.checkpoints):
        assert checkpoint_exists(out, k), k
    return scores


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None, help="directory of the checkpoints (default data/minatar/GAME)")
    for f in fields(Config):
        flag = "--" + f.name.replace("_", "-")
        p.add_argument(flag, type=type(f.default), default=f.default, help=f"default {f.default}")
    args = vars(p.parse_args(argv))
    out = args.pop("out")
    cfg = Config(**args)
    cfg.game = normalise_game(cfg.game)
    train(cfg, out or os.path.join("data", "minatar", cfg.game))


if __name__ == "__main__":
    main()
