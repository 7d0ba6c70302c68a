"""One Atari run: data → Nature-DQN CNN policy → BC / NBCU / ISW-BC (/ DemoDICE / DWBC) → scores.

Reads top to bottom: the config, the network, the LightningModule, the method table,
``run``. Every method is the same module reducing its per-sample cross-entropy with
:func:`~lightning_iswbc.weighted_mean`; only the data and the callback differ:

- ``bc``: expert transitions only;
- ``nbcu``: the union, every weight 1;
- ``iswbc``: the union, weights from :class:`~lightning_iswbc.DiscriminatorCallback` on
  the policy's own 512-d features (shared backbone, gradient stopped), the action as a
  frozen random projection of its one-hot code, joint schedule, clipped weights;
- ``iswbc_cnn``: the same with a separate CNN discriminator (the paper's Figure 12 ablation);
- ``demodice`` / ``dwbc``: the package's ``DemoDICECallback`` / ``DWBCCallback`` on the
  policy's features (shared backbone), the action as the same random projection.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import lightning as L
import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from lightning_iswbc import (
    DemoDICECallback,
    Discriminator,
    DiscriminatorCallback,
    DWBCCallback,
    RandomProjectionEmbedding,
    batch_collate,
    weighted_mean,
)
from recipes.atari.envs import MAX_EPISODE_STEPS, evaluate
from recipes.atari.replay import ReplayData, SplitBatchSampler, load_setting

METHODS = ("bc", "nbcu", "iswbc", "iswbc_cnn", "demodice", "dwbc")


@dataclass
class Config:
    """One run's settings (defaults: the paper's, Appendix H.1.2 and the published code)."""

    game: str = "MsPacman"
    """Atari game (``ALE/<game>-v5``)."""
    data_dir: str = "runs/atari_data/MsPacman"
    """Directory with the replay checkpoints of ``game``."""
    setting: str = "full_replay"
    """``full_replay`` or ``noisy_expert`` (checkpoint ``noisy_ckpt``'s actions made uniform random)."""
    method: str = "iswbc"
    """One of :data:`METHODS`."""
    seed: int = 0
    first: int | None = 100_000
    """Transitions kept from the start of each checkpoint (the paper: 100k = 400k frames)."""
    expert_ckpt: int = 49
    supplementary_ckpts: tuple[int, ...] = (45, 46, 47, 48)
    noisy_ckpt: int = 45
    steps: int = 200_000
    """Gradient steps of the policy."""
    batch_size: int = 256
    """Union (or expert, for BC) samples per step; ISW-BC's discriminator also draws as many expert samples."""
    lr: float = 2.5e-4
    """Adam learning rate of the policy and of the discriminator."""
    iswbc_l2: float = 1e-4
    """L2 coefficient on the policy weights, in ISW-BC runs only (as the published code)."""
    hidden_sizes: tuple[int, ...] | None = None
    """Discriminator head widths; ``None``: ``()`` (depth 1) for full replay, ``(1024, 1024)`` for noisy expert."""
    clip_max: float = 5.0
    clip_min: float | None = None
    """Weights ``<= clip_min`` become 0; ``None``: 0 for full replay, 0.2 for noisy expert (the paper)."""
    eval_episodes: int = 10
    eval_max_steps: int = MAX_EPISODE_STEPS
    accelerator: str = "auto"
    num_workers: int = 0
    """Loader worker processes; on a GPU, a few keep the stacking off the training loop's critical path."""
    progress_bar: bool = False
    extra: dict = field(default_factory=dict)
    """Extra keyword arguments for the DemoDICE / DWBC callbacks."""


# --------------------------------------------------------------------------- network
class NatureCNN(nn.Module):
    """Nature-DQN torso: uint8 ``[n, 4, 84, 84]`` → 512 ReLU features.

    Frames arrive as uint8 (4× less to copy than float) and are normalised here, on
    whatever device the network is on.
    """

    def __init__(self, in_channels: int = 4) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(64 * 7 * 7, 512), nn.ReLU(),
        )  # fmt: skip

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs.float() / 255.0)


class AtariPolicy(L.LightningModule):
    """Softmax policy on the Nature CNN, trained by (weighted) cross-entropy.

    Provides ``features(obs)`` (shared-backbone discriminator) and ``log_prob(batch)`` (DWBC).
    """

    def __init__(self, num_actions: int, lr: float = 2.5e-4, l2: float = 0.0) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.encoder = NatureCNN()
        self.head = nn.Linear(512, num_actions)
        self.lr, self.l2 = lr, l2

    def features(self, obs: Tensor) -> Tensor:
        return self.encoder(obs)

    def forward(self, obs: Tensor) -> Tensor:
        return self.head(self.features(obs))

    def log_prob(self, batch: dict[str, Tensor]) -> Tensor:
        logp = torch.log_softmax(self(batch["obs"]), dim=1)
        return logp.gather(1, batch["action"].long().reshape(-1, 1)).squeeze(1)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        nll = -self.log_prob(batch)
        loss = weighted_mean(nll, batch)
        self.log("train/nll", nll.mean(), prog_bar=True)
        if self.l2 > 0:
            loss = loss + self.l2 * sum((p**2).sum() for p in self.parameters())
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.parameters(), lr=self.lr)


# --------------------------------------------------------------------------- methods
def weighting_callback(cfg: Config, data: ReplayData) -> L.Callback | None:
    """The callback that makes ``cfg.method`` out of the plain module (``None`` for BC/NBCU)."""
    noisy = cfg.setting == "noisy_expert"
    hidden = cfg.hidden_sizes if cfg.hidden_sizes is not None else ((1024, 1024) if noisy else ())
    clip_min = cfg.clip_min if cfg.clip_min is not None else (0.2 if noisy else 0.0)
    common = dict(input_key="obs", target_key="action", batch_size=cfg.batch_size, seed=cfg.seed)
    if cfg.method == "iswbc":
        return DiscriminatorCallback(
            data.expert, data.union, **common, target_embedding="random_projection", num_classes=data.num_actions,
            embedding_dim=512, hidden_sizes=hidden, shared_backbone=True, schedule="joint", estimator="paper",
            clip_max=cfg.clip_max, clip_min=clip_min, optimizer_kwargs={"lr": cfg.lr},
        )  # fmt: skip
    if cfg.method == "iswbc_cnn":
        torch.manual_seed(cfg.seed + 1)
        disc = Discriminator(512, RandomProjectionEmbedding(data.num_actions, 512, seed=cfg.seed), hidden, encoder=NatureCNN())
        return DiscriminatorCallback(
            data.expert, data.union, **common, discriminator=disc, schedule="joint", estimator="paper",
            clip_max=cfg.clip_max, clip_min=clip_min, optimizer_kwargs={"lr": cfg.lr},
        )  # fmt: skip
    if cfg.method == "demodice":
        # Cost network and ν on the policy's features (shared backbone), as the paper extends
        # DemoDICE to the CNN; s0 = the first stack of every episode in the union.
        s0 = data.union.all.__getitems__(data.union.all.initial_indices())["obs"]
        return DemoDICECallback(
            data.expert, data.union, **common, target_embedding="random_projection", num_classes=data.num_actions,
            embedding_dim=512, hidden_sizes=hidden, shared_backbone=True, init_key=None, initial_states=s0,
            optimizer_kwargs={"lr": cfg.lr}, **cfg.extra,
        )  # fmt: skip
    if cfg.method == "dwbc":
        return DWBCCallback(
            data.expert, data.union, **common, target_embedding="random_projection", num_classes=data.num_actions,
            embedding_dim=512, shared_backbone=True, **cfg.extra,
        )  # fmt: skip
    return None


def train_loader(cfg: Config, data: ReplayData) -> DataLoader:
    """BC draws expert transitions; the others draw union batches split evenly across buffers."""
    if cfg.method == "bc":
        ds, ranges = data.expert, [(0, len(data.expert))]
    else:
        ds, ranges = data.union, data.union.buffer_ranges
    sampler = SplitBatchSampler(ranges, cfg.batch_size, num_batches=cfg.steps, seed=cfg.seed)
    return DataLoader(
        ds, batch_sampler=sampler, collate_fn=batch_collate, num_workers=cfg.num_workers,
        pin_memory=torch.cuda.is_available(), persistent_workers=cfg.num_workers > 0,
    )  # fmt: skip


def run(cfg: Config) -> dict:
    """Train one policy and evaluate it; returns the row of ``results.csv``."""
    if cfg.method not in METHODS:
        raise ValueError(f"`method` should be one of {METHODS}, got {cfg.method!r}")
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    data = load_setting(
        cfg.data_dir, cfg.setting, expert_ckpt=cfg.expert_ckpt, supplementary_ckpts=cfg.supplementary_ckpts,
        first=cfg.first, noisy_ckpt=cfg.noisy_ckpt, seed=cfg.seed, with_next=cfg.method == "demodice",
    )  # fmt: skip
    from recipes.atari.envs import num_actions

    n_act = num_actions(cfg.game)
    if data.num_actions > n_act:
        raise ValueError(f"the data holds action {data.num_actions - 1} but {cfg.game} has {n_act} actions")
    data.num_actions = n_act
    policy = AtariPolicy(n_act, lr=cfg.lr, l2=cfg.iswbc_l2 if cfg.method.startswith("iswbc") else 0.0)
    cb = weighting_callback(cfg, data)
    trainer = L.Trainer(
        max_steps=cfg.steps, accelerator=cfg.accelerator, devices=1, logger=False, enable_checkpointing=False,
        enable_progress_bar=cfg.progress_bar, enable_model_summary=False, callbacks=[cb] if cb else [],
    )  # fmt: skip
    t0 = time.perf_counter()
    trainer.fit(policy, train_loader(cfg, data))
    train_s = time.perf_counter() - t0
    scores = evaluate(policy, cfg.game, episodes=cfg.eval_episodes, max_steps=cfg.eval_max_steps, seed=10_000 + cfg.seed)
    row = {
        "game": cfg.game, "setting": cfg.setting, "method": cfg.method, "seed": cfg.seed, "steps": cfg.steps,
        "batch_size": cfg.batch_size, "first": "" if cfg.first is None else cfg.first,
        "eval_max_steps": cfg.eval_max_steps, "score": float(np.mean(scores)), "episodes": len(scores),
        "train_s": round(train_s, 2), "steps_per_s": round(cfg.steps / train_s, 3),
    }  # fmt: skip
    if cb is not None and hasattr(cb, "weight_metrics"):
        row.update({k: round(v, 4) for k, v in cb.weight_metrics().items()})
    return row
