"""``DWBCCallback``: the DWBC baseline (Xu et al., 2022) on the same machinery as ISW-BC."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset
from typing_extensions import override

from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.data import UnionDataset
from lightning_iswbc.discriminator import TargetEmbedding
from lightning_iswbc.functional.dwbc import dwbc_discriminator_loss, dwbc_weights
from lightning_iswbc.module import HasFeatures, HasLogProb, require_method

__all__ = ["DWBCCallback", "DWBCDiscriminator"]


class DWBCDiscriminator(nn.Module):
    """``d(x, y, log pi)``: [x, embed(y)] → 128 ReLU and log pi → 128 ReLU, concatenated →
    256 ReLU → 1 → sigmoid, clipped to [0.1, 0.9] (the published architecture).

    ``log pi`` may be per sample ``[n]`` or per action dimension ``[n, k]``; it is clipped
    to [-20, 10] and mapped to [0, 1].
    """

    def __init__(self, input_dim: int, target_embedding: TargetEmbedding, log_prob_dim: int = 1) -> None:
        super().__init__()
        self.target_embedding = target_embedding
        self.sa = nn.Sequential(nn.Linear(input_dim + target_embedding.out_dim, 128), nn.ReLU())
        self.lp = nn.Sequential(nn.Linear(log_prob_dim, 128), nn.ReLU())
        self.out = nn.Sequential(nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))

    def forward(self, x: Tensor, y: Tensor, log_prob: Tensor) -> Tensor:
        z = torch.cat([x.float().reshape(len(x), -1), self.target_embedding(y)], dim=1)
        lp = ((log_prob.detach().reshape(len(x), -1).clamp(-20, 10) + 20) / 30).float()
        return torch.sigmoid(self.out(torch.cat([self.sa(z), self.lp(lp)], dim=1))).squeeze(-1).clamp(0.1, 0.9)


class DWBCCallback(WeightingCallback):
    """DWBC's weights for a learner that reduces its loss with ``weighted_mean``.

    Each training step, the callback draws a fresh expert batch, appends it to the union
    batch and gives every sample DWBC's weight: ``w_E`` on the appended expert samples,
    ``w_O`` on the batch's supplementary samples, and 0 on the union's own copies of expert
    samples, since DWBC's unlabelled set excludes the expert data. Each side's weights are
    rescaled so that ``weighted_mean`` over the combined batch equals DWBC's two separate
    batch means. The discriminator is updated every ``update_every`` steps.

    Requires the module's ``log_prob(batch) -> Tensor`` (the discriminator reads log pi).

    Args:
        expert: trusted samples.
        union: the union the learner trains on (from ``make_union``).
        input_key: batch key of ``x``.
        target_key: batch key of ``y``.
        target_embedding: ``"identity"``, ``"onehot"``, ``"random_projection"`` or a module.
        num_classes: labels for the one-hot embeddings (inferred when ``None``).
        embedding_dim: dimension of the random projection (default 512).
        shared_backbone: feed the discriminator ``pl_module.features(x)`` (gradient stopped)
            instead of ``x``: DWBC on pixels, extended to the CNN as the paper did for Atari.
        alpha: weight of the expert BC term (7.5 published).
        eta: class prior of the positive-unlabelled loss (0.5 published).
        update_every: discriminator update period in training steps (100 published).
        optimizer_kwargs: Adam's keyword arguments (default lr 1e-4, weight decay 0.005).
        seed: seed of the expert draws and the initialisation.
        name: distinguishes two instances in a checkpoint.
    """

    def __init__(
        self,
        expert: Dataset[Any] | Mapping[str, Tensor],
        union: UnionDataset,
        *,
        input_key: str = "obs",
        target_key: str = "action",
        target_embedding: str | TargetEmbedding = "identity",
        num_classes: int | None = None,
        embedding_dim: int | None = None,
        shared_backbone: bool = False,
        alpha: float = 7.5,
        eta: float = 0.5,
        update_every: int = 100,
        batch_size: int = 256,
        optimizer_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
        name: str = "",
    ) -> None:
        # batch_size is kept for a uniform signature; each step draws as many expert samples
        # as the union batch has, as DWBC's two equal batches do.
        super().__init__(expert, union, input_key=input_key, target_key=target_key, batch_size=batch_size,
                         seed=seed, name=name)
        if not 0 < eta < 1:
            raise ValueError(f"`eta` should be in (0, 1), got {eta}")
        if update_every < 1:
            raise ValueError(f"`update_every` should be >= 1, got {update_every}")
        self.target_embedding, self.num_classes, self.embedding_dim = target_embedding, num_classes, embedding_dim
        self.alpha, self.eta, self.update_every = alpha, eta, update_every
        self.shared_backbone = shared_backbone
        self.optimizer_kwargs = {"lr": 1e-4, "weight_decay": 0.005} if optimizer_kwargs is None else dict(optimizer_kwargs)
        self.discriminator: DWBCDiscriminator | None = None
        self._optimizer: torch.optim.Optimizer | None = None
        self._num_steps = 0

    @override
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        require_method(pl_module, HasLogProb, "DWBCCallback")
        if self.shared_backbone:
            require_method(pl_module, HasFeatures, "shared_backbone=True")

    @override
    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # Built here, not in setup: the discriminator's size depends on log_prob's output,
        # which needs the module on its device.
        if self.discriminator is None:
            x = torch.as_tensor(self.expert[0][self.input_key]).unsqueeze(0).to(pl_module.device)
            x = self._encode(pl_module, x)
            emb = self._make_target_embedding(self.target_embedding, self.num_classes, self.embedding_dim)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                self.discriminator = DWBCDiscriminator(max(1, x[0].numel()), emb, self._log_prob_dim(pl_module))
        self.discriminator.to(self._device)
        if self._optimizer is None:
            self._optimizer = torch.optim.Adam(self.discriminator.parameters(), **self.optimizer_kwargs)
        self._apply_pending_state()

    # ----------------------------------------------------------------- the rule
    @override
    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        """DWBC's weights of the batch, after appending a fresh expert batch to it (in place)."""
        disc = self.discriminator
        assert disc is not None
        other = ~batch["is_expert"].bool().reshape(-1)
        n_u = len(other)
        expert = self._draw(self.expert, n_u, self._step_generator(0, self._num_steps))
        with torch.no_grad():
            lp_e, lp_u = pl_module.log_prob(expert), pl_module.log_prob(batch)  # type: ignore[operator]
        d_e = disc(self._encode(pl_module, expert[self.input_key]), expert[self.target_key], lp_e)
        d_u = disc(self._encode(pl_module, batch[self.input_key]), batch[self.target_key], lp_u)
        if self._num_steps % self.update_every == 0 and other.any():
            self._update(d_e, d_u[other])
        w_e, w_o = dwbc_weights(d_e, d_u, alpha=self.alpha, eta=self.eta)
        n_o = int(other.sum())
        total = n_u + n_u
        w_u = torch.where(other, w_o * (total / max(n_o, 1)), torch.zeros_like(w_o))
        for key in batch:
            if key in expert and isinstance(batch[key], Tensor):
                batch[key] = torch.cat([batch[key], expert[key].to(batch[key].dtype)])
        batch["index"] = torch.cat([batch["index"], torch.full((n_u,), -1, device=batch["index"].device)])
        batch["is_expert"] = torch.cat([batch["is_expert"], torch.ones(n_u, dtype=torch.bool, device=batch["index"].device)])
        self._num_steps += 1
        return torch.cat([w_u, w_e * (total / n_u)])

    def _update(self, d_e: Tensor, d_o: Tensor) -> None:
        assert self._optimizer is not None and self.discriminator is not None
        with torch.enable_grad():
            loss = dwbc_discriminator_loss(d_e, d_o, eta=self.eta)
            self._optimizer.zero_grad(set_to_none=True)
            loss.backward()
        self._all_reduce_grads(self.discriminator.parameters())
        self._optimizer.step()

    def _log_prob_dim(self, pl_module: pl.LightningModule) -> int:
        probe = self._draw(self.expert, 2, self._step_generator(9, 0))
        with torch.no_grad():
            lp = pl_module.log_prob(probe)  # type: ignore[operator]
        return int(lp.reshape(2, -1).shape[1])

    @override
    def state_dict(self) -> dict[str, Any]:
        assert self.discriminator is not None and self._optimizer is not None
        # DWBC's weights depend on the policy's log-likelihood, so none is kept per union sample
        # (the base state's weights are None).
        return {**self._base_state(), "discriminator": self.discriminator.state_dict(),
                "optimizer": self._optimizer.state_dict(), "num_steps": self._num_steps}  # fmt: skip

    def _load(self, state: dict[str, Any]) -> None:
        self._load_base_state(state)
        assert self.discriminator is not None and self._optimizer is not None
        self.discriminator.load_state_dict(state["discriminator"])
        self._optimizer.load_state_dict(state["optimizer"])
        self._num_steps = int(state["num_steps"])
