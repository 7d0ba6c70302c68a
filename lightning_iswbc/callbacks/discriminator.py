"""``DiscriminatorCallback``: ISW-BC's importance weights for any LightningModule."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor
from torch.utils.data import Dataset
from typing_extensions import override

from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.data import UnionDataset
from lightning_iswbc.discriminator import TargetEmbedding
from lightning_iswbc.estimators.base import FitContext, RatioEstimator
from lightning_iswbc.estimators.paper import PaperDiscriminator
from lightning_iswbc.fit import WeightPostprocess, as_postprocess, fit_estimator, resolve_estimator
from lightning_iswbc.sampler import ImportanceWeightedSampler

__all__ = ["DiscriminatorCallback"]

Schedule = Literal["pretrain", "joint", "refresh"]


class DiscriminatorCallback(WeightingCallback):
    """Weights every union sample by an estimate of ISW-BC's importance ratio ``w = d_E / d_U``.

    The estimator (``estimator=``, a name or an object of :mod:`lightning_iswbc.estimators`)
    returns a log-ratio per union sample; ``postprocess`` turns it into weights. Options of one
    estimator (network sizes, steps, gradient penalty, optimiser) live on that estimator:
    ``estimator=PaperDiscriminator(gradient_penalty="interpolates")`` or
    ``estimator="paper@gradient_penalty=interpolates"``. The learner only has to reduce its
    per-sample loss with the batch's ``weight`` (:func:`~lightning_iswbc.weighted_mean`); training
    data must come from :func:`~lightning_iswbc.make_union`, whose batches carry ``index``.
    :func:`~lightning_iswbc.fit_weights` gives the ``pretrain`` schedule's weights without a Trainer.

    Schedules (default ``"joint"`` for the paper's estimator, ``"pretrain"`` otherwise):
        - ``"pretrain"``: fit the estimator before training, weight every union sample once.
        - ``"joint"``: the paper's estimator only: one discriminator step per training step on a
          fresh trusted batch and the current union batch, which is weighted by the pre-update
          discriminator (the published MuJoCo/Atari protocol); union weights recomputed in full at
          each epoch end, for the metrics and the sampler. ``estimator="auto"`` with this schedule
          is the paper's estimator.
        - ``"refresh"``: as ``"pretrain"``, then fit again every ``refresh_every_n_epochs`` epochs
          (the paper's discriminator continues; a cross-fitted estimator refits from a new seed).

    Args:
        expert: trusted samples (dict of tensors or map-style dataset of dicts).
        union: the union the learner trains on, from ``make_union``.
        estimator: ``"auto"`` (the library's default), ``"paper"``, ``"crossfit"``,
            ``"conditional"``, ``"factorised"``, ``"mixture"`` (options as
            ``"conditional@folds=3"``), or a :class:`~lightning_iswbc.estimators.RatioEstimator`.
        schedule: ``"pretrain"``, ``"joint"`` or ``"refresh"``.
        refresh_every_n_epochs: epochs between fits (``refresh`` only; default 1).
        postprocess: clip, δ, normalisation (:class:`~lightning_iswbc.WeightPostprocess` or a dict of
            its fields); in the joint schedule ``normalize`` is over the batch.
        input_key, target_key, target_embedding, shared_backbone, sampler, seed, name,
            inference_batch_size: as :class:`~lightning_iswbc.WeightingCallback`.

    Raises:
        ValueError: on inconsistent settings (told which and how to fix): a schedule the estimator
            cannot run or an estimator option the schedule would not read, ``refresh_every_n_epochs``
            outside ``refresh``, and a cross-fitted estimator's trusted set that is not the union's
            trusted part (named a swap when it is the size of the union's other part).

    Warns:
        UserWarning: once per fit, when the paper's in-sample discriminator, just fitted to score
            ``expert`` high, ranks the union's trusted part clearly *below* its supplementary part:
            the trusted and supplementary sets are then swapped.

    Example:
        >>> import torch, lightning as L
        >>> from lightning_iswbc import DiscriminatorCallback, make_union
        >>> expert = {"obs": torch.randn(16, 3), "action": torch.randn(16, 2)}
        >>> supp = {"obs": torch.randn(64, 3), "action": torch.randn(64, 2)}
        >>> union = make_union(expert, supp)
        >>> cb = DiscriminatorCallback(expert, union, estimator="paper@steps=5", schedule="pretrain")
        >>> cb.schedule, cb.apply, cb.estimator.steps
        ('pretrain', 'loss', 5)
    """

    def __init__(
        self,
        expert: Dataset[Any] | Mapping[str, Tensor],
        union: UnionDataset,
        estimator: str | RatioEstimator = "auto",
        *,
        schedule: Schedule | None = None,
        refresh_every_n_epochs: int | None = None,
        postprocess: WeightPostprocess | Mapping[str, Any] | None = None,
        input_key: str = "obs",
        target_key: str = "action",
        target_embedding: str | TargetEmbedding = "identity",
        shared_backbone: bool = False,
        sampler: ImportanceWeightedSampler | None = None,
        seed: int = 0,
        name: str = "",
        inference_batch_size: int = 4096,
    ) -> None:
        super().__init__(expert, union, input_key=input_key, target_key=target_key, target_embedding=target_embedding,
                         shared_backbone=shared_backbone, sampler=sampler, seed=seed, name=name,
                         inference_batch_size=inference_batch_size)  # fmt: skip
        if schedule not in (None, "pretrain", "joint", "refresh"):
            raise ValueError(f"`schedule` should be 'pretrain', 'joint' or 'refresh', got {schedule!r}")
        if estimator == "auto" and schedule == "joint":
            estimator = PaperDiscriminator()  # the only estimator that steps with the learner
        self.estimator: RatioEstimator = resolve_estimator(estimator)
        if schedule is None:
            schedule = "joint" if self.estimator.steps_with_learner else "pretrain"
        self.estimator.check_schedule(schedule)
        if refresh_every_n_epochs is not None:
            if schedule != "refresh":
                raise ValueError(f"`refresh_every_n_epochs` spaces the fits of schedule='refresh'; with "
                                 f"schedule={schedule!r} nothing refreshes: drop it or use schedule='refresh'")  # fmt: skip
            if refresh_every_n_epochs < 1:
                raise ValueError(f"`refresh_every_n_epochs` should be >= 1, got {refresh_every_n_epochs}")
        self.schedule: Schedule = schedule
        self.refresh_every_n_epochs = refresh_every_n_epochs or 1
        self.postprocess = as_postprocess(postprocess)
        if not self.estimator.in_sample:
            self._check_trusted_part()
        self._num_batches = 0  # union batches seen by the joint schedule
        self._zero_count = self._seen_count = self._zero_batches = 0
        self._pretrained = False
        self._num_fits = 0
        self._last_metrics: dict[str, Tensor] = {}

    def _check_trusted_part(self) -> None:
        """Cross-fitted estimators take the trusted samples from the union itself."""
        n_e, n = self.union.num_expert, len(self.expert)  # type: ignore[arg-type]
        if n != n_e:
            swapped = len(self.union) - n_e == n
            raise ValueError(
                f"the expert set has {n} samples but the union's expert part has {n_e}: cross-fitted estimators "
                "take the trusted samples from the union, so build it with make_union(expert, supplementary) from "
                "the same expert set"
                + (" (the union's *other* part has as many samples as the expert set: the trusted and supplementary "
                   "sets look swapped; build the union as make_union(trusted, supplementary) and pass that same "
                   "trusted set first to the callback)" if swapped else "")
            )

    @property
    def discriminator(self) -> Any:
        """The paper's discriminator network once built (``None`` with another estimator)."""
        return getattr(self.estimator, "network_", None)

    # ----------------------------------------------------------------- the rule's hooks
    def build(self, ctx: FitContext) -> None:
        self.estimator.prepare(ctx)

    def rule_state(self) -> dict[str, Any]:
        return {"estimator": self.estimator.state_dict(), "estimator_name": self.estimator.name,
                "pretrained": self._pretrained, "num_fits": self._num_fits, "num_batches": self._num_batches}  # fmt: skip

    def load_rule_state(self, state: dict[str, Any]) -> None:
        if "estimator" not in state:
            raise ValueError("this checkpoint was not written by DiscriminatorCallback (it has no estimator state); "
                             "resume it with the callback that wrote it")  # fmt: skip
        saved = state.get("estimator_name", self.estimator.name)
        if saved != self.estimator.name:
            raise ValueError(f"this checkpoint was written with estimator {saved!r}, not {self.estimator.name!r}: "
                             "resume it with the same `estimator=` it was trained with")  # fmt: skip
        self.estimator.load_state_dict(state["estimator"])
        self._pretrained = bool(state["pretrained"])
        self._num_fits = int(state.get("num_fits", 0))
        self._num_batches = int(state.get("num_batches", 0))
        self._last_metrics = {k: torch.tensor(v) for k, v in self.estimator.diagnostics.items()}

    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        if self.schedule != "joint":
            assert self._weights is not None
            return self._weights[index.to(self._device)]
        logits = self._joint_logits(trainer, pl_module, batch)
        w = self.postprocess(logits, require_nonzero=False)
        self._zero_count += int((w == 0).sum())
        self._seen_count += len(w)
        # An all-zero batch can happen by chance; an all-zero union cannot train. Look at the whole
        # union (one inference pass) on the first all-zero batch and every 100th in a row after it.
        self._zero_batches = self._zero_batches + 1 if not bool((w > 0).any()) else 0
        if self._zero_batches % 100 == 1:
            self.postprocess(self._paper.union_logits(self._context()))  # raises when every weight is zero
        return w

    def weights_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.schedule == "joint":
            if self._seen_count:
                pl_module.log("weights/batch_frac_zero", self._zero_count / self._seen_count, on_step=False,
                              on_epoch=True, batch_size=1)
            self._zero_count = self._seen_count = 0
            self.set_union_weights(self.postprocess(self._paper.union_logits(self._context())), check_ranking=True)
        elif self.schedule == "refresh" and (trainer.current_epoch + 1) % self.refresh_every_n_epochs == 0:
            self._fit(pl_module)
        if self._last_metrics and self.schedule != "joint":
            pl_module.log_dict(self._last_metrics, on_step=False, on_epoch=True, batch_size=1)

    # ----------------------------------------------------------------- Lightning hooks
    @override
    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.schedule != "joint":
            if not self._pretrained:
                self._fit(pl_module)
            return
        if not self._pretrained and self._paper.steps:
            self._paper.take_steps(self._context(), self._paper.steps)
        self._pretrained = True
        if self._weights is None and self.sampler is not None:
            # Resampling: the first epoch needs weights to draw by (before any joint step, the
            # discriminator's ranking says nothing).
            self.set_union_weights(self.postprocess(self._paper.union_logits(self._context())))

    # ----------------------------------------------------------------- pieces
    @property
    def _paper(self) -> PaperDiscriminator:
        assert isinstance(self.estimator, PaperDiscriminator), "the joint schedule steps the paper's estimator"
        return self.estimator

    def _context(self) -> FitContext:
        assert self._ctx is not None, "the callback is not set up yet"
        return self._ctx

    def _fit(self, pl_module: pl.LightningModule) -> None:
        """Fit the estimator on the union (as fit_weights does) and keep its weights."""
        rank_zero_info(f"DiscriminatorCallback: fitting the {self.estimator.name} estimator")
        ctx = self.context(pl_module, fit_index=self._num_fits,
                           postprocess=lambda log_ratio: self.postprocess(log_ratio, require_nonzero=False))
        self.estimator.prepare(ctx)
        log_ratio = fit_estimator(self.estimator, ctx)
        self._num_fits += 1
        self._pretrained = True
        self._last_metrics = {k: torch.tensor(v) for k, v in self.estimator.diagnostics.items()}
        # Only an in-sample fit can show a swap by its ranking: a cross-fitted estimator's trusted
        # samples *are* the union's trusted part (make_union warns on sizes instead).
        self.set_union_weights(self.postprocess(log_ratio), check_ranking=self.estimator.in_sample)

    def _joint_logits(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any]) -> Tensor:
        """The union batch's logits under the pre-update discriminator; a discriminator step on a
        fresh trusted batch and this batch every ``update_every`` batches (one forward pass serves both)."""
        est, ctx = self._paper, self._context()
        n = len(batch[self.target_key])
        if self._num_batches % est.update_every == 0:
            expert = ctx.draw(self.expert, n, ctx.generator(0, est.num_steps))
            logits = est.step(ctx, expert, batch)
            if self.log_due(trainer):
                pl_module.log_dict(est.last_metrics, on_step=True, on_epoch=False, batch_size=n)
        else:
            with torch.no_grad():
                logits = est.logits(ctx, batch)
        self._num_batches += 1
        return logits
