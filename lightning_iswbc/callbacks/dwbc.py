"""``DWBCCallback``: the DWBC baseline (Xu et al., 2022) on the same machinery as ISW-BC."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor
from torch.utils.data import Dataset
from typing_extensions import override

from lightning_iswbc.baselines import DWBC
from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.data import UnionDataset
from lightning_iswbc.estimators.base import FitContext
from lightning_iswbc.module import HasLogProb, require_method

__all__ = ["DWBCCallback"]


class DWBCCallback(WeightingCallback):
    """DWBC's weights for a learner that reduces its loss with ``weighted_mean``.

    Each training step, the callback draws a fresh trusted batch as large as the union batch,
    appends it to the union batch and gives every sample DWBC's weight
    (:class:`~lightning_iswbc.baselines.DWBC`): ``w_E`` on the appended trusted samples, ``w_O`` on
    the batch's supplementary samples, and 0 on the union's own copies of trusted samples, since
    DWBC's unlabelled set excludes the trusted data. Each side's weights are rescaled so that
    ``weighted_mean`` over the combined batch equals DWBC's two separate batch means. DWBC's weights
    depend on the policy's log-likelihood, so no weight is kept per union sample and a ``sampler``
    is refused.

    Requires the module's ``log_prob(batch) -> Tensor`` (the discriminator reads log π).

    Args:
        expert: trusted samples.
        union: the union the learner trains on (from ``make_union``).
        rule: DWBC's options (:class:`~lightning_iswbc.baselines.DWBC`; default: as published).
        **kwargs: ``input_key``, ``target_key``, ``target_embedding``, ``shared_backbone``, ``seed``,
            ``name``: as :class:`~lightning_iswbc.WeightingCallback`.
    """

    def __init__(self, expert: Dataset[Any] | Mapping[str, Tensor], union: UnionDataset, rule: DWBC | None = None,
                 **kwargs: Any) -> None:  # fmt: skip
        for key in ("sampler", "inference_batch_size"):
            if kwargs.get(key) is not None:
                raise ValueError(f"DWBCCallback does not read `{key}`: DWBC weights each batch by the learner's own "
                                 "log-likelihood and keeps no weight per union sample; drop it")  # fmt: skip
        super().__init__(expert, union, **kwargs)
        self.rule = rule if rule is not None else DWBC()
        if not isinstance(self.rule, DWBC):
            raise TypeError(f"`rule` should be a lightning_iswbc.baselines.DWBC, got {type(self.rule).__name__}")

    @property
    def discriminator(self) -> Any:
        """DWBC's discriminator (``None`` before training starts)."""
        return self.rule.discriminator

    #: The discriminator's size depends on log_prob's output, which needs the module on its device.
    build_on_train_start = True

    @override
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        require_method(pl_module, HasLogProb, "DWBCCallback")
        self._module = pl_module
        super().setup(trainer, pl_module, stage)

    @override
    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._build_now()

    def build(self, ctx: FitContext) -> None:
        probe = ctx.draw(self.expert, 2, ctx.generator(9, 0))
        with torch.no_grad():
            lp = self._module.log_prob(probe)  # type: ignore[operator]
        self.rule.prepare(ctx, int(lp.reshape(2, -1).shape[1]))

    def rule_state(self) -> dict[str, Any]:
        return self.rule.state_dict()

    def load_rule_state(self, state: dict[str, Any]) -> None:
        self.rule.load_state_dict(state)

    @override
    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        """DWBC's weights of the batch, after appending a fresh trusted batch to it (in place)."""
        ctx = self._ctx
        assert ctx is not None
        other = ~batch["is_expert"].bool().reshape(-1)
        n_u = len(other)
        expert = ctx.draw(self.expert, n_u, ctx.generator(0, self.rule.num_steps))
        with torch.no_grad():
            lp_e, lp_u = pl_module.log_prob(expert), pl_module.log_prob(batch)  # type: ignore[operator]
        w_e, w_o = self.rule.weights(ctx, expert, batch, lp_e, lp_u, other)
        n_o = int(other.sum())
        total = n_u + n_u
        w_u = torch.where(other, w_o * (total / max(n_o, 1)), torch.zeros_like(w_o))
        for key in batch:
            if key in expert and isinstance(batch[key], Tensor):
                batch[key] = torch.cat([batch[key], expert[key].to(batch[key].dtype)])
        batch["index"] = torch.cat([batch["index"], torch.full((n_u,), -1, device=batch["index"].device)])
        batch["is_expert"] = torch.cat([batch["is_expert"], torch.ones(n_u, dtype=torch.bool, device=batch["index"].device)])
        return torch.cat([w_u, w_e * (total / n_u)])
