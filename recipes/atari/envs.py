"""Atari environments with the paper's preprocessing, and greedy evaluation.

Dopamine's protocol (the paper's Appendix H.1.2): sticky actions with probability 0.25,
frame skip 4 (max over the last two frames), grayscale, 84×84, a stack of 4, no no-op
starts, full episodes (no end on life loss), minimal action set. Frames before the
start of an episode are zeros in the stack, as in the replay buffers.
"""

from __future__ import annotations

import numpy as np
import torch

GAMES = ("Alien", "MsPacman", "Phoenix", "Qbert", "SpaceInvaders")
# Agent steps per evaluation episode at most (27k agent steps = 108k frames = 30 minutes).
MAX_EPISODE_STEPS = 27_000


def make_env(game: str, *, seed: int = 0, stack: bool = True, sticky: float = 0.25):
    """``ALE/<game>-v5`` with Dopamine-style preprocessing; ``stack=False`` gives single frames."""
    import ale_py
    import gymnasium as gym
    from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

    gym.register_envs(ale_py)
    env = gym.make(f"ALE/{game}-v5", frameskip=1, repeat_action_probability=sticky, full_action_space=False)
    env = AtariPreprocessing(env, noop_max=0, frame_skip=4, screen_size=84, grayscale_obs=True, terminal_on_life_loss=False)
    if stack:
        env = FrameStackObservation(env, 4, padding_type="zero")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def num_actions(game: str) -> int:
    """Size of the game's minimal action set."""
    env = make_env(game, stack=False)
    n = int(env.action_space.n)
    env.close()
    return n


@torch.no_grad()
def evaluate(
    policy: torch.nn.Module, game: str, *, episodes: int = 10, max_steps: int = MAX_EPISODE_STEPS, seed: int = 0
) -> list[float]:
    """Raw game scores of ``policy`` acting greedily (argmax of its logits), one per episode.

    ``policy(obs)`` takes ``uint8 [n, 4, 84, 84]`` and returns logits ``[n, actions]``.
    Episodes are cut at ``max_steps`` agent steps.
    """
    device = next(policy.parameters()).device
    was_training = policy.training
    policy.eval()
    scores = []
    env = make_env(game, seed=seed)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        total, done, t = 0.0, False, 0
        while not done and t < max_steps:
            x = torch.as_tensor(np.asarray(obs), device=device).unsqueeze(0)
            action = int(policy(x).argmax(dim=1))
            obs, r, term, trunc, _ = env.step(action)
            total += float(r)
            done = term or trunc
            t += 1
        scores.append(total)
    env.close()
    policy.train(was_training)
    return scores


def random_scores(game: str, *, episodes: int = 10, max_steps: int = MAX_EPISODE_STEPS, seed: int = 0) -> list[float]:
    """Scores of the uniform random policy (the 0% of normalised scores)."""
    env = make_env(game, seed=seed, stack=False)
    rng = np.random.default_rng(seed)
    out = []
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        total, done, t = 0.0, False, 0
        while not done and t < max_steps:
            _, r, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            total += float(r)
            done = term or trunc
            t += 1
        out.append(total)
    env.close()
    return out


def normalised_score(score: float, random: float, expert: float) -> float:
    """``(score - random) / (expert - random)``: 0 is random, 1 is the expert (Table 3's Avg)."""
    return (score - random) / (expert - random)
