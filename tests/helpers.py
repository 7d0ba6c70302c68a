"""Shared test helpers: small deterministic problems and a tiny weighted learner."""

from __future__ import annotations

import lightning as L
import torch
from torch import nn

from lightning_iswbc import weighted_mean


class TinyClassifier(L.LightningModule):
    """A 2-layer MLP classifier that reduces its cross-entropy with the batch weights."""

    def __init__(self, in_dim: int = 4, num_classes: int = 2, hidden: int = 16, lr: float = 1e-2) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.body = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU())
        self.out = nn.Linear(hidden, num_classes)
        self.lr = lr
        self.seen_weights: list[torch.Tensor] = []

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)

    def log_prob(self, batch: dict) -> torch.Tensor:
        logits = self.out(self.features(batch["obs"]))
        return -nn.functional.cross_entropy(logits, batch["action"], reduction="none")

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        self.last_batch = batch
        if "weight" in batch:
            self.seen_weights.append(batch["weight"].detach().cpu())
        logits = self.out(self.features(batch["obs"]))
        return weighted_mean(nn.functional.cross_entropy(logits, batch["action"], reduction="none"), batch)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=self.lr)


def label_noise_problem(n_e: int = 64, n_s: int = 256, seed: int = 0) -> tuple[dict, dict, torch.Tensor]:
    """Expert: label = [x0 > 0]. Supplementary: half the labels flipped (known)."""
    g = torch.Generator().manual_seed(seed)
    xe, xs = torch.randn(n_e, 4, generator=g), torch.randn(n_s, 4, generator=g)
    ye, ys = (xe[:, 0] > 0).long(), (xs[:, 0] > 0).long()
    bad = torch.rand(n_s, generator=g) < 0.5
    ys = torch.where(bad, 1 - ys, ys)
    return {"obs": xe, "action": ye}, {"obs": xs, "action": ys}, bad


def action_noise_problem(n_e: int = 64, n_s: int = 256, seed: int = 0, noise: float = 1 / 3,
                         shift: float = 0.0) -> tuple[dict, dict, torch.Tensor]:  # fmt: skip
    """Expert: a 2-D action ``tanh(A x) + N(0, 0.05²)`` of a 4-D state. Supplementary: the same
    policy, a fraction ``noise`` of its actions replaced by uniform ones on [-1, 1] (known); with
    ``shift`` the replaced ones also sit at states moved by ``shift`` (a random policy's states)."""
    g = torch.Generator().manual_seed(seed)
    a_mat = torch.randn(4, 2, generator=g)
    xe, xs = torch.randn(n_e, 4, generator=g), torch.randn(n_s, 4, generator=g)
    bad = torch.rand(n_s, generator=g) < noise
    xs = torch.where(bad[:, None], xs + shift, xs)

    def act(x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x @ a_mat) + 0.05 * torch.randn(len(x), 2, generator=g)

    ys = torch.where(bad[:, None], torch.rand(n_s, 2, generator=g) * 2 - 1, act(xs))
    return {"obs": xe, "action": act(xe)}, {"obs": xs, "action": ys}, bad


class TinyRegressor(L.LightningModule):
    """A linear policy that reduces its weighted squared error (continuous actions)."""

    def __init__(self, in_dim: int = 4, act_dim: int = 2, lr: float = 1e-2) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Linear(in_dim, act_dim)
        self.lr = lr

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        per_sample = ((self.net(batch["obs"]) - batch["action"]) ** 2).sum(-1)
        return weighted_mean(per_sample, batch)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=self.lr)


def quiet_trainer(**kwargs: object) -> L.Trainer:
    defaults: dict[str, object] = dict(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_checkpointing=False,
        enable_model_summary=False,
    )
    defaults.update(kwargs)
    return L.Trainer(**defaults)  # type: ignore[arg-type]
