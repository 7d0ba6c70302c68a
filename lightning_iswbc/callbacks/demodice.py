"""``DemoDICECallback``: the DemoDICE baseline (Kim et al., 2022) on ISW-BC's discriminator."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset
from typing_extensions import override

from lightning_iswbc.callbacks._base import WeightingCallback
from lightning_iswbc.data import TensorDictDataset, UnionDataset, fetch_batch, read_field
from lightning_iswbc.discriminator import Discriminator, InSampleDiscriminator, TargetEmbedding, check_penalty
from lightning_iswbc.functional.demodice import (
    demodice_advantage,
    demodice_nu_loss,
    demodice_reward,
    demodice_weights,
)
from lightning_iswbc.module import HasFeatures, require_method
from lightning_iswbc.sampler import ImportanceWeightedSampler

__all__ = ["DemoDICECallback"]


class DemoDICECallback(WeightingCallback):
    """DemoDICE's weights for a learner that reduces its loss with ``weighted_mean``.

    The cost network is ISW-BC's discriminator, an :class:`~lightning_iswbc.InSampleDiscriminator`
    (:attr:`cost`) trained the same way (expert 1 vs union 0, interpolate gradient penalty,
    coefficient 0.1 as published), one step per training step on a fresh expert batch and the
    union batch, as ISW-BC's joint schedule. Its
    logit is DemoDICE's reward. A second network ``ν(s)`` is trained every step on the
    union batch (see :mod:`lightning_iswbc.functional.demodice`), and the batch's samples
    are weighted by ``exp((adv - max adv) / (1 + α))`` over its mean, with ``ν`` and the cost
    network taken before their update. Union-wide weights (for the metrics and a sampler)
    are the same formula over the whole union, recomputed at each epoch end.

    Union samples need the next state (``next_input_key``) and, unless ``done_key`` is
    ``None``, a terminal flag; the initial states ``s₀`` come from the union's
    ``init_key`` flags or from ``initial_states``. So DemoDICE applies to trajectory data only.

    Args:
        expert: trusted samples.
        union: the union the learner trains on (from ``make_union``).
        input_key, target_key: batch keys of the state and the action.
        next_input_key: batch key of the next state ``s'``.
        done_key: batch key of the terminal flag (``None``: no terminal transitions).
        init_key: key of a per-sample flag marking initial states in the union.
        initial_states: the initial states as a tensor ``[n, *state_shape]``, instead of
            ``init_key``.
        target_embedding, num_classes, embedding_dim, hidden_sizes: the cost network, as
            for :class:`DiscriminatorCallback`.
        nu_hidden_sizes: widths of ``ν``'s hidden layers (256-256 published).
        shared_backbone: feed both networks ``pl_module.features(s)`` (gradient stopped).
        alpha: DemoDICE's α (0 at the published code's head).
        gamma: discount γ (0.99).
        gp_coef: the cost network's interpolate gradient-penalty coefficient (0.1).
        nu_gp_coef: coefficient of ``mean ||∇ν||²`` on union states and expert/union
            interpolates (1e-4).
        optimizer_kwargs: the cost network's Adam keyword arguments (lr 3e-4).
        nu_optimizer_kwargs: ``ν``'s Adam keyword arguments (lr 3e-4).
        sampler: apply the union-wide weights by resampling instead of loss weighting.
        inference_batch_size: batch size of the union-wide pass.
        seed: seed of initialisation and draws.
        name: distinguishes two instances in a checkpoint.
    """

    def __init__(
        self,
        expert: Dataset[Any] | Mapping[str, Tensor],
        union: UnionDataset,
        *,
        input_key: str = "obs",
        target_key: str = "action",
        next_input_key: str = "next_obs",
        done_key: str | None = "done",
        init_key: str | None = "is_init",
        initial_states: Tensor | None = None,
        target_embedding: str | TargetEmbedding = "identity",
        num_classes: int | None = None,
        embedding_dim: int | None = None,
        hidden_sizes: Sequence[int] = (256, 256),
        nu_hidden_sizes: Sequence[int] = (256, 256),
        shared_backbone: bool = False,
        batch_size: int = 256,
        alpha: float = 0.0,
        gamma: float = 0.99,
        gp_coef: float = 0.1,
        nu_gp_coef: float = 1e-4,
        optimizer_kwargs: dict[str, Any] | None = None,
        nu_optimizer_kwargs: dict[str, Any] | None = None,
        sampler: ImportanceWeightedSampler | None = None,
        inference_batch_size: int = 4096,
        seed: int = 0,
        name: str = "",
    ) -> None:
        super().__init__(expert, union, input_key=input_key, target_key=target_key, batch_size=batch_size,
                         sampler=sampler, seed=seed, name=name)  # fmt: skip
        check_penalty("interpolates", gp_coef, 1)
        if alpha <= -1:
            raise ValueError(f"`alpha` should be > -1, got {alpha}")
        if not 0 <= gamma < 1:
            raise ValueError(f"`gamma` should be in [0, 1), got {gamma}")
        if nu_gp_coef < 0:
            raise ValueError(f"`nu_gp_coef` should be >= 0, got {nu_gp_coef}")
        sample = self.expert[0]
        needed = [next_input_key] + ([done_key] if done_key is not None else [])
        if initial_states is None:
            if init_key is None:
                raise ValueError("DemoDICE needs initial states: pass `init_key` (a flag in the samples) or `initial_states`")
            needed.append(init_key)
        for key in needed:
            if key not in sample:
                raise KeyError(
                    f"DemoDICE needs trajectory data: the samples have no key {key!r} (keys: {sorted(sample)}); "
                    "add next states, terminal flags and initial-state flags to the data, or set "
                    "`next_input_key` / `done_key` / `init_key` / `initial_states`"
                )
        self.target_embedding, self.num_classes, self.embedding_dim = target_embedding, num_classes, embedding_dim
        self.hidden_sizes, self.shared_backbone, self.gp_coef = tuple(hidden_sizes), shared_backbone, gp_coef
        self.optimizer_kwargs = {"lr": 3e-4} if optimizer_kwargs is None else dict(optimizer_kwargs)
        self.inference_batch_size = inference_batch_size
        self.next_input_key, self.done_key, self.init_key = next_input_key, done_key, init_key
        self.alpha, self.gamma, self.nu_gp_coef = alpha, gamma, nu_gp_coef
        self.nu_hidden_sizes = tuple(nu_hidden_sizes)
        self.nu_optimizer_kwargs = {"lr": 3e-4} if nu_optimizer_kwargs is None else dict(nu_optimizer_kwargs)
        self._initial_states: tuple[Dataset[Any], Tensor] | None = None
        if initial_states is not None:
            if len(initial_states) == 0:
                raise ValueError("`initial_states` is empty: DemoDICE needs at least one initial state")
            self._initial_states = (TensorDictDataset({input_key: initial_states}), torch.arange(len(initial_states)))
        #: The cost network (ISW-BC's in-sample discriminator), built at setup.
        self.cost: InSampleDiscriminator | None = None
        self.nu: nn.Module | None = None
        self._nu_optimizer: torch.optim.Optimizer | None = None

    @property
    def discriminator(self) -> Discriminator | None:
        """The cost network's :class:`Discriminator` (``None`` before setup)."""
        return None if self.cost is None else self.cost.network

    # ----------------------------------------------------------------- Lightning hooks
    @override
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if self.shared_backbone:
            require_method(pl_module, HasFeatures, "shared_backbone=True")
        if self._initial_states is None:
            self._initial_states = self._collect_initial_states()
        if self.cost is None:
            emb = self._make_target_embedding(self.target_embedding, self.num_classes, self.embedding_dim)
            self.cost = InSampleDiscriminator.build(
                self._encoded_dim(pl_module), emb, hidden_sizes=self.hidden_sizes, seed=self.seed,
                optimizer_kwargs=self.optimizer_kwargs, gradient_penalty="interpolates", gp_coef=self.gp_coef,
                generator=lambda step: self._step_generator(2, step), all_reduce_grads=self._all_reduce_grads,
            )  # fmt: skip
        self.cost.to(self._device)
        if self.nu is None:
            self.nu = self._build_nu(pl_module)
        self.nu.to(self._device)
        if self._nu_optimizer is None:
            self._nu_optimizer = torch.optim.Adam(self.nu.parameters(), **self.nu_optimizer_kwargs)
        self._apply_pending_state()

    @override
    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._weights is None and self.sampler is not None:
            # Resampling: the first epoch needs weights to draw by. The cost network has not been
            # fitted yet, so its ranking says nothing.
            self._refresh_union_weights(pl_module, check_ranking=False)

    @override
    def state_dict(self) -> dict[str, Any]:
        assert self.cost is not None and self.nu is not None and self._nu_optimizer is not None
        return {**self._base_state(), **self.cost.state_dict(), "nu": self.nu.state_dict(),
                "nu_optimizer": self._nu_optimizer.state_dict()}  # fmt: skip

    def _load(self, state: dict[str, Any]) -> None:
        assert self.cost is not None and self.nu is not None and self._nu_optimizer is not None
        if "discriminator" not in state or "nu" not in state:
            raise ValueError("this checkpoint was not written by DemoDICECallback (it has no cost network or no ν); "
                             "resume it with the callback that wrote it")  # fmt: skip
        self.cost.load_state_dict(state)
        self.nu.load_state_dict(state["nu"])
        self._nu_optimizer.load_state_dict(state["nu_optimizer"])
        self._load_base_state(state)

    # ----------------------------------------------------------------- the rule
    def batch_weights(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: dict[str, Any], index: Tensor) -> Tensor:
        nu, opt, cost = self.nu, self._nu_optimizer, self.cost
        assert nu is not None and opt is not None and cost is not None and self._initial_states is not None
        self._check_transition_keys(batch)
        n = len(index)
        expert = self._draw(self.expert, n, self._step_generator(0, cost.num_steps))
        g = self._step_generator(3, cost.num_steps)
        s, s_next = self._encode(pl_module, batch[self.input_key]), self._encode(pl_module, batch[self.next_input_key])
        s_expert = self._encode(pl_module, expert[self.input_key])  # once for the cost step and ν's penalty
        # The cost step; the union batch's pre-update logits are the reward.
        reward = demodice_reward(cost.step(s_expert, expert[self.target_key], s, batch[self.target_key]))
        s0 = self._encode(pl_module, self._draw_initial_states(n, g))
        with torch.enable_grad():
            values = self._nu(torch.cat([s, s_next, s0]))
            v, v_next, v0 = values[:n], values[n : 2 * n], values[2 * n :]
            adv = demodice_advantage(reward, v, v_next, self._done(batch), self.gamma)
            loss = demodice_nu_loss(adv, v0, self.alpha, self.gamma)
            total = loss
            if self.nu_gp_coef > 0:
                total = total + self.nu_gp_coef * self._nu_penalty(s_expert, s, g)
            opt.zero_grad(set_to_none=True)
            total.backward()
        if not torch.isfinite(total):
            raise FloatingPointError(
                f"DemoDICE's nu loss became {total.item()}: check the inputs for NaN/inf, or lower `nu_optimizer_kwargs['lr']`"
            )
        self._all_reduce_grads(nu.parameters())
        opt.step()
        if self._log_due(trainer):
            pl_module.log_dict({**cost.last_metrics, "dice/nu_loss": loss.detach(), "dice/adv_mean": adv.detach().mean()},
                               on_step=True, on_epoch=False, batch_size=n)
        return demodice_weights(adv, self.alpha)

    def weights_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._refresh_union_weights(pl_module)

    def _refresh_union_weights(self, pl_module: pl.LightningModule, check_ranking: bool = True) -> None:
        """Every union sample's DemoDICE weight under the current cost network and ν."""
        cost = self.cost
        assert cost is not None

        def adv_of(b: dict[str, Any]) -> Tensor:
            s, s_next = self._encode(pl_module, b[self.input_key]), self._encode(pl_module, b[self.next_input_key])
            r = demodice_reward(cost.logits(s, b[self.target_key]))
            values = self._nu(torch.cat([s, s_next]))
            return demodice_advantage(r, values[: len(s)], values[len(s) :], self._done(b), self.gamma)

        self._set_union_weights(demodice_weights(self._over_union(adv_of, self.inference_batch_size), self.alpha),
                                check_ranking=check_ranking)

    # ----------------------------------------------------------------- pieces
    def _nu(self, s: Tensor) -> Tensor:
        assert self.nu is not None
        return self.nu(s.float().flatten(1)).squeeze(-1)

    def _nu_penalty(self, s_expert: Tensor, s_union: Tensor, g: torch.Generator) -> Tensor:
        """``mean ||∇ν||²`` on the union states and on expert/union interpolates."""
        u = torch.rand(len(s_union), *([1] * (s_union.dim() - 1)), generator=g).to(s_union)
        x = torch.cat([s_union.detach(), u * s_expert.detach().to(s_union) + (1 - u) * s_union.detach()]).float()
        x.requires_grad_(True)
        (grad,) = torch.autograd.grad(self._nu(x).sum(), x, create_graph=True)
        return grad.flatten(1).pow(2).sum(dim=1).mean()

    def _done(self, batch: dict[str, Any]) -> Tensor | None:
        return None if self.done_key is None else batch[self.done_key]

    def _check_transition_keys(self, batch: dict[str, Any]) -> None:
        for key in (self.next_input_key, self.done_key):
            if key is not None and key not in batch:
                raise KeyError(
                    f"DemoDICECallback needs {key!r} in every union batch (keys: {sorted(batch)}); "
                    "the loader or collate function dropped it"
                )

    def _collect_initial_states(self) -> tuple[Dataset[Any], Tensor]:
        """(dataset, indices) of the initial states: the union and its ``init_key`` flags,
        read with one tensor op for tensor unions and in batches otherwise."""
        assert self.init_key is not None
        column = read_field(self.union, self.init_key, self.inference_batch_size)
        assert column is not None, "checked at construction: every union sample has init_key"
        idx = column.bool().reshape(-1).nonzero().reshape(-1)
        if len(idx) == 0:
            raise ValueError(
                f"no union sample has {self.init_key!r} set, so DemoDICE has no initial states; flag the first "
                "transition of each trajectory, or pass `initial_states`"
            )
        return self.union, idx

    def _draw_initial_states(self, n: int, g: torch.Generator) -> Tensor:
        assert self._initial_states is not None
        source, idx = self._initial_states
        pick = idx[torch.randint(len(idx), (n,), generator=g)]
        return self._to_device(fetch_batch(source, pick))[self.input_key]

    def _build_nu(self, pl_module: pl.LightningModule) -> nn.Module:
        dims = [self._encoded_dim(pl_module), *self.nu_hidden_sizes]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + 1)
            # No last-layer bias, as published (a constant cancels out of ν's loss anyway).
            return nn.Sequential(*layers, nn.Linear(dims[-1], 1, bias=False))
