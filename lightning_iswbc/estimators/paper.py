"""The paper's estimator: one discriminator ``c(x, y)`` fitted in sample (trusted 1, union 0)."""

from __future__ import annotations

import copy
import weakref
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from lightning_iswbc.discriminator import Discriminator, Penalty, check_penalty
from lightning_iswbc.estimators.base import FitContext, RatioEstimator
from lightning_iswbc.functional.losses import (
    discriminator_accuracy,
    discriminator_loss,
    gradient_penalty_interpolates,
    gradient_penalty_points,
)

__all__ = ["PaperDiscriminator"]


class PaperDiscriminator(RatioEstimator):
    """The published ISW-BC discriminator: ``w = c / (1 − c) = exp(logit)``, fitted on the very
    samples it weights, with an optional gradient penalty.

    It is the one estimator that can step along with the learner (the callback's ``joint``
    schedule: one step per training batch on a fresh trusted batch and that batch, the published
    MuJoCo/Atari protocol). Fitted before training (``fit``: ``pretrain`` and ``refresh``
    schedules, :func:`~lightning_iswbc.fit_weights`) it takes ``steps`` steps on uniform draws of
    the trusted set and of the union. It memorises a small trusted set; the cross-fitted estimators
    exist for that.

    Args:
        steps: steps of a fit before training (default 1 000; 0 under the ``joint`` schedule, which
            then steps with the learner only).
        refresh_steps: steps of each later fit (``refresh`` schedule; default ``steps``).
        batch_size: trusted and union samples per step of a fit (default 256); the ``joint``
            schedule steps on the learner's batches and refuses it.
        hidden_sizes: the discriminator head's hidden widths; ``()`` is one linear layer.
        gradient_penalty: ``"interpolates"`` (the published code), ``"points"`` (the paper's
            formula) or ``None``.
        gp_coef: the penalty's coefficient.
        gp_every: apply the penalty on every this-many-th step only, its coefficient multiplied by
            ``gp_every`` (lazy regularisation: the double backward is most of a step's cost).
        update_every: ``joint`` schedule only: one discriminator step every this many training
            batches; the batches between are weighted by the current discriminator.
        optimizer_class, optimizer_kwargs: the optimiser (default Adam, ``{"lr": 3e-4}``).
        network: a ready :class:`~lightning_iswbc.Discriminator` to fit instead of building one
            (e.g. with an encoder of its own); it is copied, so the estimator can be cloned.

    Example:
        >>> import torch
        >>> from lightning_iswbc import fit_weights
        >>> trusted = {"obs": torch.randn(16, 3), "action": torch.randn(16, 2)}
        >>> supp = {"obs": torch.randn(64, 3), "action": torch.randn(64, 2)}
        >>> result = fit_weights(trusted, supp, PaperDiscriminator(steps=20, hidden_sizes=(8,)))
        >>> result.weights.shape, sorted(result.diagnostics)
        (torch.Size([80]), ['disc/acc_expert', 'disc/acc_union', 'disc/loss'])
    """

    name = "paper"
    in_sample = True
    steps_with_learner = True
    DEFAULT_STEPS = 1000
    DEFAULT_BATCH_SIZE = 256

    def __init__(self, steps: int | None = None, refresh_steps: int | None = None, batch_size: int | None = None,
                 hidden_sizes: Sequence[int] = (256, 256), gradient_penalty: Penalty | None = None, gp_coef: float = 1.0,
                 gp_every: int = 1, update_every: int = 1, optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
                 optimizer_kwargs: Mapping[str, Any] | None = None, network: Discriminator | None = None) -> None:  # fmt: skip
        super().__init__()
        check_penalty(gradient_penalty, gp_coef, gp_every)
        for key, v in (("steps", steps), ("refresh_steps", refresh_steps)):
            if v is not None and v < 0:
                raise ValueError(f"`{key}` should be >= 0, got {v}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"`batch_size` should be >= 1, got {batch_size}")
        if update_every < 1:
            raise ValueError(f"`update_every` should be >= 1, got {update_every}")
        if any(h < 1 for h in hidden_sizes):
            raise ValueError(f"`hidden_sizes` should be positive, got {tuple(hidden_sizes)}")
        if network is not None and tuple(hidden_sizes) != (256, 256):
            raise ValueError("`hidden_sizes` builds the discriminator, but a ready `network` was given: drop one of them")
        if network is not None and not isinstance(network, Discriminator):
            raise TypeError(f"`network` should be a lightning_iswbc.Discriminator, got {type(network).__name__}")
        self.steps, self.refresh_steps, self.batch_size = steps, refresh_steps, batch_size
        self.hidden_sizes = tuple(hidden_sizes)
        self.gradient_penalty: Penalty | None = gradient_penalty
        self.gp_coef, self.gp_every, self.update_every = gp_coef, gp_every, update_every
        self.optimizer_class, self.optimizer_kwargs = optimizer_class, optimizer_kwargs
        self.network = network
        #: The fitted discriminator and its optimiser (built by :meth:`prepare`).
        self.network_: Discriminator | None = None
        self.optimizer_: torch.optim.Optimizer | None = None
        self.num_steps = 0
        self.last_metrics: dict[str, Tensor] = {}
        self._prepared_for: weakref.ref[FitContext] | None = None  # the context prepare last checked

    def set_params(self, **params: Any) -> PaperDiscriminator:
        built = {"hidden_sizes", "network", "optimizer_class", "optimizer_kwargs"} & set(params)
        if self.network_ is not None and built:
            raise ValueError(f"{', '.join(sorted(built))} shape the discriminator, which is built already: "
                             "set them on estimator.clone() instead")  # fmt: skip
        super().set_params(**params)
        return self

    def check_schedule(self, schedule: str) -> None:
        if schedule == "joint" and self.batch_size is not None:
            raise ValueError("PaperDiscriminator(batch_size=...) sets the batches of a fit before training; the joint "
                             "schedule steps on the learner's own batches: drop batch_size or use 'pretrain'")  # fmt: skip
        if schedule != "joint" and self.update_every != 1:
            raise ValueError(f"PaperDiscriminator(update_every=...) spaces the steps of the joint schedule; under "
                             f"schedule={schedule!r} it would be ignored: drop it or use schedule='joint'")  # fmt: skip
        if schedule != "refresh" and self.refresh_steps is not None:
            raise ValueError(f"PaperDiscriminator(refresh_steps=...) sets the steps of each refresh; under "
                             f"schedule={schedule!r} nothing refreshes: drop it or use schedule='refresh'")  # fmt: skip

    # ----------------------------------------------------------------- the network
    def prepare(self, ctx: FitContext) -> None:
        """Build the discriminator for ``ctx``'s data (once), initialised from ``ctx.seed`` alone so
        every DDP rank and every rerun starts from the same network. Each context is checked once:
        the joint schedule calls this on every step with the same one."""
        if self._prepared_for is not None and self._prepared_for() is ctx:
            return
        if self.network_ is None:
            if self.network is not None:
                self.network_ = copy.deepcopy(self.network)
            else:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(ctx.seed)
                    self.network_ = Discriminator(ctx.input_dim(), ctx.target_embedding, hidden_sizes=self.hidden_sizes)
            kwargs = {"lr": 3e-4} if self.optimizer_kwargs is None else dict(self.optimizer_kwargs)
            self.optimizer_ = self.optimizer_class(self.network_.parameters(), **kwargs)
        elif self.network is None and (self.network_.input_dim, self.network_.target_embedding.out_dim) != (
                ctx.input_dim(), ctx.target_embedding.out_dim):  # fmt: skip
            raise ValueError("this PaperDiscriminator was built for data of another shape (another input or target "
                             "embedding); give each fit its own estimator: estimator.clone()")  # fmt: skip
        self.network_.to(ctx.device)
        self._prepared_for = weakref.ref(ctx)  # not keeping the context (and its union table) alive

    def logits(self, ctx: FitContext, batch: Mapping[str, Any]) -> Tensor:
        """Logits ``[B]`` of a union batch."""
        assert self.network_ is not None, "call prepare(ctx) first"
        return self.network_(ctx.x(batch), batch[ctx.target_key])

    def step(self, ctx: FitContext, expert: Mapping[str, Any], union: Mapping[str, Any]) -> Tensor:
        """One optimiser step on a trusted batch (label 1) and a union batch (label 0); returns the union
        batch's logits before the update (detached). Raises on a non-finite loss."""
        self.prepare(ctx)
        disc, opt = self.network_, self.optimizer_
        assert disc is not None and opt is not None
        g = ctx.generator(2, self.num_steps)
        with torch.enable_grad():
            ze = disc.head_input(ctx.x(expert), expert[ctx.target_key])
            zu = disc.head_input(ctx.x(union), union[ctx.target_key])
            le, lu = disc.head(ze), disc.head(zu)
            loss = discriminator_loss(le, lu)
            total = loss
            coef = self.gp_coef * self.gp_every if self.num_steps % self.gp_every == 0 else 0.0
            if self.gradient_penalty == "interpolates" and coef > 0:
                total = total + coef * gradient_penalty_interpolates(disc.head, ze, zu, generator=g)
            elif self.gradient_penalty == "points" and coef > 0:
                total = total + coef * gradient_penalty_points(disc.head, torch.cat([ze, zu]))
            opt.zero_grad(set_to_none=True)
            total.backward()
        if not torch.isfinite(total):
            raise FloatingPointError(
                f"the discriminator loss became {total.item()}: check the inputs for NaN/inf, or lower "
                "the discriminator's learning rate (optimizer_kwargs)"
            )
        ctx.all_reduce_grads(disc.parameters())
        opt.step()
        self.num_steps += 1
        acc_e, acc_u = discriminator_accuracy(le.detach(), lu.detach())
        self.last_metrics = {"disc/loss": loss.detach(), "disc/acc_expert": acc_e, "disc/acc_union": acc_u}
        return lu.detach()

    # ----------------------------------------------------------------- the estimator
    def fit(self, ctx: FitContext) -> Tensor:
        """``steps`` steps (``refresh_steps`` from the second fit on) on uniform draws, then every
        union sample's logit."""
        self.prepare(ctx)
        first = self.steps if self.steps is not None else self.DEFAULT_STEPS
        n = first if self._fits == 0 else (self.refresh_steps if self.refresh_steps is not None else first)
        self.take_steps(ctx, n)
        self._fits += 1
        return self.union_logits(ctx)

    def take_steps(self, ctx: FitContext, n: int) -> None:
        """``n`` steps on ``batch_size`` uniform draws of the trusted set and of the union."""
        bs = self.batch_size or self.DEFAULT_BATCH_SIZE
        for _ in range(n):
            g = ctx.generator(1, self.num_steps)
            self.step(ctx, ctx.draw(ctx.expert, bs, g), ctx.draw(ctx.union, bs, g))
        self.diagnostics = {k: float(v) for k, v in self.last_metrics.items()}

    def union_logits(self, ctx: FitContext) -> Tensor:
        """Every union sample's logit under the current network ``[n]``."""
        self.prepare(ctx)
        return ctx.over_union(lambda b: self.logits(ctx, b))

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        state = {**super().state_dict(), "num_disc_steps": self.num_steps}
        if self.network_ is not None and self.optimizer_ is not None:
            state |= {"discriminator": self.network_.state_dict(), "optimizer": self.optimizer_.state_dict()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if "discriminator" in state:
            if self.network_ is None or self.optimizer_ is None:
                raise RuntimeError("PaperDiscriminator.load_state_dict: call prepare(ctx) first, so the network exists")
            self.network_.load_state_dict(state["discriminator"])
            self.optimizer_.load_state_dict(state["optimizer"])
        self.num_steps = int(state.get("num_disc_steps", 0))
