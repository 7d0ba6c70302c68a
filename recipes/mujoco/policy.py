"""The learner: a tanh-squashed Gaussian MLP policy as a LightningModule, and its evaluation.

One module serves every method: it reduces its per-sample negative log-likelihood with
:func:`lightning_iswbc.weighted_mean`, so it is BC on expert data, NBCU on the union,
ISW-BC / DemoDICE / DWBC with their weighting callbacks. ``log_prob(batch)`` is what
DWBC's callback reads.

Numerics follow the published ISW-BC code: mean clipped to [-7, 7], log-std to [-5, 2],
target actions clamped to ±(1 - 1e-6) before ``atanh``, and the log-determinant of tanh
written as ``2 (log 2 - u - softplus(-2u))``, which is exact and stable for large |u|.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lightning_iswbc import weighted_mean

MEAN_CLIP = 7.0
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
ACTION_EPS = 1e-6


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """ReLU MLP with the given layer sizes (no activation after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers += [nn.Linear(sizes[i], sizes[i + 1]), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def normal_log_prob(x: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """Per-dimension log-density of ``N(mean, exp(log_std)^2)`` at ``x``."""
    return -0.5 * ((x - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)


class TanhGaussian(nn.Module):
    """``a = tanh(u)``, ``u ~ N(mean(s), diag(std(s)^2))``; one trunk, two linear heads."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.trunk = nn.Sequential(mlp([obs_dim, *hidden]), nn.ReLU())
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        h = self.trunk(obs)
        return self.mean(h).clamp(-MEAN_CLIP, MEAN_CLIP), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)

    def log_prob(self, obs: Tensor, action: Tensor) -> Tensor:
        """Per-sample ``log π(a|s)`` ``[n]`` of actions in [-1, 1]."""
        mean, log_std = self(obs)
        a = action.clamp(-1 + ACTION_EPS, 1 - ACTION_EPS)
        u = torch.atanh(a)
        gauss = normal_log_prob(u, mean, log_std)
        log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return (gauss - log_det).sum(-1)

    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        """Deterministic action ``tanh(mean)``."""
        return torch.tanh(self(obs)[0])


class BoundedGaussian(TanhGaussian):
    """``a ~ N(tanh(m(s)), diag(std(s)^2))`` on the action itself: the mean is squashed, the
    density is not, so an action at the bound ±1 is an ordinary target (no ``atanh``, whose
    residuals grow without bound as an action nears ±1) and the deterministic action is
    ``tanh(m(s))`` as for :class:`TanhGaussian`."""

    def log_prob(self, obs: Tensor, action: Tensor) -> Tensor:
        mean, log_std = self(obs)
        return normal_log_prob(action, torch.tanh(mean), log_std).sum(-1)


POLICIES = {"tanh_gaussian": TanhGaussian, "bounded_gaussian": BoundedGaussian}


class PolicyModule(L.LightningModule):
    """Weighted maximum likelihood of a :class:`TanhGaussian` (default) or :class:`BoundedGaussian` policy.

    Training batches hold states already normalised with the supplementary statistics;
    ``obs_mean``/``obs_std`` are kept as buffers so the module acts on raw states.

    Args:
        obs_dim: state dimension.
        act_dim: action dimension.
        obs_mean: mean used to normalise states (supplementary data).
        obs_std: std used to normalise states (+1e-3).
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        hidden: hidden layer widths.
        action_low / action_high: the environment's action box when it is not [-1, 1] (the
            training actions are then rescaled to [-1, 1]; :meth:`act` maps back).
        policy: ``"tanh_gaussian"`` (the published code's) or ``"bounded_gaussian"``.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
        lr: float = 3e-4,
        weight_decay: float = 0.0,
        hidden: Sequence[int] = (256, 256),
        action_low: np.ndarray | None = None,
        action_high: np.ndarray | None = None,
        policy: str = "tanh_gaussian",
    ) -> None:
        super().__init__()
        if policy not in POLICIES:
            raise ValueError(f"`policy` should be one of {tuple(POLICIES)}, got {policy!r}")
        self.policy = POLICIES[policy](obs_dim, act_dim, hidden)
        self.lr, self.weight_decay = lr, weight_decay
        self.register_buffer(
            "obs_mean", torch.as_tensor(np.zeros(obs_dim) if obs_mean is None else obs_mean, dtype=torch.float32)
        )
        self.register_buffer("obs_std", torch.as_tensor(np.ones(obs_dim) if obs_std is None else obs_std, dtype=torch.float32))
        self.rescaled = action_low is not None or action_high is not None
        low = -np.ones(act_dim) if action_low is None else action_low
        high = np.ones(act_dim) if action_high is None else action_high
        self.register_buffer("action_low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("action_high", torch.as_tensor(high, dtype=torch.float32))

    def log_prob(self, batch: Mapping[str, Any]) -> Tensor:
        """Per-sample log-likelihood of the batch's actions (DWBC reads it)."""
        return self.policy.log_prob(batch["obs"], batch["action"])

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        loss = weighted_mean(-self.log_prob(batch), batch)
        # Summed here and logged once per epoch: a `self.log` call every step costs a
        # measurable share of a ~2 ms step (profiled: milliseconds per call on this CPU).
        self._nll_sum = self._nll_sum + loss.detach()
        self._nll_count += 1
        return loss

    def on_train_epoch_start(self) -> None:
        self._nll_sum, self._nll_count = torch.zeros((), device=self.device), 0

    def on_train_epoch_end(self) -> None:
        if self._nll_count:
            self.log("train/nll", self._nll_sum / self._nll_count, batch_size=1)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.parameters(), lr=self.lr, weight_decay=self.weight_decay)

    @torch.no_grad()
    def act(self, raw_obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for raw (unnormalised) states ``[n, d]``."""
        x = (torch.as_tensor(raw_obs, dtype=torch.float32, device=self.device) - self.obs_mean) / self.obs_std
        unit = self.policy.act(x)  # in [-1, 1]
        if self.rescaled:
            unit = self.action_low + (unit + 1) * 0.5 * (self.action_high - self.action_low)
        return unit.cpu().numpy()


def evaluate(env_id: str, act, n_episodes: int, seed: int, stats: dict[str, float] | None = None) -> np.ndarray:
    """Returns of ``act([n, d] raw states) -> [n, a]`` over ``n_episodes`` episodes run side by
    side (one batched forward per step), episode ``i`` reset with ``seed + i``.

    If ``stats`` is a dict, it receives ``action_sq`` (the mean over all steps of ``|a|²``, the
    size of the actions the policy plays) and ``length`` (the mean episode length)."""
    envs = [gym.make(env_id) for _ in range(n_episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    total, live = np.zeros(n_episodes), np.ones(n_episodes, bool)
    lengths, action_sq = np.zeros(n_episodes), 0.0
    while live.any():
        idx = np.flatnonzero(live)
        actions = act(obs[idx])
        action_sq += float(np.square(actions).sum())
        for j, i in enumerate(idx):
            o, r, term, trunc, _ = envs[i].step(actions[j])
            obs[i], total[i], lengths[i] = o, total[i] + r, lengths[i] + 1
            live[i] = not (term or trunc)
    for e in envs:
        e.close()
    if stats is not None:
        stats.update(action_sq=action_sq / lengths.sum(), length=float(lengths.mean()))
    return total


class EvalCallback(L.Callback):
    """Evaluates the deterministic policy every ``every_n_steps`` training steps.

    Attributes:
        history: list of ``(step, mean_return, returns)``.
        stats: per evaluation, ``evaluate``'s ``action_sq`` and ``length``.
        eval_seconds: wall time spent evaluating (excluded from training speed).
    """

    def __init__(self, env_id: str, every_n_steps: int, n_episodes: int = 10, seed: int = 2021) -> None:
        self.env_id, self.every_n_steps, self.n_episodes, self.seed = env_id, every_n_steps, n_episodes, seed
        self.history: list[tuple[int, float, list[float]]] = []
        self.stats: list[dict[str, float]] = []
        self.eval_seconds = 0.0

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        step = trainer.global_step
        if step % self.every_n_steps == 0 or step == trainer.max_steps:
            if self.history and self.history[-1][0] == step:
                return
            t0 = time.perf_counter()
            stats: dict[str, float] = {}
            rets = evaluate(self.env_id, pl_module.act, self.n_episodes, self.seed, stats)
            self.stats.append(stats)
            self.eval_seconds += time.perf_counter() - t0
            self.history.append((step, float(rets.mean()), rets.tolist()))
            pl_module.log("eval/return", float(rets.mean()), on_step=True, on_epoch=False, batch_size=1)
            for logger in trainer.loggers:  # every evaluation, whatever the Trainer's logging interval
                logger.log_metrics({"eval/return": float(rets.mean()), "eval/length": stats["length"]}, step=step)
