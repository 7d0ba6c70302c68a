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

The paper's estimator fits one such network in sample:
:class:`~lightning_iswbc.estimators.PaperDiscriminator`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from torch import Tensor, nn

__all__ = [
    "Discriminator",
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
    """Raise on a gradient-penalty configuration the paper's discriminator cannot run."""
    if gradient_penalty not in (None, "interpolates", "points"):
        raise ValueError(f"`gradient_penalty` should be 'interpolates', 'points' or None, got {gradient_penalty!r}")
    if gp_coef < 0:
        raise ValueError(f"`gp_coef` should be >= 0, got {gp_coef}")
    if gp_every < 1:
        raise ValueError(f"`gp_every` should be >= 1, got {gp_every}")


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
