"""One Atari run: data → CNN policy → BC / NBCU / ISW-BC (/ DemoDICE / DWBC / oracle) → scores.

Reads top to bottom: the config, the network, the LightningModule, the method table,
``run``. Every method is the same module reducing its per-sample cross-entropy with
:func:`~lightning_iswbc.weighted_mean`; only the data and the callback differ:

- ``bc``: expert transitions only;
- ``nbcu``: the union, every weight 1;
- ``iswbc_paper``: the union, weights from :class:`~lightning_iswbc.DiscriminatorCallback` with
  the paper's discriminator on the policy's own 512-d features (shared backbone, gradient
  stopped), the action as a frozen random projection of its one-hot code, joint schedule,
  clipped weights;
- ``iswbc_paper_cnn``: the same with a separate CNN discriminator (the paper's Figure 12 ablation);
- ``iswbc``: the union, weights from the factorised label ratio on the flattened frames (the
  library's label ratio without its input-shift test and selection; ``--estimator``), fitted
  before training;
- ``demodice`` / ``dwbc``: the package's ``DemoDICECallback`` / ``DWBCCallback`` on the
  policy's features (shared backbone), the action as the same random projection;
- ``oracle`` (noisy expert only): NBCU on the clean buffers, the corrupted checkpoint left out.

One run by hand (``--help`` lists every field of :class:`Config`; the run's JSON, its
``config.yaml`` and its logs go to ``--out``, default ``runs/atari_train``)::

    python -m recipes.atari.train --game MsPacman --data-dir runs/atari_data/MsPacman --setting noisy_expert --steps 2000

Two suites share all of it (``Config.suite``):

- ``ale``: ``ALE/<Game>-v5`` frames, stacks of 4 ``uint8 [4, 84, 84]`` (/255 on the device),
  the Nature-DQN CNN (512-d features), greedy evaluation in :mod:`recipes.atari.envs`;
- ``minatar``: MinAtar replay made by :mod:`recipes.atari.minatar`, states ``uint8 [C, 10, 10]``
  of 0/1 read with ``stack=1``, **MinAtar's own network** (conv 16 3x3 stride 1, ReLU, FC 128,
  ReLU: 128-d features; the DQN's torso, not a scaled-down Nature CNN), actions indices into
  the game's minimal action set, greedy evaluation in MinAtar (sticky actions 0.1, as the DQN
  was scored), expert = the last checkpoint, supplementary = the earlier ones.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from lightning_iswbc import (
    DWBC,
    DemoDICE,
    Discriminator,
    OneHotEmbedding,
    PaperDiscriminator,
    RandomProjectionEmbedding,
    WeightingCallback,
    batch_collate,
    weighted_mean,
)
from recipes.atari.envs import MAX_EPISODE_STEPS, evaluate
from recipes.atari.replay import STACK, ReplayData, SplitBatchSampler, load_setting
from recipes.common.grid import run_single
from recipes.common.loggers import finish, make_logger
from recipes.common.methods import make_weighting

METHODS = ("bc", "nbcu", "iswbc_paper", "iswbc_paper_cnn", "iswbc", "demodice", "dwbc", "oracle")
SUITES = ("ale", "minatar")


@dataclass
class Config:
    """One run's settings (defaults: the paper's, Appendix H.1.2 and the published code)."""

    game: str = "MsPacman"
    """Atari game (``ALE/<game>-v5``), or a MinAtar game (``breakout``, ...) with ``suite="minatar"``."""
    suite: str = "ale"
    """``ale`` (84x84 frames, stacks of 4, Nature CNN) or ``minatar`` (10x10xC states, stack 1, MinAtar's CNN)."""
    data_dir: str = "runs/atari_data/MsPacman"
    """Directory with the replay checkpoints of ``game``."""
    setting: str = "full_replay"
    """``full_replay`` or ``noisy_expert`` (checkpoint ``noisy_ckpt``'s actions made uniform random)."""
    method: str = "iswbc"
    """One of :data:`METHODS` (``oracle``: noisy expert only)."""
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
    """Discriminator head widths; ``None``: ``()`` (depth 1) for full replay; for noisy expert ``(1024, 1024)``
    (ALE, the paper's) or ``(256, 256)`` (MinAtar: scaled by its 128-d features against the Nature CNN's 512)."""
    clip_max: float = 5.0
    clip_min: float | None = None
    """Weights ``<= clip_min`` become 0; ``None``: 0 for full replay, 0.2 for noisy expert (the paper)."""
    eval_episodes: int = 10
    eval_max_steps: int = MAX_EPISODE_STEPS
    accelerator: str = "auto"
    num_workers: int = 0
    """Loader worker processes; on a GPU, a few keep the stacking off the training loop's critical path."""
    progress_bar: bool = False
    """Lightning's progress bar for this run."""
    extra: dict = field(default_factory=dict)
    """Extra keyword arguments for DemoDICE's / DWBC's rule (``DemoDICE(...)``, ``DWBC(...)``)."""
    estimator: str = "factorised"
    """``iswbc``: the cross-fitted ratio estimator on the flattened frames, with options as
    ``make_estimator`` reads them (``factorised@steps=200@rounds=1``); the default is the
    factorised label ratio (classifier heads, label-noise channel), with which the tables were
    measured; ``auto`` would add the held-out selection among it, BC and its mixture with NBCU."""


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


class MinAtarCNN(nn.Module):
    """MinAtar's DQN torso (Young & Tian, 2019): ``uint8 [n, C, 10, 10]`` of 0/1 → 128 ReLU features.

    One conv layer of 16 3x3 filters, stride 1, ReLU, a fully connected layer of 128 ReLU
    units: :class:`recipes.atari.minatar.QNetwork` without its Q head. The 0/1 frames are
    used as they are (no /255).
    """

    out_dim = 128

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, 16, 3, stride=1), nn.ReLU(), nn.Flatten(), nn.Linear(16 * 8 * 8, 128), nn.ReLU(),
        )  # fmt: skip

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs.float())


def make_encoder(suite: str = "ale", in_channels: int = 4) -> nn.Module:
    """The policy's torso for ``suite``: the Nature CNN (ALE) or MinAtar's CNN."""
    if suite == "ale":
        return NatureCNN(in_channels)
    if suite == "minatar":
        return MinAtarCNN(in_channels)
    raise ValueError(f"`suite` should be one of {SUITES}, got {suite!r}")


def feature_dim(suite: str) -> int:
    return 512 if suite == "ale" else MinAtarCNN.out_dim


class AtariPolicy(L.LightningModule):
    """Softmax policy on the suite's CNN, trained by (weighted) cross-entropy.

    Provides ``features(obs)`` (shared-backbone discriminator) and ``log_prob(batch)`` (DWBC).
    ``suite="ale"`` (default): the Nature CNN on ``[n, 4, 84, 84]``; ``suite="minatar"``:
    MinAtar's CNN on ``[n, in_channels, 10, 10]``.
    """

    def __init__(self, num_actions: int, lr: float = 2.5e-4, l2: float = 0.0, suite: str = "ale", in_channels: int = 4) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.encoder = make_encoder(suite, in_channels)
        self.head = nn.Linear(feature_dim(suite), num_actions)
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
def weighting_callback(cfg: Config, data: ReplayData) -> WeightingCallback | None:
    """The callback that makes ``cfg.method`` out of the plain module (``None`` for BC/NBCU/oracle)."""
    noisy = cfg.setting == "noisy_expert"
    # The action's random projection and the noisy-setting head are sized by the policy's features:
    # the paper's 512 and (1024, 1024) on the Nature CNN's 512, a quarter of that on MinAtar's 128.
    emb = feature_dim(cfg.suite)
    hidden = cfg.hidden_sizes if cfg.hidden_sizes is not None else ((2 * emb, 2 * emb) if noisy else ())
    clip_min = cfg.clip_min if cfg.clip_min is not None else (0.2 if noisy else 0.0)
    projection = RandomProjectionEmbedding(data.num_actions, emb, seed=cfg.seed)
    method, features = cfg.method, {"target_embedding": projection, "shared_backbone": True}
    paper = {"schedule": "joint", "postprocess": {"clip_max": cfg.clip_max, "clip_min": clip_min}}
    if method == "iswbc_paper":
        paper |= {"estimator": PaperDiscriminator(hidden_sizes=hidden, optimizer_kwargs={"lr": cfg.lr}), **features}
    elif method == "iswbc_paper_cnn":  # the paper's estimator on a separate CNN of its own
        torch.manual_seed(cfg.seed + 1)
        disc = Discriminator(feature_dim(cfg.suite), projection, hidden, encoder=make_encoder(cfg.suite, in_channels(data)))
        paper["estimator"], method = PaperDiscriminator(network=disc, optimizer_kwargs={"lr": cfg.lr}), "iswbc_paper"
    demodice = dwbc = None
    if method == "demodice":
        # Cost network and ν on the policy's features (shared backbone), as the paper extends
        # DemoDICE to the CNN; s0 = the first stack of every episode in the union.
        s0 = data.union.all.__getitems__(data.union.all.initial_indices())["obs"]
        rule = DemoDICE(hidden_sizes=hidden, init_key=None, initial_states=s0, optimizer_kwargs={"lr": cfg.lr}, **cfg.extra)
        demodice = {"rule": rule, **features}
    elif method == "dwbc":
        dwbc = {"rule": DWBC(**cfg.extra), **features}
    return make_weighting(
        method, data.expert, data.union, input_key="obs", target_key="action", seed=cfg.seed,
        iswbc={"estimator": cfg.estimator, "target_embedding": OneHotEmbedding(data.num_actions),
               "postprocess": {"clip_max": cfg.clip_max}},
        iswbc_paper=paper, demodice=demodice, dwbc=dwbc,
    )  # fmt: skip


def in_channels(data: ReplayData) -> int:
    """Channels of one state: ``stack * C`` (4 for ALE, MinAtar's ``C`` with ``stack=1``)."""
    frames = data.union.all.frames
    return data.union.all.stack * (frames.shape[1] if frames.ndim == 4 else 1)


def train_loader(cfg: Config, data: ReplayData) -> DataLoader:
    """BC draws expert transitions; the others (oracle included) draw union batches split evenly across buffers."""
    if cfg.method == "bc":
        ds, ranges = data.expert, [(0, len(data.expert))]
    else:
        ds, ranges = data.union, data.union.buffer_ranges
    sampler = SplitBatchSampler(ranges, cfg.batch_size, num_batches=cfg.steps, seed=cfg.seed)
    return DataLoader(
        ds, batch_sampler=sampler, collate_fn=batch_collate, num_workers=cfg.num_workers,
        pin_memory=torch.cuda.is_available(), persistent_workers=cfg.num_workers > 0,
    )  # fmt: skip


def load_data(cfg: Config) -> ReplayData:
    """``cfg``'s setting; for ``oracle``, the noisy setting's clean buffers only (its noisy checkpoint dropped)."""
    supp = tuple(cfg.supplementary_ckpts)
    setting = cfg.setting
    if cfg.method == "oracle":
        if cfg.setting != "noisy_expert":
            raise ValueError("`method='oracle'` is NBCU on the clean buffers of the noisy expert setting; "
                             f"with setting={cfg.setting!r} every buffer is clean and it is `nbcu`")  # fmt: skip
        if cfg.noisy_ckpt not in supp:
            raise ValueError(f"`noisy_ckpt` {cfg.noisy_ckpt} should be one of the supplementary checkpoints {list(supp)}")
        supp, setting = tuple(c for c in supp if c != cfg.noisy_ckpt), "full_replay"
        if not supp:
            raise ValueError("the oracle needs a clean supplementary checkpoint beside the noisy one")
    return load_setting(
        cfg.data_dir, setting, expert_ckpt=cfg.expert_ckpt, supplementary_ckpts=supp, first=cfg.first,
        noisy_ckpt=cfg.noisy_ckpt, seed=cfg.seed, with_next=cfg.method == "demodice",
        stack=1 if cfg.suite == "minatar" else STACK,
    )  # fmt: skip


def game_actions(cfg: Config) -> int:
    """Size of the game's minimal action set (what the data's actions index)."""
    if cfg.suite == "minatar":
        from recipes.atari.minatar import num_actions
    else:
        from recipes.atari.envs import num_actions
    return num_actions(cfg.game)


def evaluate_policy(policy: nn.Module, cfg: Config) -> list[float]:
    """Greedy episodes of ``policy`` in the suite's environment, seeded by ``cfg.seed``."""
    if cfg.suite == "minatar":
        from recipes.atari.minatar import evaluate as evaluate_minatar

        return evaluate_minatar(policy, cfg.game, episodes=cfg.eval_episodes, max_steps=cfg.eval_max_steps,
                                seed=10_000 + cfg.seed)  # fmt: skip
    return evaluate(policy, cfg.game, episodes=cfg.eval_episodes, max_steps=cfg.eval_max_steps, seed=10_000 + cfg.seed)


def run_name(cfg: Config) -> str:
    """``<game>_<setting>_<method>_s<seed>``: the run's result file and its logger's version."""
    return f"{cfg.game}_{cfg.setting}_{cfg.method}_s{cfg.seed}"


def run(cfg: Config, logger: str = "none", log_dir: str | Path = "") -> dict:
    """Train one policy and evaluate it; returns the row of ``results.csv``.

    ``logger`` (``csv``, ``tensorboard``, ``wandb``, ``none``) receives the callback's metrics, the
    policy's ``train/nll``, the evaluation score and the weight histogram, under
    ``log_dir/atari/<run_name>``."""
    if cfg.method not in METHODS:
        raise ValueError(f"`method` should be one of {METHODS}, got {cfg.method!r}")
    if cfg.suite not in SUITES:
        raise ValueError(f"`suite` should be one of {SUITES}, got {cfg.suite!r}")
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    data = load_data(cfg)
    n_act = game_actions(cfg)
    if data.num_actions > n_act:
        raise ValueError(f"the data holds action {data.num_actions - 1} but {cfg.game} has {n_act} actions")
    data.num_actions = n_act
    policy = AtariPolicy(n_act, lr=cfg.lr, l2=cfg.iswbc_l2 if cfg.method.startswith("iswbc") else 0.0, suite=cfg.suite,
                         in_channels=in_channels(data))  # fmt: skip
    cb = weighting_callback(cfg, data)
    log = make_logger(logger, log_dir, name="atari", version=run_name(cfg))
    trainer = L.Trainer(
        max_steps=cfg.steps, accelerator=cfg.accelerator, devices=1, logger=log, enable_checkpointing=False,
        enable_progress_bar=cfg.progress_bar, enable_model_summary=False, callbacks=[cb] if cb else [],
    )  # fmt: skip
    t0 = time.perf_counter()
    trainer.fit(policy, train_loader(cfg, data))
    train_s = time.perf_counter() - t0
    scores = evaluate_policy(policy, cfg)
    row = {
        "game": cfg.game, "setting": cfg.setting, "method": cfg.method, "seed": cfg.seed, "steps": cfg.steps,
        "batch_size": cfg.batch_size, "first": "" if cfg.first is None else cfg.first,
        "eval_max_steps": cfg.eval_max_steps, "score": float(np.mean(scores)), "episodes": len(scores),
        "train_s": round(train_s, 2), "steps_per_s": round(cfg.steps / train_s, 3),
    }  # fmt: skip
    if cfg.suite != "ale":  # ALE rows keep their columns
        row.update({"suite": cfg.suite, "expert_ckpt": cfg.expert_ckpt,
                    "supplementary_ckpts": " ".join(map(str, cfg.supplementary_ckpts)), "noisy_ckpt": cfg.noisy_ckpt,
                    "union_size": len(data.union)})  # fmt: skip
    if cb is not None and hasattr(cb, "weight_metrics"):
        row.update({k: round(v, 4) for k, v in cb.weight_metrics().items()})
    finish(log, {"eval/score": row["score"]}, step=trainer.global_step, weights=getattr(cb, "weights", None))
    return row


def main(argv: list[str] | None = None) -> dict:
    return run_single(__doc__, Config, run, run_name, argv, out="runs/atari_train")


if __name__ == "__main__":
    main()
