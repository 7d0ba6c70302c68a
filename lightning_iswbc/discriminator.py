"""Discriminator networks ``c(x, y)`` and the embeddings of their target ``y``.

A discriminator maps an input ``x`` (state, image, features) and a target ``y`` (action or
label) to one logit per sample, high for trusted ("expert") samples
(``disc_logits_expert_is_high``). It is ``head(concat(encode(x), embed(y)))``:

- ``encode`` flattens ``x`` (the plain MLP discriminator), or is a module of its own (a
  separate CNN), or is skipped because the caller passes features already computed by the
  learner's own ``features(x)`` with the gradient stopped (the shared backbone);
- ``embed`` is one of :class:`IdentityEmbedding` (raw continuous actions),
  :class:`OneHotEmbedding` and :class:`RandomProjectionEmbedding` (a frozen random
  projection of one-hot labels, the published Atari and DomainNet choice);
- ``head`` is an MLP with configurable hidden sizes: ``()`` is a single linear layer
  (depth 1), ``(1024, 1024)`` is depth 3.

Gradient penalties act on the head's input ``z = concat(encode(x), embed(y))``.

:class:`InSampleDiscriminator` is the paper's estimator as a component: one such network, its
optimiser, the step with the gradient penalty, the DDP gradient all-reduce and the state.
``DiscriminatorCallback(estimator="paper")`` and ``DemoDICECallback`` (its cost network) compose it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from lightning_iswbc.functional.losses import (
    discriminator_accuracy,
    discriminator_loss,
    gradient_penalty_interpolates,
    gradient_penalty_points,
)

__all__ = [
    "Discriminator",
    "InSampleDiscriminator",
    "IdentityEmbedding",
    "OneHotEmbedding",
    "RandomProjectionEmbedding",
    "TargetEmbedding",
    "make_target_embedding",
]


class TargetEmbedding(nn.Module):
    """Base class of target embeddings: ``forward(y) -> [n, out_dim]`` float tensor."""

    out_dim: int


class IdentityEmbedding(TargetEmbedding):
    """Raw continuous targets (actions), flattened to ``[n, dim]``.

    Example:
        >>> IdentityEmbedding(2)(torch.tensor([[0.5, -1.0]]))
        tensor([[ 0.5000, -1.0000]])
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"`dim` should be >= 1, got {dim}")
        self.out_dim = dim

    def forward(self, y: Tensor) -> Tensor:
        y = y.float().reshape(y.shape[0], -1)
        if y.shape[1] != self.out_dim:
            raise ValueError(f"expected targets of {self.out_dim} values per sample, got {y.shape[1]}")
        return y


class OneHotEmbedding(TargetEmbedding):
    """One-hot encoding of integer labels or discrete actions in ``[0, num_classes)``.

    Example:
        >>> OneHotEmbedding(3)(torch.tensor([2, 0]))
        tensor([[0., 0., 1.],
                [1., 0., 0.]])
    """

    def __init__(self, num_classes: int) -> None:
        super().__init__()
        if num_classes < 2:
            raise ValueError(f"`num_classes` should be >= 2, got {num_classes}")
        self.num_classes = num_classes
        self.out_dim = num_classes

    def forward(self, y: Tensor) -> Tensor:
        return _one_hot(y, self.num_classes)


class RandomProjectionEmbedding(TargetEmbedding):
    """One-hot labels times a frozen random matrix (no bias): ``[n, dim]``.

    The matrix is a buffer, not a parameter: it is saved with the discriminator but never
    trained (the published DomainNet code trains it by accident; we do not).

    Args:
        num_classes: number of labels or discrete actions.
        dim: embedding dimension (512 in the paper).
        seed: seed of the projection, so that a run can be repeated.
    """

    projection: Tensor

    def __init__(self, num_classes: int, dim: int = 512, seed: int = 0) -> None:
        super().__init__()
        if num_classes < 2:
            raise ValueError(f"`num_classes` should be >= 2, got {num_classes}")
        if dim < 1:
            raise ValueError(f"`dim` should be >= 1, got {dim}")
        g = torch.Generator().manual_seed(seed)
        # Same scale as nn.Linear's default init, so the head sees inputs of unit order.
        bound = 1.0 / num_classes**0.5
        self.register_buffer("projection", (torch.rand(num_classes, dim, generator=g) * 2 - 1) * bound)
        self.num_classes = num_classes
        self.out_dim = dim

    def forward(self, y: Tensor) -> Tensor:
        return _one_hot(y, self.num_classes) @ self.projection


def make_target_embedding(
    kind: str, *, dim: int | None = None, num_classes: int | None = None, seed: int = 0
) -> TargetEmbedding:
    """Build a target embedding by name: ``"identity"``, ``"onehot"`` or ``"random_projection"``.

    Args:
        kind: the embedding's name.
        dim: action dimension for ``identity``; projection dimension for
            ``random_projection`` (default 512).
        num_classes: number of labels for ``onehot`` and ``random_projection``.
        seed: seed of the random projection.
    """
    if kind == "identity":
        if dim is None:
            raise ValueError("target_embedding='identity' needs the action dimension `dim`")
        return IdentityEmbedding(dim)
    if kind in ("onehot", "random_projection"):
        if num_classes is None:
            raise ValueError(f"target_embedding={kind!r} needs `num_classes`")
        if kind == "onehot":
            return OneHotEmbedding(num_classes)
        return RandomProjectionEmbedding(num_classes, dim=512 if dim is None else dim, seed=seed)
    raise ValueError(
        f"`target_embedding` should be 'identity', 'onehot', 'random_projection' or a "
        f"TargetEmbedding module, got {kind!r}"
    )


class Discriminator(nn.Module):
    """``c(x, y)``: logits ``head(concat(encode(x), embed(y)))``, expert is high.

    Args:
        input_dim: size of ``encode(x)`` per sample (of ``x`` flattened when no encoder).
        target_embedding: embedding of the target.
        hidden_sizes: hidden widths of the head; ``()`` makes it one linear layer.
        encoder: optional trainable module applied to ``x`` (e.g. a separate CNN); its
            output is flattened. ``None`` flattens ``x``.
        activation: hidden activation class.

    Example:
        >>> disc = Discriminator(4, OneHotEmbedding(3), hidden_sizes=(8,))
        >>> disc(torch.randn(5, 4), torch.tensor([0, 1, 2, 0, 1])).shape
        torch.Size([5])
    """

    def __init__(
        self,
        input_dim: int,
        target_embedding: TargetEmbedding,
        hidden_sizes: Sequence[int] = (256, 256),
        encoder: nn.Module | None = None,
        activation: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        if input_dim < 1:
            raise ValueError(f"`input_dim` should be >= 1, got {input_dim}")
        if any(h < 1 for h in hidden_sizes):
            raise ValueError(f"`hidden_sizes` should be positive, got {tuple(hidden_sizes)}")
        self.encoder = encoder
        self.target_embedding = target_embedding
        self.input_dim = input_dim
        layers: list[nn.Module] = []
        width = input_dim + target_embedding.out_dim
        for h in hidden_sizes:
            layers += [nn.Linear(width, h), activation()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.head_net = nn.Sequential(*layers)

    def head_input(self, x: Tensor, y: Tensor) -> Tensor:
        """``z = concat(encode(x), embed(y))``, the point gradient penalties act on."""
        h = self.encoder(x) if self.encoder is not None else x
        h = h.float().reshape(h.shape[0], -1)
        if h.shape[1] != self.input_dim:
            raise ValueError(
                f"the discriminator expects {self.input_dim} input features per sample, got "
                f"{h.shape[1]}: check `input_key` and the data's shape"
            )
        return torch.cat([h, self.target_embedding(y)], dim=1)

    def head(self, z: Tensor) -> Tensor:
        """Logits ``[n]`` from head inputs ``[n, d]``."""
        return self.head_net(z).squeeze(-1)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        return self.head(self.head_input(x, y))


Penalty = Literal["interpolates", "points"]


def check_penalty(gradient_penalty: str | None, gp_coef: float, gp_every: int) -> None:
    """Raise on a gradient-penalty configuration :class:`InSampleDiscriminator` cannot run (the
    callbacks call it at construction, before the discriminator is built at setup)."""
    if gradient_penalty not in (None, "interpolates", "points"):
        raise ValueError(f"`gradient_penalty` should be 'interpolates', 'points' or None, got {gradient_penalty!r}")
    if gp_coef < 0:
        raise ValueError(f"`gp_coef` should be >= 0, got {gp_coef}")
    if gp_every < 1:
        raise ValueError(f"`gp_every` should be >= 1, got {gp_every}")


class InSampleDiscriminator:
    """The paper's discriminator estimator, fitted in sample: it owns a :class:`Discriminator`, its
    optimiser, the step (logistic loss, expert = 1, union = 0, with an optional gradient penalty),
    the DDP gradient all-reduce and the state. The weighting callbacks compose it; they encode the
    inputs (``pl_module.features`` under a shared backbone) and draw the batches.

    Args:
        network: the discriminator.
        optimizer_class, optimizer_kwargs: its optimiser (default Adam, lr 3e-4).
        gradient_penalty: ``"interpolates"`` (the published code), ``"points"`` (the paper's
            formula) or ``None``.
        gp_coef: the penalty's coefficient.
        gp_every: apply the penalty on every this-many-th step only, its coefficient multiplied by
            ``gp_every`` (lazy regularisation).
        generator: ``generator(step)`` gives the ``torch.Generator`` of step ``step``'s penalty
            draws (a pure function of the step, so a resumed run draws the same).
        all_reduce_grads: averages gradients across DDP ranks (``None``: one process).

    Example:
        >>> disc = InSampleDiscriminator(Discriminator(3, IdentityEmbedding(2), hidden_sizes=(8,)),
        ...                              gradient_penalty="interpolates")
        >>> logits = disc.step(torch.randn(4, 3), torch.randn(4, 2), torch.randn(4, 3), torch.randn(4, 2))
        >>> logits.shape, disc.num_steps, sorted(disc.last_metrics)
        (torch.Size([4]), 1, ['disc/acc_expert', 'disc/acc_union', 'disc/loss'])
    """

    def __init__(
        self,
        network: Discriminator,
        *,
        optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        gradient_penalty: Penalty | None = None,
        gp_coef: float = 1.0,
        gp_every: int = 1,
        generator: Callable[[int], torch.Generator] | None = None,
        all_reduce_grads: Callable[[Iterable[nn.Parameter]], None] | None = None,
    ) -> None:
        check_penalty(gradient_penalty, gp_coef, gp_every)
        self.network = network
        kwargs = {"lr": 3e-4} if optimizer_kwargs is None else dict(optimizer_kwargs)
        self.optimizer = optimizer_class(network.parameters(), **kwargs)
        self.gradient_penalty: Penalty | None = gradient_penalty
        self.gp_coef, self.gp_every = gp_coef, gp_every
        self._generator = generator if generator is not None else (lambda step: torch.Generator().manual_seed(step))
        self._all_reduce = all_reduce_grads
        self.num_steps = 0
        self.last_metrics: dict[str, Tensor] = {}

    @classmethod
    def build(
        cls, input_dim: int, target_embedding: TargetEmbedding, *, hidden_sizes: Sequence[int] = (256, 256),
        seed: int = 0, **kwargs: Any,
    ) -> InSampleDiscriminator:  # fmt: skip
        """A :class:`Discriminator` initialised from ``seed`` alone (so every DDP rank and every rerun
        starts from the same network; the global RNG is left as it was), wrapped with ``kwargs``."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            network = Discriminator(input_dim, target_embedding, hidden_sizes=hidden_sizes)
        return cls(network, **kwargs)

    def to(self, device: torch.device | str) -> InSampleDiscriminator:
        self.network.to(device)
        return self

    def logits(self, x: Tensor, y: Tensor) -> Tensor:
        """Logits ``[n]`` of encoded inputs ``x`` and targets ``y``."""
        return self.network(x, y)

    def step(self, x_expert: Tensor, y_expert: Tensor, x_union: Tensor, y_union: Tensor) -> Tensor:
        """One optimiser step on an expert batch (label 1) and a union batch (label 0); returns the
        union batch's logits before the update (detached). Raises on a non-finite loss."""
        disc = self.network
        g = self._generator(self.num_steps)
        with torch.enable_grad():
            ze, zu = disc.head_input(x_expert, y_expert), disc.head_input(x_union, y_union)
            le, lu = disc.head(ze), disc.head(zu)
            loss = discriminator_loss(le, lu)
            total = loss
            coef = self.gp_coef * self.gp_every if self.num_steps % self.gp_every == 0 else 0.0
            if self.gradient_penalty == "interpolates" and coef > 0:
                total = total + coef * gradient_penalty_interpolates(disc.head, ze, zu, generator=g)
            elif self.gradient_penalty == "points" and coef > 0:
                total = total + coef * gradient_penalty_points(disc.head, torch.cat([ze, zu]))
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
        if not torch.isfinite(total):
            raise FloatingPointError(
                f"the discriminator loss became {total.item()}: check the inputs for NaN/inf, or lower "
                "the discriminator's learning rate"
            )
        if self._all_reduce is not None:
            self._all_reduce(disc.parameters())
        self.optimizer.step()
        self.num_steps += 1
        acc_e, acc_u = discriminator_accuracy(le.detach(), lu.detach())
        self.last_metrics = {"disc/loss": loss.detach(), "disc/acc_expert": acc_e, "disc/acc_union": acc_u}
        return lu.detach()

    def state_dict(self) -> dict[str, Any]:
        """The network's and the optimiser's state and the step count (keys ``discriminator``,
        ``optimizer``, ``num_disc_steps``, as the callbacks' checkpoints have always had them)."""
        return {"discriminator": self.network.state_dict(), "optimizer": self.optimizer.state_dict(),
                "num_disc_steps": self.num_steps}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.network.load_state_dict(state["discriminator"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_steps = int(state["num_disc_steps"])


def _one_hot(y: Tensor, num_classes: int) -> Tensor:
    y = y.reshape(-1)
    if y.is_floating_point():
        if not torch.equal(y, y.round()):
            raise ValueError("a one-hot target embedding needs integer labels, got fractional values")
        y = y.long()
    if y.numel() and (y.min() < 0 or y.max() >= num_classes):
        raise ValueError(
            f"labels should lie in [0, {num_classes}), got values in [{int(y.min())}, {int(y.max())}]"
        )
    return torch.nn.functional.one_hot(y.long(), num_classes).float()
