"""``DiscriminatorCallback``: ISW-BC's importance weights for any LightningModule."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch import Tensor
from torch.utils.data import Dataset
from typing_extensions import override

from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.data import UnionDataset, has_field
from lightning_iswbc.discriminator import (
    Discriminator,
    InSampleDiscriminator,
    Penalty,
    TargetEmbedding,
    check_penalty,
)
from lightning_iswbc.estimators import (
    CONTINUOUS_DEFAULT,
    DISCRETE_DEFAULT,
    EPISODIC_DEFAULT,
    EpisodePooled,
    FitContext,
    RatioEstimator,
    make_estimator,
)
from lightning_iswbc.functional.weights import _check_clip, importance_weights
from lightning_iswbc.module import HasFeatures, require_method
from lightning_iswbc.sampler import ImportanceWeightedSampler

__all__ = ["DiscriminatorCallback"]

Schedule = Literal["pretrain", "joint", "refresh"]


class DiscriminatorCallback(WeightingCallback):
    """Weights every union sample by an estimate of the importance ratio ``w = d_E / d_U`` of
    ISW-BC. The paper's estimator trains a discriminator ``c(x, y)`` (expert = 1, union = 0)
    and uses ``w = c / (1 - c) = exp(logit)``; the default estimators are cross-fitted, so no
    sample is weighted by a model that saw it (:mod:`lightning_iswbc.estimators`).

    Estimators (``estimator=``):
        - ``"auto"`` (default): ``"factorised"`` for discrete targets (``target_embedding``
          ``"onehot"``/``"random_projection"``); for continuous ones the action-noise mixture
          pooled over each episode towards its median weight where the median stands for the
          episode, else its mean
          (``"mixture@outlier=auto@pool_episodes=auto@pool_stat=auto"`` with small, quickly
          fitted heads) when the union's samples mark episode starts (``is_init``),
          ``"conditional"`` otherwise
          (:data:`~lightning_iswbc.estimators.DISCRETE_DEFAULT`,
          :data:`~lightning_iswbc.estimators.EPISODIC_DEFAULT`,
          :data:`~lightning_iswbc.estimators.CONTINUOUS_DEFAULT`); and ``"paper"`` when
          ``schedule="joint"`` is asked for. The episodic mixture models corrupted actions as
          noise that does not depend on the state (random or noisy actions); it still won the one
          replay of a learning agent measured (HalfCheetah full replay), but for a worse
          deterministic demonstrator ``"conditional"`` is the estimator built for it.
        - ``"paper"``: the published in-sample discriminator, with every schedule and penalty
          below. It memorises a small trusted set (``disc/...`` diagnostics show it).
        - ``"crossfit"``, ``"conditional"``, ``"factorised"``, ``"mixture"``, or any
          :class:`~lightning_iswbc.estimators.RatioEstimator`: fitted on the whole union
          before training (``pretrain``) or again every ``refresh_every_n_epochs``
          (``refresh``). Their trusted samples are the union's expert part.

    The learner only has to reduce its per-sample loss with the batch's ``weight``
    (:func:`~lightning_iswbc.weighted_mean`); training data must come from
    :func:`~lightning_iswbc.make_union`, whose batches carry ``index``.

    Schedules (default ``"joint"`` for the paper's estimator, ``"pretrain"`` otherwise):
        - ``"pretrain"``: fit the discriminator for ``pretrain_steps`` first, freeze it,
          compute every union weight once (the DomainNet protocol; the cheapest).
        - ``"joint"``: one discriminator step per training step on a fresh expert batch
          and the current union batch; the batch is weighted by the pre-update
          discriminator (the published MuJoCo/Atari protocol). Union weights are
          recomputed in full at each epoch end, for the metrics and the sampler.
        - ``"refresh"``: as ``"pretrain"``, then every ``refresh_every_n_epochs`` epochs
          fit ``refresh_steps`` more steps and recompute every weight.

    Args:
        expert: trusted samples (dict of tensors or map-style dataset of dicts).
        union: the union the learner trains on, from ``make_union``.
        input_key: batch key of the input ``x`` (state, image, features).
        target_key: batch key of the target ``y`` (action, label).
        target_embedding: ``"identity"`` (continuous actions), ``"onehot"``,
            ``"random_projection"``, or a :class:`TargetEmbedding` module.
        num_classes: labels/actions for the one-hot embeddings (default: inferred as
            1 + the largest target in the union).
        embedding_dim: dimension of the random projection (default 512).
        estimator: which ratio estimator (see above); a name or an estimator object.
        hidden_sizes: discriminator head widths; ``()`` is a single linear layer (with a named
            cross-fitted estimator: its networks' widths).
        discriminator: a ready :class:`Discriminator` to use instead of building one.
        shared_backbone: feed the head ``pl_module.features(x)`` with the gradient
            stopped instead of ``x`` (the paper's Atari discriminator).
        schedule: ``"pretrain"``, ``"joint"`` or ``"refresh"``.
        pretrain_steps: discriminator steps before training (pretrain and refresh).
        refresh_every_n_epochs: epochs between refreshes (refresh schedule).
        refresh_steps: discriminator steps per refresh (default ``pretrain_steps``).
        disc_update_every: joint schedule: one discriminator step every this many training
            batches (1, the published protocol, steps it on every batch); the batches in
            between are weighted by the current discriminator.
        batch_size: expert and union samples per discriminator step (pretrain/refresh;
            joint uses as many expert samples as the union batch has).
        gradient_penalty: ``"interpolates"`` (the published code), ``"points"`` (the
            paper's formula) or ``None``.
        gp_coef: coefficient of the gradient penalty.
        gp_every: apply the penalty on every this-many-th discriminator step only, with its
            coefficient multiplied by ``gp_every`` ("lazy regularisation", StyleGAN2): the
            penalty's double backward is most of a step's cost. 1 (every step) is published.
        clip_max: cap on the weights.
        clip_min: weights ``<= clip_min`` become 0 (a threshold, the published semantics).
        delta: the paper's δ: weights ``< delta`` become 0.
        normalize: self-normalise the weights to mean 1 over the union (over the batch in
            the joint schedule).
        optimizer_class: the discriminator's optimiser.
        optimizer_kwargs: its keyword arguments (default ``{"lr": 3e-4}``).
        sampler: apply the weights by resampling with this sampler instead of weighting
            the loss (the callback keeps its weights up to date).
        inference_batch_size: batch size of the full-union weight computation.
        seed: seed of the discriminator's initialisation and its draws.
        name: distinguishes two instances in a checkpoint.

    Raises:
        ValueError: on inconsistent settings (told which and how to fix), and when a cross-fitted
            estimator's expert set is not the size of the union's expert part (named a swap when
            it is the size of the union's other part).

    Warns:
        UserWarning: once per fit, when the paper's in-sample discriminator, just fitted to score
            ``expert`` high, ranks the union's trusted part clearly *below* its supplementary part
            (AUC < 0.4 and z < −3, :func:`~lightning_iswbc.functional.rank_auc`): the union's
            trusted part is then not ``expert``, i.e. the trusted and supplementary sets are swapped
            in ``make_union`` or in the callback's arguments. A correct run ranks them far above
            (AUC 0.98–1.00 on MuJoCo with 50 trusted transitions). Cross-fitted estimators take
            their trusted samples from the union itself, so no ranking can show a swap there:
            ``make_union`` warns when the trusted set is the larger one.

    Example:
        >>> import torch, lightning as L
        >>> from lightning_iswbc import DiscriminatorCallback, make_union
        >>> expert = {"obs": torch.randn(16, 3), "action": torch.randn(16, 2)}
        >>> supp = {"obs": torch.randn(64, 3), "action": torch.randn(64, 2)}
        >>> union = make_union(expert, supp)
        >>> cb = DiscriminatorCallback(expert, union, schedule="pretrain", pretrain_steps=5)
        >>> cb.schedule, cb.apply
        ('pretrain', 'loss')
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
        hidden_sizes: Sequence[int] = (256, 256),
        discriminator: Discriminator | None = None,
        shared_backbone: bool = False,
        estimator: str | RatioEstimator = "auto",
        schedule: Schedule | None = None,
        pretrain_steps: int = 0,
        refresh_every_n_epochs: int = 1,
        refresh_steps: int | None = None,
        disc_update_every: int = 1,
        batch_size: int = 256,
        gradient_penalty: Penalty | None = None,
        gp_coef: float = 1.0,
        gp_every: int = 1,
        clip_max: float | None = None,
        clip_min: float | None = None,
        delta: float = 0.0,
        normalize: bool = False,
        optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        sampler: ImportanceWeightedSampler | None = None,
        inference_batch_size: int = 4096,
        seed: int = 0,
        name: str = "",
    ) -> None:
        super().__init__(expert, union, input_key=input_key, target_key=target_key, batch_size=batch_size,
                         sampler=sampler, seed=seed, name=name)
        self.estimator = self._resolve_estimator(
            estimator, schedule, target_embedding, num_classes, hidden_sizes, discriminator, gradient_penalty,
            disc_update_every, gp_every, pretrain_steps,
        )
        if schedule is None:
            schedule = "joint" if self.estimator == "paper" else "pretrain"
        if schedule not in ("pretrain", "joint", "refresh"):
            raise ValueError(f"`schedule` should be 'pretrain', 'joint' or 'refresh', got {schedule!r}")
        if self.estimator == "paper" and schedule in ("pretrain", "refresh") and pretrain_steps < 1:
            raise ValueError(f"schedule={schedule!r} needs `pretrain_steps` >= 1, got {pretrain_steps}")
        if disc_update_every < 1:
            raise ValueError(f"`disc_update_every` should be >= 1, got {disc_update_every}")
        if refresh_every_n_epochs < 1:
            raise ValueError(f"`refresh_every_n_epochs` should be >= 1, got {refresh_every_n_epochs}")
        check_penalty(gradient_penalty, gp_coef, gp_every)
        if delta < 0:
            raise ValueError(f"`delta` should be >= 0, got {delta}")
        _check_clip(clip_max, clip_min)
        self.target_embedding = target_embedding
        self.num_classes, self.embedding_dim = num_classes, embedding_dim
        self.hidden_sizes = tuple(hidden_sizes)
        self.shared_backbone = shared_backbone
        self.schedule: Schedule = schedule
        self.pretrain_steps = pretrain_steps
        self.refresh_every_n_epochs = refresh_every_n_epochs
        self.refresh_steps = pretrain_steps if refresh_steps is None else refresh_steps
        self.gradient_penalty: Penalty | None = gradient_penalty
        self.gp_coef, self.gp_every = gp_coef, gp_every
        self.clip_max, self.clip_min, self.delta, self.normalize = clip_max, clip_min, delta, normalize
        self.optimizer_class = optimizer_class
        self.optimizer_kwargs = {"lr": 3e-4} if optimizer_kwargs is None else dict(optimizer_kwargs)
        self.inference_batch_size = inference_batch_size
        self._given_network = discriminator
        #: The paper's estimator (network, optimiser, steps, state), built at setup; ``None`` with a
        #: cross-fitted estimator.
        self.in_sample: InSampleDiscriminator | None = None
        self.disc_update_every = disc_update_every
        self._num_batches = 0  # union batches seen by the joint schedule
        self._zero_count = self._seen_count = self._zero_batches = 0
        self._pretrained = False
        self._num_fits = 0
        self._last_metrics: dict[str, Tensor] = {}

    @property
    def discriminator(self) -> Discriminator | None:
        """The paper's discriminator network (``None`` with a cross-fitted estimator, or before setup
        unless one was given)."""
        return self.in_sample.network if self.in_sample is not None else self._given_network

    # ----------------------------------------------------------------- Lightning hooks
    @override
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if self.shared_backbone:
            require_method(pl_module, HasFeatures, "shared_backbone=True")
        if self.estimator == "paper":
            if self.in_sample is None:
                kwargs: dict[str, Any] = dict(
                    optimizer_class=self.optimizer_class, optimizer_kwargs=self.optimizer_kwargs,
                    gradient_penalty=self.gradient_penalty, gp_coef=self.gp_coef, gp_every=self.gp_every,
                    generator=lambda step: self._step_generator(2, step), all_reduce_grads=self._all_reduce_grads,
                )  # fmt: skip
                if self._given_network is not None:
                    self.in_sample = InSampleDiscriminator(self._given_network.to(self._device), **kwargs)
                else:
                    emb = self._make_target_embedding(self.target_embedding, self.num_classes, self.embedding_dim)
                    self.in_sample = InSampleDiscriminator.build(self._encoded_dim(pl_module), emb,
                                                                 hidden_sizes=self.hidden_sizes, seed=self.seed, **kwargs)
            self.in_sample.to(self._device)
        self._apply_pending_state()

    @override
    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if isinstance(self.estimator, RatioEstimator):
            if not self._pretrained:
                self._fit_estimator(pl_module)
            return
        if self.schedule in ("pretrain", "refresh") and not self._pretrained:
            rank_zero_info(f"DiscriminatorCallback: fitting the discriminator for {self.pretrain_steps} steps")
            self._fit(pl_module, self.pretrain_steps)
            self._pretrained = True
            self._refresh_union_weights(pl_module)
        elif self._weights is None and self.sampler is not None:
            # Joint schedule with resampling: the first epoch needs weights to draw by. The
            # discriminator has not been fitted yet, so its ranking says nothing.
            self._refresh_union_weights(pl_module, check_ranking=False)

    @override
    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        if self._last_metrics and self.schedule != "joint":
            pl_module.log_dict(self._last_metrics, on_step=False, on_epoch=True, batch_size=1)

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if isinstance(self.estimator, RatioEstimator):  # nothing to build first
            self._load(state_dict)
        else:
            super().load_state_dict(state_dict)

    @override
    def state_dict(self) -> dict[str, Any]:
        if isinstance(self.estimator, RatioEstimator):
            return {**self._base_state(), "estimator": self.estimator.state_dict(), "pretrained": self._pretrained,
                    "num_fits": self._num_fits}  # fmt: skip
        assert self.in_sample is not None
        return {**self._base_state(), **self.in_sample.state_dict(), "num_batches": self._num_batches,
                "pretrained": self._pretrained}  # fmt: skip

    # ----------------------------------------------------------------- the rule
    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        if self.schedule != "joint":
            assert self._weights is not None
            return self._weights[index.to(self._device)]
        logits = self._joint_logits(trainer, pl_module, batch)
        w = self._postprocess(logits, require_nonzero=False)
        self._zero_count += int((w == 0).sum())
        self._seen_count += len(w)
        # An all-zero batch can happen by chance; an all-zero union cannot train. Look at the whole
        # union (one inference pass) on the first all-zero batch and every 100th in a row after it,
        # rather than finding out at the end of the epoch.
        self._zero_batches = self._zero_batches + 1 if not bool((w > 0).any()) else 0
        if self._zero_batches % 100 == 1:
            self._postprocess(self._union_logits(pl_module))  # raises when every weight is zero
        return w

    def _joint_logits(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any]) -> Tensor:
        """The union batch's logits under the pre-update discriminator; a discriminator step
        on a fresh expert batch and this batch every ``disc_update_every`` batches (one
        forward pass serves both)."""
        assert self.in_sample is not None
        n = len(batch[self.target_key])
        if self._num_batches % self.disc_update_every == 0:
            expert = self._draw(self.expert, n, self._step_generator(0, self.in_sample.num_steps))
            logits = self._step(pl_module, expert, batch)
            if self._log_due(trainer):
                pl_module.log_dict(self.in_sample.last_metrics, on_step=True, on_epoch=False, batch_size=n)
        else:
            with torch.no_grad():
                logits = self._logits(pl_module, batch)
        self._num_batches += 1
        return logits

    def weights_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.schedule == "joint":
            if self._seen_count:
                pl_module.log("weights/batch_frac_zero", self._zero_count / self._seen_count, on_step=False,
                              on_epoch=True, batch_size=1)
            self._zero_count = self._seen_count = 0
            self._refresh_union_weights(pl_module)
        elif self.schedule == "refresh" and (trainer.current_epoch + 1) % self.refresh_every_n_epochs == 0:
            if isinstance(self.estimator, RatioEstimator):
                self._fit_estimator(pl_module)
                return
            self._fit(pl_module, self.refresh_steps)
            self._refresh_union_weights(pl_module)

    def _postprocess(self, logits: Tensor, require_nonzero: bool = True) -> Tensor:
        return importance_weights(
            logits,
            clip_max=self.clip_max,
            clip_min=self.clip_min,
            delta=self.delta,
            normalize=self.normalize,
            require_nonzero=require_nonzero,
        )

    def _union_logits(self, pl_module: pl.LightningModule) -> Tensor:
        return self._over_union(lambda b: self._logits(pl_module, b), self.inference_batch_size)

    def _refresh_union_weights(self, pl_module: pl.LightningModule, check_ranking: bool = True) -> None:
        self._set_union_weights(self._postprocess(self._union_logits(pl_module)), check_ranking=check_ranking)

    # ----------------------------------------------------------------- discriminator
    def _logits(self, pl_module: pl.LightningModule, batch: dict[str, Any]) -> Tensor:
        assert self.in_sample is not None
        return self.in_sample.logits(self._encode(pl_module, batch[self.input_key]), batch[self.target_key])

    def _fit(self, pl_module: pl.LightningModule, steps: int) -> None:
        assert self.in_sample is not None
        for _ in range(steps):
            g = self._step_generator(1, self.in_sample.num_steps)
            self._step(pl_module, self._draw(self.expert, self.batch_size, g), self._draw(self.union, self.batch_size, g))
        self._last_metrics = self.in_sample.last_metrics

    def _step(self, pl_module: pl.LightningModule, expert: dict[str, Any], union: dict[str, Any]) -> Tensor:
        """One discriminator step; returns the union batch's pre-update logits (detached)."""
        assert self.in_sample is not None
        return self.in_sample.step(self._encode(pl_module, expert[self.input_key]), expert[self.target_key],
                                   self._encode(pl_module, union[self.input_key]), union[self.target_key])  # fmt: skip

    # ----------------------------------------------------------------- cross-fitted estimators
    def _resolve_estimator(self, estimator: str | RatioEstimator, schedule: Schedule | None, target_embedding: Any,
                           num_classes: int | None, hidden_sizes: Sequence[int], discriminator: Discriminator | None,
                           gradient_penalty: Any, disc_update_every: int, gp_every: int,
                           pretrain_steps: int) -> str | RatioEstimator:  # fmt: skip
        paper_only = {
            "schedule='joint'": schedule == "joint",
            "discriminator": discriminator is not None,
            "gradient_penalty": gradient_penalty is not None,
            "disc_update_every": disc_update_every != 1,
            "gp_every": gp_every != 1,
            "pretrain_steps": pretrain_steps != 0,
        }
        used = [k for k, v in paper_only.items() if v]
        if isinstance(estimator, RatioEstimator):
            est: str | RatioEstimator = estimator
        elif estimator == "auto" and used == ["schedule='joint'"]:
            est = "paper"  # the only estimator that steps with the learner
        elif estimator == "auto" and used:
            rank_zero_warn(
                f"DiscriminatorCallback: {', '.join(used)} configure the paper's in-sample discriminator, so "
                "estimator='paper' is used; pass estimator='paper' to say so, or drop them for the cross-fitted default"
            )
            est = "paper"
        elif estimator == "paper":
            est = "paper"
        else:
            if estimator == "auto":
                discrete = num_classes is not None or not isinstance(target_embedding, str) or target_embedding != "identity"
                episodic = has_field(self.union, EpisodePooled.INIT_KEY)
                estimator = DISCRETE_DEFAULT if discrete else EPISODIC_DEFAULT if episodic else CONTINUOUS_DEFAULT
            kwargs: dict[str, Any] = {}
            if tuple(hidden_sizes) != (256, 256):
                kwargs["hidden_sizes"] = tuple(hidden_sizes)
            est = make_estimator(estimator, **kwargs)
        if est == "paper":
            return est
        if used:
            raise ValueError(
                f"{', '.join(used)} configure the paper's in-sample discriminator, but estimator={getattr(est, 'name', est)!r}"
                " is cross-fitted; pass estimator='paper' to use them, or configure the estimator object instead"
            )
        n_e = self.union.num_expert
        if len(self.expert) != n_e:  # type: ignore[arg-type]
            swapped = len(self.union) - n_e == len(self.expert)  # type: ignore[arg-type]
            raise ValueError(
                f"the expert set has {len(self.expert)} samples but the union's expert part has {n_e}: "  # type: ignore[arg-type]
                "cross-fitted estimators take the trusted samples from the union, so build it with "
                "make_union(expert, supplementary) from the same expert set"
                + (" (the union's *other* part has as many samples as the expert set: the trusted and supplementary "
                   "sets look swapped; build the union as make_union(trusted, supplementary) and pass that same "
                   "trusted set first to the callback)" if swapped else "")
            )
        return est

    def _fit_estimator(self, pl_module: pl.LightningModule) -> None:
        assert isinstance(self.estimator, RatioEstimator)
        discrete = not isinstance(self.target_embedding, str) or self.target_embedding != "identity"
        emb = self._make_target_embedding(self.target_embedding, self.num_classes, self.embedding_dim).to(self._device)
        num_classes = getattr(emb, "num_classes", None) if discrete else None
        ctx = FitContext(
            union=self.union, input_key=self.input_key, target_key=self.target_key,
            encode=lambda x: self._encode(pl_module, x), target_embedding=emb, num_classes=num_classes,
            device=self._device, seed=self.seed + 1000 * self._num_fits, generator=self._step_generator,
            all_reduce_grads=self._all_reduce_grads, over_union=self._over_union,
            inference_batch_size=self.inference_batch_size,
        )  # fmt: skip
        rank_zero_info(f"DiscriminatorCallback: fitting the {self.estimator.name} estimator")
        with torch.enable_grad():
            log_ratio = self.estimator.fit(ctx)
        self._num_fits += 1
        self._pretrained = True
        self._last_metrics = {k: torch.tensor(v) for k, v in self.estimator.diagnostics.items()}
        # No ranking check: a cross-fitted estimator's trusted samples *are* the union's expert part, so
        # a swap need not flip the ranking (the true ratio d_E/d_U ranks any part E of the union at or
        # above the rest; fully swapped digits runs gave AUC 0.30-0.67), while out of fold a small
        # trusted set can rank below clean supplementary data in a correct run (AUC 0.33-0.45 on
        # one-trajectory MuJoCo Hopper/Ant). Swaps are caught by make_union's size warning and the
        # size check in _resolve_estimator.
        self._set_union_weights(self._postprocess(log_ratio))

    def _load(self, state: dict[str, Any]) -> None:
        if isinstance(self.estimator, RatioEstimator):
            if "estimator" not in state:
                raise ValueError("this checkpoint was written by the paper's in-sample discriminator; resume it "
                                 "with DiscriminatorCallback(estimator='paper', ...)")  # fmt: skip
            self.estimator.load_state_dict(state["estimator"])
            self._pretrained = bool(state["pretrained"])
            self._num_fits = int(state.get("num_fits", 0))
            self._last_metrics = {k: torch.tensor(v) for k, v in self.estimator.diagnostics.items()}
            self._load_base_state(state)
            return
        if "discriminator" not in state:
            raise ValueError("this checkpoint was written by a cross-fitted estimator; resume it with the same "
                             "`estimator=` it was trained with")  # fmt: skip
        assert self.in_sample is not None
        self.in_sample.load_state_dict(state)
        self._num_batches = int(state.get("num_batches", 0))
        self._pretrained = bool(state["pretrained"])
        self._load_base_state(state)
