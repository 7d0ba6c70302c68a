"""The fold machinery of the cross-fitted estimators: batched ensembles, seeded folds, held-out reads."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import cast

import torch
from torch import Tensor, nn

from lightning_iswbc.estimators.base import FitContext

__all__ = ["EnsembleLinear", "EnsembleMLP", "FoldEnsemble", "FoldSplit", "check_common", "memorisation_gauge", "platt"]


class EnsembleLinear(nn.Module):
    """``members`` independent linear layers applied as one batched matmul: ``[M, n, i] -> [M, n, o]``."""

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """``members`` MLPs of the same shape, evaluated together.

    Args:
        members: number of independent networks.
        in_features: input size.
        hidden_sizes: hidden widths; ``()`` makes each member linear.
        out_features: output size.

    Example:
        >>> net = EnsembleMLP(3, 4, (8,), 2)
        >>> net(torch.randn(3, 5, 4)).shape
        torch.Size([3, 5, 2])
    """

    def __init__(self, members: int, in_features: int, hidden_sizes: Sequence[int], out_features: int) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"`members` should be >= 1, got {members}")
        layers: list[nn.Module] = []
        width = in_features
        for h in hidden_sizes:
            layers += [EnsembleLinear(members, width, h), nn.ReLU()]
            width = h
        layers.append(EnsembleLinear(members, width, out_features))
        self.net = nn.Sequential(*layers)
        self.members = members

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)



class FoldSplit:
    """A seeded, balanced assignment of ``n`` samples to ``folds`` parts, and draws outside a part.

    Draws for member ``k`` come from every sample *not* in fold ``k``, with probability
    proportional to a per-sample weight, by inverse CDF over one cumulative sum (memory
    ``O(n)``, any ``n``). The sums of the last ``cache_size`` weight tensors drawn by are kept
    (``8 n`` bytes each): a fit that draws by more distinct tensors per step should raise it.

    Example:
        >>> split = FoldSplit(10, folds=5, seed=0)
        >>> idx = split.draw_outside(torch.tensor([0, 0, 3]), 4, torch.ones(10), torch.Generator().manual_seed(0))
        >>> bool((split.fold[idx] != torch.tensor([[0], [0], [3]])).all())
        True
    """

    def __init__(self, n: int, folds: int, seed: int) -> None:
        if folds < 2:
            raise ValueError(f"cross-fitting needs `folds` >= 2, got {folds}")
        if n < folds:
            raise ValueError(f"cannot split {n} samples into {folds} folds; lower `folds`")
        g = torch.Generator().manual_seed(seed)
        self.n, self.folds = n, folds
        self.fold = torch.empty(n, dtype=torch.long)
        self.fold[torch.randperm(n, generator=g)] = torch.arange(n) % folds
        self.order = torch.argsort(self.fold, stable=True)  # sample indices grouped by fold
        counts = torch.bincount(self.fold, minlength=folds)
        self.starts = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
        self._cache: list[tuple[Tensor, Tensor]] = []
        self.cache_size = 4

    @classmethod
    def from_assignment(cls, fold: Tensor, folds: int, cache_size: int = 4) -> FoldSplit:
        """A split with a given assignment (``fold[i]`` in ``0..folds-1``; a fold may be empty)."""
        self = cls.__new__(cls)
        self.n, self.folds = len(fold), folds
        self.fold = fold.long().clone()
        if self.n == 0 or int(self.fold.min()) < 0 or int(self.fold.max()) >= folds:
            raise ValueError(f"a fold assignment should give every sample a fold in 0..{folds - 1}")
        self.order = torch.argsort(self.fold, stable=True)
        counts = torch.bincount(self.fold, minlength=folds)
        self.starts = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
        self._cache = []
        self.cache_size = cache_size
        return self

    def _cumsum(self, weights: Tensor) -> Tensor:
        """``[0, cumsum(weights[order])]``, cached per weight tensor (a fit draws from the same few
        tensors at every step; recomputing is O(n) per step)."""
        for w, cum0 in self._cache:
            if w is weights:
                return cum0
        cum0 = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(weights.double()[self.order], 0)])
        self._cache = [(weights, cum0), *self._cache[: self.cache_size - 1]]
        return cum0

    def draw_outside(self, members_fold: Tensor, count: int, weights: Tensor, g: torch.Generator) -> Tensor:
        """``[len(members_fold), count]`` sample indices, row ``m`` drawn ∝ ``weights`` outside fold ``members_fold[m]``."""
        cum0 = self._cumsum(weights)
        cum = cum0[1:]
        lo, hi = cum0[self.starts[members_fold]], cum0[self.starts[members_fold + 1]]
        allowed = cum0[-1] - (hi - lo)
        if bool((allowed <= 0).any()):
            bad = int(members_fold[allowed <= 0][0])
            raise ValueError(f"no sample outside fold {bad} has a positive weight: too few trusted samples for the folds")
        u = torch.rand(len(members_fold), count, generator=g, dtype=torch.float64) * allowed[:, None]
        u = torch.where(u < lo[:, None], u, u + (hi - lo)[:, None])  # skip fold k's mass
        pos = torch.searchsorted(cum, u.reshape(-1), right=True).clamp_(max=self.n - 1)
        return self.order[pos].reshape(len(members_fold), count)



class FoldEnsemble:
    """Shared machinery of the cross-fitted estimators: a seeded split, one batched ensemble
    with ``groups × folds`` members (group ``g``'s member ``k`` is fitted outside fold ``k``),
    seeded draws, steps with DDP all-reduce, and the out-of-fold pass over the union."""

    def __init__(self, ctx: FitContext, folds: int, groups: int, in_dim: int, hidden: Sequence[int], out_dim: int,
                 lr: float, weight_decay: float, tag: int, nets: Callable[[int], nn.Module] | None = None) -> None:  # fmt: skip
        self.ctx, self.folds, self.groups, self.tag = ctx, folds, groups, tag
        self.split = FoldSplit(len(ctx.union), folds, seed=ctx.seed + 7919 * tag)
        with torch.random.fork_rng(devices=[]):  # same network on every rank and every rerun
            torch.manual_seed(ctx.seed + 104729 * tag)
            build = nets or (lambda m: EnsembleMLP(m, in_dim, hidden, out_dim))
            # An EnsembleMLP unless `nets` builds another module with a `members` count.
            self.net = cast(EnsembleMLP, build(groups * folds).to(ctx.device))
        # The fused kernel: one op per step for all parameters (a third of a small ensemble's step on a CPU).
        fused = ctx.device.type in ("cpu", "cuda")
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr, weight_decay=weight_decay, fused=fused)
        self.steps_done = 0

    def draw(self, weights: Sequence[Tensor], count: int, g: torch.Generator) -> Tensor:
        """``[groups·folds, count]`` union indices: group ``g`` drawn ∝ ``weights[g]`` outside each member's fold."""
        k = torch.arange(self.folds)
        return torch.cat([self.split.draw_outside(k, count, w, g) for w in weights])

    def step(self, loss: Tensor) -> None:
        if not torch.isfinite(loss):
            raise FloatingPointError(f"a ratio estimator's loss became {loss.item()}: check the inputs for NaN/inf")
        self.opt.zero_grad(set_to_none=True)
        (loss * self.net.members).backward()  # each member's own mean loss gets a unit-scale gradient
        self.ctx.all_reduce_grads(self.net.parameters())
        self.opt.step()
        self.steps_done += 1

    def generator(self, *tags: int) -> torch.Generator:
        return self.ctx.generator(50 + self.tag, *tags)

    def out_of_fold(self, per_member: Tensor, group: int) -> Tensor:
        """Group ``group``'s out-of-fold values: sample ``i`` read from the member that never saw fold ``fold[i]``."""
        rows = group * self.folds + self.split.fold.to(per_member.device)
        return per_member[rows, torch.arange(per_member.shape[1], device=per_member.device)]

    def in_fold(self, per_member: Tensor, group: int) -> Tensor:
        """Group ``group``'s values from a member that *did* train on each sample (the memorisation gauge)."""
        rows = group * self.folds + (self.split.fold.to(per_member.device) + 1) % self.folds
        return per_member[rows, torch.arange(per_member.shape[1], device=per_member.device)]


def memorisation_gauge(in_sample: Tensor, out_of_fold: Tensor, is_e: Tensor) -> float:
    """Mean weight the estimator gives trusted samples it trained on, over the mean it gives them held out."""
    w_in, w_out = in_sample[is_e].clamp(max=30).exp(), out_of_fold[is_e].clamp(max=30).exp()
    return float(w_in.mean() / w_out.mean().clamp(min=1e-12))


def platt(logits: Tensor, is_e: Tensor) -> tuple[float, float]:
    """``(a, b)`` minimising the balanced cross-entropy of ``a · logits + b`` (trusted 1 vs union 0)."""
    bce = nn.functional.binary_cross_entropy_with_logits
    le, lu = logits[is_e].double().detach(), logits.double().detach()
    ab = torch.tensor([1.0, 0.0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([ab], lr=0.5, max_iter=100, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = bce(ab[0] * le + ab[1], torch.ones_like(le)) + bce(ab[0] * lu + ab[1], torch.zeros_like(lu))
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    a, b = (float(v) for v in ab.detach())
    return max(a, 0.0), b  # a negative scale would rank trusted samples last: use the shift alone


def check_common(folds: int, steps: int, batch_size: int) -> None:
    if folds < 2:
        raise ValueError(f"`folds` should be >= 2 (cross-fitting), got {folds}")
    if steps < 1:
        raise ValueError(f"`steps` should be >= 1, got {steps}")
    if batch_size < 1:
        raise ValueError(f"`batch_size` should be >= 1, got {batch_size}")

