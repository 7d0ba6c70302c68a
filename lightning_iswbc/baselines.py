"""The paper's baselines as components: DemoDICE (Kim et al., 2022) and DWBC (Xu et al., 2022).

Each holds its networks, optimisers, step and state, as
:class:`~lightning_iswbc.estimators.PaperDiscriminator` does; :class:`~lightning_iswbc.DemoDICECallback`
and :class:`~lightning_iswbc.DWBCCallback` only draw the batches and put the weights in. Unlike a
ratio estimator, both weight a batch by networks that step with the learner (and DWBC reads the
learner's own log-likelihood), so neither is fitted before training.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from lightning_iswbc.data import TensorDictDataset, fetch_batch, read_field
from lightning_iswbc.discriminator import TargetEmbedding, check_penalty
from lightning_iswbc.estimators.base import FitContext
from lightning_iswbc.estimators.paper import PaperDiscriminator
from lightning_iswbc.functional.demodice import demodice_advantage, demodice_nu_loss, demodice_reward, demodice_weights
from lightning_iswbc.functional.dwbc import dwbc_discriminator_loss, dwbc_weights

__all__ = ["DWBC", "DWBCDiscriminator", "DemoDICE"]


class DemoDICE:
    """DemoDICE's weights: a cost network (ISW-BC's discriminator, trained the same way: trusted 1 vs
    union 0, interpolate gradient penalty) whose logit is the reward, and a value network ``ν(s)``
    trained on the union batch; a batch is weighted by ``exp((adv − max adv) / (1 + α))`` over its
    mean, with both networks taken before their update (``lightning_iswbc.functional.demodice``).

    Union samples need the next state (``next_input_key``) and, unless ``done_key`` is ``None``, a
    terminal flag; the initial states ``s₀`` come from the union's ``init_key`` flags or from
    ``initial_states``. So DemoDICE applies to trajectory data only.

    Args:
        alpha: DemoDICE's α (0 at the published code's head).
        gamma: discount γ.
        gp_coef: the cost network's interpolate gradient-penalty coefficient (0.1 published).
        nu_gp_coef: coefficient of ``mean ||∇ν||²`` on union states and trusted/union interpolates.
        hidden_sizes, nu_hidden_sizes: widths of the cost network's and ``ν``'s hidden layers.
        optimizer_kwargs, nu_optimizer_kwargs: the two networks' Adam arguments (lr 3e-4).
        next_input_key, done_key, init_key: batch keys of ``s'``, the terminal flag (``None``: no
            terminal transitions) and the initial-state flag.
        initial_states: the initial states ``[n, *state_shape]``, instead of ``init_key``.
    """

    def __init__(self, alpha: float = 0.0, gamma: float = 0.99, gp_coef: float = 0.1, nu_gp_coef: float = 1e-4,
                 hidden_sizes: Sequence[int] = (256, 256), nu_hidden_sizes: Sequence[int] = (256, 256),
                 optimizer_kwargs: Mapping[str, Any] | None = None, nu_optimizer_kwargs: Mapping[str, Any] | None = None,
                 next_input_key: str = "next_obs", done_key: str | None = "done", init_key: str | None = "is_init",
                 initial_states: Tensor | None = None) -> None:  # fmt: skip
        check_penalty("interpolates", gp_coef, 1)
        if alpha <= -1:
            raise ValueError(f"`alpha` should be > -1, got {alpha}")
        if not 0 <= gamma < 1:
            raise ValueError(f"`gamma` should be in [0, 1), got {gamma}")
        if nu_gp_coef < 0:
            raise ValueError(f"`nu_gp_coef` should be >= 0, got {nu_gp_coef}")
        if initial_states is None and init_key is None:
            raise ValueError("DemoDICE needs initial states: pass `init_key` (a flag in the samples) or `initial_states`")
        if initial_states is not None and len(initial_states) == 0:
            raise ValueError("`initial_states` is empty: DemoDICE needs at least one initial state")
        if initial_states is not None and init_key not in (None, "is_init"):
            raise ValueError("give DemoDICE its initial states one way: `initial_states` or `init_key`, not both")
        self.alpha, self.gamma, self.gp_coef, self.nu_gp_coef = alpha, gamma, gp_coef, nu_gp_coef
        self.hidden_sizes, self.nu_hidden_sizes = tuple(hidden_sizes), tuple(nu_hidden_sizes)
        self.optimizer_kwargs, self.nu_optimizer_kwargs = optimizer_kwargs, nu_optimizer_kwargs
        self.next_input_key, self.done_key, self.init_key = next_input_key, done_key, init_key
        self.initial_states = initial_states
        #: The cost network (the paper's discriminator, stepped with the learner).
        self.cost = PaperDiscriminator(steps=0, hidden_sizes=hidden_sizes, gradient_penalty="interpolates",
                                       gp_coef=gp_coef, optimizer_kwargs=optimizer_kwargs)  # fmt: skip
        self.nu: nn.Module | None = None
        self.nu_optimizer: torch.optim.Optimizer | None = None
        self._s0: tuple[Dataset[Any], Tensor] | None = None

    def required_keys(self) -> list[str]:
        """The sample keys DemoDICE reads besides ``x`` and ``y``."""
        keys = [self.next_input_key] + ([self.done_key] if self.done_key is not None else [])
        return keys + ([self.init_key] if self.initial_states is None and self.init_key is not None else [])

    def prepare(self, ctx: FitContext) -> None:
        """Build both networks for ``ctx``'s data (once) and find the initial states."""
        self.cost.prepare(ctx)
        if self.nu is None:
            dims = [ctx.input_dim(), *self.nu_hidden_sizes]
            layers: list[nn.Module] = []
            for a, b in zip(dims[:-1], dims[1:]):
                layers += [nn.Linear(a, b), nn.ReLU()]
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(ctx.seed + 1)
                # No last-layer bias, as published (a constant cancels out of ν's loss anyway).
                self.nu = nn.Sequential(*layers, nn.Linear(dims[-1], 1, bias=False))
            kwargs = {"lr": 3e-4} if self.nu_optimizer_kwargs is None else dict(self.nu_optimizer_kwargs)
            self.nu_optimizer = torch.optim.Adam(self.nu.parameters(), **kwargs)
        self.nu.to(ctx.device)
        if self._s0 is None:
            self._s0 = self._initial_state_source(ctx)

    def _initial_state_source(self, ctx: FitContext) -> tuple[Dataset[Any], Tensor]:
        if self.initial_states is not None:
            return TensorDictDataset({ctx.input_key: self.initial_states}), torch.arange(len(self.initial_states))
        assert self.init_key is not None
        column = read_field(ctx.union, self.init_key, ctx.inference_batch_size)
        if column is None:
            raise KeyError(f"DemoDICE reads initial states from the union's {self.init_key!r} flags, which its samples lack")
        idx = column.bool().reshape(-1).nonzero().reshape(-1)
        if len(idx) == 0:
            raise ValueError(f"no union sample has {self.init_key!r} set, so DemoDICE has no initial states; flag the first "
                             "transition of each trajectory, or pass `initial_states`")  # fmt: skip
        return ctx.union, idx

    def _v(self, s: Tensor) -> Tensor:
        assert self.nu is not None
        return self.nu(s.float().flatten(1)).squeeze(-1)

    def _done(self, batch: Mapping[str, Any]) -> Tensor | None:
        return None if self.done_key is None else batch[self.done_key]

    def step(self, ctx: FitContext, expert: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        """One cost step and one ``ν`` step on a trusted batch and a union batch; the union batch's
        weights (from both networks before their update) and the step's metrics."""
        self.prepare(ctx)
        nu, opt, cost = self.nu, self.nu_optimizer, self.cost
        assert nu is not None and opt is not None and self._s0 is not None
        for key in (self.next_input_key, self.done_key):
            if key is not None and key not in batch:
                raise KeyError(f"DemoDICE needs {key!r} in every union batch (keys: {sorted(batch)}); "
                               "the loader or collate function dropped it")  # fmt: skip
        n = len(batch[ctx.target_key])
        g = ctx.generator(3, cost.num_steps)
        s, s_next, s_expert = ctx.x(batch), ctx.encode(batch[self.next_input_key].to(ctx.device)), ctx.x(expert)
        reward = demodice_reward(cost.step(ctx, expert, batch))  # the union batch's pre-update logits
        source, idx = self._s0
        s0 = ctx.encode(ctx.to_device(fetch_batch(source, idx[torch.randint(len(idx), (n,), generator=g)]))[ctx.input_key])
        with torch.enable_grad():
            values = self._v(torch.cat([s, s_next, s0]))
            v, v_next, v0 = values[:n], values[n : 2 * n], values[2 * n :]
            adv = demodice_advantage(reward, v, v_next, self._done(batch), self.gamma)
            loss = demodice_nu_loss(adv, v0, self.alpha, self.gamma)
            total = loss + (self.nu_gp_coef * self._nu_penalty(s_expert, s, g) if self.nu_gp_coef > 0 else 0.0)
            opt.zero_grad(set_to_none=True)
            total.backward()
        if not torch.isfinite(total):
            raise FloatingPointError(f"DemoDICE's nu loss became {total.item()}: check the inputs for NaN/inf, "
                                     "or lower `nu_optimizer_kwargs['lr']`")  # fmt: skip
        ctx.all_reduce_grads(nu.parameters())
        opt.step()
        metrics = {**cost.last_metrics, "dice/nu_loss": loss.detach(), "dice/adv_mean": adv.detach().mean()}
        return demodice_weights(adv, self.alpha), metrics

    def _nu_penalty(self, s_expert: Tensor, s_union: Tensor, g: torch.Generator) -> Tensor:
        """``mean ||∇ν||²`` on the union states and on trusted/union interpolates."""
        u = torch.rand(len(s_union), *([1] * (s_union.dim() - 1)), generator=g).to(s_union)
        x = torch.cat([s_union.detach(), u * s_expert.detach().to(s_union) + (1 - u) * s_union.detach()]).float()
        x.requires_grad_(True)
        (grad,) = torch.autograd.grad(self._v(x).sum(), x, create_graph=True)
        return grad.flatten(1).pow(2).sum(dim=1).mean()

    def union_weights(self, ctx: FitContext) -> Tensor:
        """Every union sample's weight under the current networks (one pass, no step)."""
        self.prepare(ctx)

        def adv_of(b: dict[str, Any]) -> Tensor:
            s, s_next = ctx.x(b), ctx.encode(b[self.next_input_key].to(ctx.device))
            r = demodice_reward(self.cost.logits(ctx, b))
            values = self._v(torch.cat([s, s_next]))
            return demodice_advantage(r, values[: len(s)], values[len(s) :], self._done(b), self.gamma)

        return demodice_weights(ctx.over_union(adv_of), self.alpha)

    def state_dict(self) -> dict[str, Any]:
        assert self.nu is not None and self.nu_optimizer is not None
        return {**self.cost.state_dict(), "nu": self.nu.state_dict(), "nu_optimizer": self.nu_optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        assert self.nu is not None and self.nu_optimizer is not None
        if "discriminator" not in state or "nu" not in state:
            raise ValueError("this checkpoint was not written by DemoDICE (it has no cost network or no ν); "
                             "resume it with the callback that wrote it")  # fmt: skip
        self.cost.load_state_dict(state)
        self.nu.load_state_dict(state["nu"])
        self.nu_optimizer.load_state_dict(state["nu_optimizer"])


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


class DWBC:
    """DWBC's weights: a positive-unlabelled discriminator ``d(x, y, log π)`` that reads the learner's
    own log-likelihood, updated every ``update_every`` steps; ``w_E`` on trusted samples and ``w_O``
    on the others (``lightning_iswbc.functional.dwbc``).

    Args:
        alpha: weight of the trusted BC term (7.5 published).
        eta: class prior of the positive-unlabelled loss (0.5 published).
        update_every: discriminator update period in training steps (100 published).
        optimizer_kwargs: Adam's arguments (default lr 1e-4, weight decay 0.005).
    """

    def __init__(self, alpha: float = 7.5, eta: float = 0.5, update_every: int = 100,
                 optimizer_kwargs: Mapping[str, Any] | None = None) -> None:  # fmt: skip
        if not 0 < eta < 1:
            raise ValueError(f"`eta` should be in (0, 1), got {eta}")
        if update_every < 1:
            raise ValueError(f"`update_every` should be >= 1, got {update_every}")
        self.alpha, self.eta, self.update_every, self.optimizer_kwargs = alpha, eta, update_every, optimizer_kwargs
        self.discriminator: DWBCDiscriminator | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.num_steps = 0

    def prepare(self, ctx: FitContext, log_prob_dim: int) -> None:
        """Build the discriminator (once), initialised from ``ctx.seed``."""
        if self.discriminator is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(ctx.seed)
                self.discriminator = DWBCDiscriminator(ctx.input_dim(), ctx.target_embedding, log_prob_dim)
            kwargs = {"lr": 1e-4, "weight_decay": 0.005} if self.optimizer_kwargs is None else dict(self.optimizer_kwargs)
            self.optimizer = torch.optim.Adam(self.discriminator.parameters(), **kwargs)
        self.discriminator.to(ctx.device)

    def weights(self, ctx: FitContext, expert: Mapping[str, Any], batch: Mapping[str, Any], lp_expert: Tensor,
                lp_batch: Tensor, other: Tensor) -> tuple[Tensor, Tensor]:  # fmt: skip
        """``(w_E, w_O)`` of a trusted batch and a union batch whose non-trusted samples are ``other``,
        after an update step when one is due."""
        disc = self.discriminator
        assert disc is not None, "call prepare(ctx, log_prob_dim) first"
        d_e = disc(ctx.x(expert), expert[ctx.target_key], lp_expert)
        d_u = disc(ctx.x(batch), batch[ctx.target_key], lp_batch)
        if self.num_steps % self.update_every == 0 and other.any():
            assert self.optimizer is not None
            with torch.enable_grad():
                loss = dwbc_discriminator_loss(d_e, d_u[other], eta=self.eta)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
            ctx.all_reduce_grads(disc.parameters())
            self.optimizer.step()
        self.num_steps += 1
        return dwbc_weights(d_e, d_u, alpha=self.alpha, eta=self.eta)

    def state_dict(self) -> dict[str, Any]:
        assert self.discriminator is not None and self.optimizer is not None
        return {"discriminator": self.discriminator.state_dict(), "optimizer": self.optimizer.state_dict(),
                "num_steps": self.num_steps}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        assert self.discriminator is not None and self.optimizer is not None
        self.discriminator.load_state_dict(state["discriminator"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_steps = int(state["num_steps"])
