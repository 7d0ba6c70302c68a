"""DemoDICE: formulas by hand, the callback's batch weights, its data errors, resume, and that it
tells clean from corrupted transitions on a small trajectory problem."""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import pytest
import torch
from helpers import quiet_trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from torch import nn
from torch.utils.data import DataLoader

from lightning_iswbc import DemoDICE, DemoDICECallback, batch_collate, make_union, weighted_mean
from lightning_iswbc.functional import demodice_advantage, demodice_nu_loss, demodice_reward, demodice_weights


def test_demodice_formulas_by_hand() -> None:
    # r = -log(1/sigmoid(D) - 1) == D
    d = torch.tensor([-1.5, 0.0, 2.0])
    by_definition = -torch.log(1 / torch.sigmoid(d) - 1)
    torch.testing.assert_close(demodice_reward(d), by_definition)
    # adv = r + gamma (1 - done) nu' - nu: [1 + 0.9*2 - 0.5, 0 + 0 - 1]
    adv = demodice_advantage(torch.tensor([1.0, 0.0]), torch.tensor([0.5, 1.0]), torch.tensor([2.0, 3.0]),
                             done=torch.tensor([0.0, 1.0]), gamma=0.9)
    torch.testing.assert_close(adv, torch.tensor([2.3, -1.0]))
    # (1 + a) log(e^{2.3/1.5} + e^{-1/1.5}) + 0.1 * mean([1, 3])
    expected = 1.5 * math.log(math.exp(2.3 / 1.5) + math.exp(-1 / 1.5)) + 0.1 * 2.0
    loss = demodice_nu_loss(adv, torch.tensor([1.0, 3.0]), alpha=0.5, gamma=0.9)
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    # weights: exp((adv - max) / (1 + a)) / mean
    raw = [math.exp((2.3 - 2.3) / 1.5), math.exp((-1 - 2.3) / 1.5)]
    w = demodice_weights(adv, alpha=0.5)
    torch.testing.assert_close(w, torch.tensor([r / (sum(raw) / 2) for r in raw]))
    assert w.mean().item() == pytest.approx(1.0)


def test_demodice_formula_errors() -> None:
    with pytest.raises(ValueError, match="`gamma` should be in"):
        demodice_advantage(torch.zeros(1), torch.zeros(1), torch.zeros(1), gamma=1.0)
    with pytest.raises(ValueError, match="same per-sample shape"):
        demodice_advantage(torch.zeros(2), torch.zeros(2), torch.zeros(3))
    with pytest.raises(ValueError, match="`alpha` should be > -1"):
        demodice_weights(torch.zeros(2), alpha=-1.0)
    with pytest.raises(ValueError, match="at least one"):
        demodice_nu_loss(torch.zeros(0), torch.zeros(1))


def chain_problem(n_traj: int = 24, length: int = 16, seed: int = 0) -> tuple[dict, dict, torch.Tensor]:
    """2-d states, s' = s + 0.5 a. Expert acts a = -s; a third of the supplementary
    trajectories have uniform random actions (corrupted)."""
    g = torch.Generator().manual_seed(seed)

    def trajectories(n: int, noisy: torch.Tensor) -> dict:
        obs, act, nxt, done, init = [], [], [], [], []
        for i in range(n):
            s = torch.rand(2, generator=g) * 2 - 1
            for t in range(length):
                a = torch.rand(2, generator=g) * 2 - 1 if noisy[i] else (-s).clamp(-1, 1)
                s2 = s + 0.5 * a
                obs.append(s), act.append(a), nxt.append(s2)
                done.append(torch.tensor(float(t == length - 1))), init.append(torch.tensor(t == 0))
                s = s2
        return {"obs": torch.stack(obs), "action": torch.stack(act), "next_obs": torch.stack(nxt),
                "done": torch.stack(done), "is_init": torch.stack(init)}

    expert = trajectories(2, torch.zeros(2, dtype=torch.bool))
    noisy = torch.arange(n_traj) % 3 == 0
    supp = trajectories(n_traj, noisy)
    return expert, supp, noisy.repeat_interleave(length)


class TinyPolicy(L.LightningModule):
    """Gaussian policy with a fixed std; weighted NLL."""

    def __init__(self, lr: float = 1e-2) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.body = nn.Sequential(nn.Linear(2, 16), nn.ReLU())
        self.mu = nn.Linear(16, 2)
        self.lr = lr
        self.seen: list[dict] = []

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        self.seen.append({k: v.detach().clone() for k, v in batch.items()})
        nll = ((self.mu(self.features(batch["obs"])) - batch["action"]) ** 2).sum(1)
        return weighted_mean(nll, batch)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=self.lr)


def small_callback(expert: dict, union, **kwargs) -> DemoDICECallback:  # type: ignore[no-untyped-def]
    rule_keys = {"optimizer_kwargs", "nu_optimizer_kwargs", "init_key", "initial_states"}
    rule = DemoDICE(hidden_sizes=(32,), nu_hidden_sizes=(32,), **{k: v for k, v in kwargs.items() if k in rule_keys})
    return DemoDICECallback(expert, union, rule, **{k: v for k, v in kwargs.items() if k not in rule_keys})


def test_batch_weights_are_demodice_weights_of_the_pre_update_networks() -> None:
    expert, supp, bad = chain_problem()
    union = make_union(expert, supp, is_corrupted=bad)
    # Learning rates 0: the networks after training are those that weighted every batch.
    cb = small_callback(expert, union, optimizer_kwargs={"lr": 0.0}, nu_optimizer_kwargs={"lr": 0.0})
    model = TinyPolicy()
    loader = DataLoader(union, batch_size=64, shuffle=True, collate_fn=batch_collate)
    quiet_trainer(max_epochs=1, callbacks=[cb]).fit(model, loader)
    assert cb.rule.nu is not None and cb.discriminator is not None
    for b in model.seen[:3]:
        with torch.no_grad():
            r = cb.discriminator(b["obs"], b["action"])
            nu = cb.rule.nu
            adv = r + 0.99 * (1 - b["done"]) * nu(b["next_obs"]).squeeze(-1) - nu(b["obs"]).squeeze(-1)
            expected = torch.exp(adv - adv.max())
        torch.testing.assert_close(b["weight"], expected / expected.mean(), rtol=1e-5, atol=1e-6)
    # Union-wide weights exist after the epoch, with mean 1.
    assert cb.weights is not None and cb.weights.mean().item() == pytest.approx(1.0, rel=1e-4)


def test_demodice_prefers_clean_transitions() -> None:
    torch.manual_seed(0)
    expert, supp, bad = chain_problem()
    union = make_union(expert, supp, is_corrupted=bad)
    cb = small_callback(expert, union, optimizer_kwargs={"lr": 3e-3}, nu_optimizer_kwargs={"lr": 3e-3})
    loader = DataLoader(union, batch_size=64, shuffle=True, collate_fn=batch_collate)
    quiet_trainer(max_epochs=25, callbacks=[cb]).fit(TinyPolicy(), loader)
    m = cb.weight_metrics()
    assert m["weights/auc_clean_vs_corrupted"] > 0.8, m
    assert m["weights/mean_clean"] > 2 * m["weights/mean_corrupted"], m


def test_demodice_needs_trajectory_data() -> None:
    expert, supp, _ = chain_problem(n_traj=3)
    union = make_union(expert, supp)
    no_next = {k: v for k, v in expert.items() if k != "next_obs"}
    with pytest.raises(KeyError, match="needs trajectory data.*'next_obs'"):
        DemoDICECallback(no_next, make_union(no_next, {k: v for k, v in supp.items() if k != "next_obs"}))
    with pytest.raises(ValueError, match="needs initial states"):
        DemoDICECallback(expert, union, DemoDICE(init_key=None))
    no_init = {**supp, "is_init": torch.zeros_like(supp["is_init"])}
    cb = small_callback({**expert, "is_init": torch.zeros_like(expert["is_init"])},
                        make_union({**expert, "is_init": torch.zeros_like(expert["is_init"])}, no_init))
    with pytest.raises(ValueError, match="no union sample has 'is_init' set"):
        quiet_trainer(max_steps=1, callbacks=[cb]).fit(TinyPolicy(), DataLoader(union, batch_size=8, collate_fn=batch_collate))
    # Explicit initial states replace the flags.
    cb = small_callback(expert, union, init_key=None, initial_states=supp["obs"][:3])
    quiet_trainer(max_steps=2, callbacks=[cb]).fit(TinyPolicy(), DataLoader(union, batch_size=8, collate_fn=batch_collate))
    assert cb.rule.cost.num_steps == 2


def run(out: Path, epochs: int, ckpt: Path | None = None) -> tuple[DemoDICECallback, TinyPolicy]:
    expert, supp, bad = chain_problem(n_traj=6)
    union = make_union(expert, supp, is_corrupted=bad)
    cb = small_callback(expert, union)
    model = TinyPolicy()
    loader = DataLoader(union, batch_size=32, collate_fn=batch_collate)
    trainer = quiet_trainer(max_epochs=epochs, callbacks=[cb, ModelCheckpoint(dirpath=out, save_last=True)],
                            enable_checkpointing=True)
    trainer.fit(model, loader, ckpt_path=ckpt)
    return cb, model


def test_demodice_resume_is_exact(tmp_path: Path) -> None:
    cb_full, model_full = run(tmp_path / "full", 4)
    run(tmp_path / "part", 2)
    cb_res, model_res = run(tmp_path / "res", 4, ckpt=tmp_path / "part" / "last.ckpt")
    assert cb_full.weights is not None and cb_res.weights is not None
    assert torch.equal(cb_full.weights, cb_res.weights)
    for net_full, net_res in ((cb_full.rule.nu, cb_res.rule.nu), (cb_full.discriminator, cb_res.discriminator)):
        for a, b in zip(net_full.parameters(), net_res.parameters()):
            assert torch.equal(a, b)
    for a, b in zip(model_full.parameters(), model_res.parameters()):
        assert torch.equal(a, b)


class ListDataset(torch.utils.data.Dataset):
    """A map-style dataset of dict samples without ``__getitems__`` (the generic path)."""

    def __init__(self, tensors: dict) -> None:
        self.tensors_, self.n = tensors, len(next(iter(tensors.values())))

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return {k: v[i] for k, v in self.tensors_.items()}


def test_demodice_finds_initial_states_in_a_map_style_union() -> None:
    expert, supp, _ = chain_problem(n_traj=4, length=5)
    union = make_union(ListDataset(expert), ListDataset(supp))
    assert not hasattr(union, "tensors")
    cb = small_callback(expert, union, inference_batch_size=7)
    quiet_trainer(max_steps=2, callbacks=[cb]).fit(TinyPolicy(), DataLoader(union, batch_size=8, collate_fn=batch_collate))
    assert cb.rule._s0 is not None
    source, idx = cb.rule._s0
    # 2 expert + 4 supplementary trajectories of 5 steps: initial states at 0, 5, 10, ...
    assert source is union and idx.tolist() == [0, 5, 10, 15, 20, 25]
