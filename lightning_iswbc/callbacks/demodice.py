"""``DemoDICECallback``: the DemoDICE baseline (Kim et al., 2022) on ISW-BC's machinery."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
from torch import Tensor
from torch.utils.data import Dataset
from typing_extensions import override

from lightning_iswbc.baselines import DemoDICE
from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.data import UnionDataset
from lightning_iswbc.estimators.base import FitContext

__all__ = ["DemoDICECallback"]


class DemoDICECallback(WeightingCallback):
    """DemoDICE's weights for a learner that reduces its loss with ``weighted_mean``.

    Each training step takes one step of the rule's cost network (ISW-BC's discriminator) and of
    its value network ``ν`` on a fresh trusted batch and the union batch, and weights the batch
    with both networks taken before their update (:class:`~lightning_iswbc.baselines.DemoDICE`).
    Union-wide weights (for the metrics and a sampler) are the same formula over the whole union,
    recomputed at each epoch end.

    Args:
        expert: trusted samples.
        union: the union the learner trains on (from ``make_union``); trajectory data: next
            states, terminal flags and initial-state flags (the rule's keys).
        rule: DemoDICE's options (:class:`~lightning_iswbc.baselines.DemoDICE`; default: as published).
        **kwargs: ``input_key``, ``target_key``, ``target_embedding``, ``shared_backbone``,
            ``sampler``, ``seed``, ``name``, ``inference_batch_size``: as
            :class:`~lightning_iswbc.WeightingCallback`.
    """

    def __init__(self, expert: Dataset[Any] | Mapping[str, Tensor], union: UnionDataset, rule: DemoDICE | None = None,
                 **kwargs: Any) -> None:  # fmt: skip
        super().__init__(expert, union, **kwargs)
        self.rule = rule if rule is not None else DemoDICE()
        if not isinstance(self.rule, DemoDICE):
            raise TypeError(f"`rule` should be a lightning_iswbc.baselines.DemoDICE, got {type(self.rule).__name__}")
        sample = self.expert[0]
        for key in self.rule.required_keys():
            if key not in sample:
                raise KeyError(
                    f"DemoDICE needs trajectory data: the samples have no key {key!r} (keys: {sorted(sample)}); "
                    "add next states, terminal flags and initial-state flags to the data, or set DemoDICE's "
                    "`next_input_key` / `done_key` / `init_key` / `initial_states`"
                )

    @property
    def discriminator(self) -> Any:
        """The cost network's :class:`~lightning_iswbc.Discriminator` (``None`` before setup)."""
        return self.rule.cost.network_

    def build(self, ctx: FitContext) -> None:
        self.rule.prepare(ctx)

    def rule_state(self) -> dict[str, Any]:
        return self.rule.state_dict()

    def load_rule_state(self, state: dict[str, Any]) -> None:
        self.rule.load_state_dict(state)

    @override
    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._weights is None and self.sampler is not None:
            # Resampling: the first epoch needs weights to draw by (the cost network is not fitted
            # yet, so its ranking says nothing).
            self.set_union_weights(self.rule.union_weights(self._ctx_or_raise()))

    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        ctx = self._ctx_or_raise()
        expert = ctx.draw(self.expert, len(index), ctx.generator(0, self.rule.cost.num_steps))
        w, metrics = self.rule.step(ctx, expert, batch)
        if self.log_due(trainer):
            pl_module.log_dict(metrics, on_step=True, on_epoch=False, batch_size=len(index))
        return w

    def weights_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.set_union_weights(self.rule.union_weights(self._ctx_or_raise()), check_ranking=True)

    def _ctx_or_raise(self) -> FitContext:
        assert self._ctx is not None, "the callback is not set up yet"
        return self._ctx
