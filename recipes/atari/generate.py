"""Make replay data here: a lookahead-search expert and weaker sources, in the DQN Replay format.

No trained DQN agent or replay checkpoint can be downloaded on these machines, so the
checkpoints are made by policies that need no training:

- checkpoint 49 (the expert): at every step, for each action of the minimal set, restore
  the cloned emulator state, play that action then ``depth - 1`` random actions, score the
  reward gathered minus ``life_penalty`` per lost life; play the best action. Ties go to
  the previous action when it is among the best, else to the lowest index (:func:`pick`):
  many actions are equivalent at most steps (in MsPacman UP and UPRIGHT both move up a
  corridor), and breaking those ties at random made the labels unpredictable from the
  frames: BC's cross-entropy stayed at ln 9 and its accuracy at chance on such data;
- checkpoints 45..48 (stand-ins for the earlier replay buffers): the same search made
  weaker by a shallower depth and ε-greedy random actions.

Each checkpoint is written when complete, so an interrupted run resumes where it stopped
(``scores.json`` keeps each source's episode scores; only finished episodes count).

Usage::

    nice -n 10 python -m recipes.atari.generate --games MsPacman --transitions 3000 --out data/atari
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from recipes.atari.envs import make_env, random_scores
from recipes.atari.replay import checkpoint_exists, write_checkpoint


@dataclass
class Source:
    """One data source: a lookahead search of ``depth`` agent steps, ε-greedy."""

    ckpt: int
    depth: int
    epsilon: float


# Expert first; weaker sources stand in for the earlier DQN checkpoints 45..48.
SOURCES = (
    Source(49, depth=10, epsilon=0.0),
    Source(48, depth=8, epsilon=0.05),
    Source(47, depth=5, epsilon=0.1),
    Source(46, depth=3, epsilon=0.2),
    Source(45, depth=2, epsilon=0.3),
)


def pick(values: np.ndarray, previous: int | None) -> int:
    """The best action of ``values``; ties go to ``previous`` if it is among the best, else to
    the lowest index (deterministic, so that a policy can learn the choice from the frames)."""
    best = np.flatnonzero(values == values.max())
    if previous is not None and previous in best:
        return int(previous)
    return int(best[0])


def _search(
    env, depth: int, rng: np.random.Generator, life_penalty: float, previous: int | None = None, frame_skip: int = 4
) -> int:
    """Index of the best action by one random rollout per action from the current state."""
    base = env.unwrapped
    ale, actions = base.ale, base._action_set
    state = ale.cloneState()
    lives0 = ale.lives()
    values = np.zeros(len(actions))
    for a in range(len(actions)):
        ale.restoreState(state)
        total = 0.0
        for step in range(depth):
            act = actions[a] if step == 0 else actions[int(rng.integers(len(actions)))]
            for _ in range(frame_skip):
                total += ale.act(act)
            if ale.game_over():
                break
        values[a] = total - life_penalty * (lives0 - ale.lives())
    ale.restoreState(state)
    return pick(values, previous)


def generate_source(game: str, source: Source, transitions: int, *, seed: int = 0, life_penalty: float = 100.0) -> dict:
    """Play ``transitions`` steps with ``source``; arrays in replay layout and episode scores."""
    env = make_env(game, seed=seed, stack=False)
    rng = np.random.default_rng([seed, source.ckpt])
    frame, _ = env.reset(seed=seed)
    obs, act, rew, term, scores = [], [], [], [], []
    total, a = 0.0, None
    for _ in range(transitions):
        if rng.random() < source.epsilon:
            a = int(rng.integers(env.action_space.n))
        else:
            a = _search(env, source.depth, rng, life_penalty, previous=a)
        nxt, r, terminated, truncated, _ = env.step(a)
        obs.append(frame)
        act.append(a)
        rew.append(r)
        term.append(terminated or truncated)
        total += float(r)
        frame = nxt
        if terminated or truncated:
            scores.append(total)
            total = 0.0
            frame, _ = env.reset()
            a = None
    env.close()
    # An unfinished last episode is stored but not scored.
    return {
        "observation": np.stack(obs).astype(np.uint8),
        "action": np.asarray(act, np.int32),
        "reward": np.asarray(rew, np.float32),
        "terminal": np.asarray(term, np.uint8),
        "scores": scores,
        "partial_score": total,
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--games", default="MsPacman", help="comma-separated game names")
    p.add_argument("--transitions", type=int, default=3000, help="transitions per checkpoint")
    p.add_argument("--random-episodes", type=int, default=10, help="episodes of the random policy to score")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="data/atari")
    args = p.parse_args(argv)
    for game in args.games.split(","):
        directory = os.path.join(args.out, game)
        os.makedirs(directory, exist_ok=True)
        path = os.path.join(directory, "scores.json")
        scores = {}
        if os.path.exists(path):
            with open(path) as f:
                scores = json.load(f)
        if "random" not in scores:
            s = random_scores(game, episodes=args.random_episodes, seed=args.seed)
            scores["random"] = {"scores": s, "mean": float(np.mean(s))}
        for src in SOURCES:
            key = f"ckpt{src.ckpt}"
            if checkpoint_exists(directory, src.ckpt) and key in scores:
                continue
            t0 = time.time()
            d = generate_source(game, src, args.transitions, seed=args.seed)
            write_checkpoint(directory, src.ckpt, d["observation"], d["action"], d["reward"], d["terminal"])
            mean = float(np.mean(d["scores"])) if d["scores"] else None
            scores[key] = {
                **asdict(src),
                "scores": d["scores"],
                "mean": mean,
                "partial_score": d["partial_score"],
                "transitions": args.transitions,
                "steps_per_s": args.transitions / (time.time() - t0),
            }
            with open(path + ".tmp", "w") as f:
                json.dump(scores, f, indent=1)
            os.replace(path + ".tmp", path)
            print(
                f"{game} ckpt {src.ckpt}: mean score {mean} over {len(d['scores'])} episodes, "
                f"{scores[key]['steps_per_s']:.1f} steps/s",
                flush=True,
            )
        with open(path + ".tmp", "w") as f:
            json.dump(scores, f, indent=1)
        os.replace(path + ".tmp", path)


if __name__ == "__main__":
    main()
