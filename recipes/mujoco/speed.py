"""Training speed: NBCU and ISW-BC through Lightning against a minimal plain-PyTorch loop.

Same data (the noisy-expert union of a generated data set, or random tensors of the
same shape with ``--synthetic``), same network (tanh-Gaussian MLP 256-256), batch 256,
Adam 3e-4, one thread. The variants are measured in interleaved rounds so that a load
change on a shared machine hits all of them alike; the table gives the median over
rounds of steps/s after ``--warmup`` steps, and each variant's ratio to the plain loop::

    python -m recipes.mujoco.speed --steps 1000 --rounds 3

Variants: ``plain_nbcu`` (no Lightning, no DataLoader: index tensors, step Adam),
``plain_iswbc_joint`` (the same loop plus one discriminator step with the interpolate
penalty, written with ``lightning_iswbc.functional``), ``lightning_nbcu``,
``lightning_iswbc_joint`` (``DiscriminatorCallback`` with the paper's discriminator, joint,
interpolate GP) and
``lightning_iswbc_pretrain`` (pretrain schedule; the discriminator's pretraining is
not counted, it happens before the timed steps), and what the joint step is made of:
``lightning_iswbc_joint_nogp`` (no gradient penalty), ``lightning_iswbc_joint_every2`` /
``_every4`` (one discriminator step every 2 / 4 batches, ``PaperDiscriminator(update_every=)``),
``lightning_iswbc_joint_lazygp4`` (the penalty on every 4th discriminator step, ``gp_every``),
their combination, and ``lightning_demodice`` (``DemoDICECallback``; needs ``--synthetic``
or data with next states). ``total_nbcu`` and ``total_iswbc_default`` time whole runs of
``--total-steps`` steps from the start of training, so the default estimator's fit before the
first step is counted: the ratio of the two is the default ISW-BC's cost per step::

    python -m recipes.mujoco.speed --variants total_nbcu,total_iswbc_default --rounds 3
"""

from __future__ import annotations

import argparse
import statistics
import time

import lightning as L
import torch
from torch.utils.data import DataLoader, RandomSampler

from lightning_iswbc import (
    DemoDICECallback,
    Discriminator,
    DiscriminatorCallback,
    IdentityEmbedding,
    PaperDiscriminator,
    batch_collate,
    make_union,
)
from lightning_iswbc.functional import (
    discriminator_loss,
    gradient_penalty_interpolates,
    importance_weights,
)
from recipes.mujoco.policy import PolicyModule, TanhGaussian

BATCH = 256


class _Clock(L.Callback):
    """Wall time between the end of batch ``warmup`` and the end of training."""

    def __init__(self, warmup: int) -> None:
        self.warmup, self.t0, self.t1 = warmup, 0.0, 0.0

    def on_train_start(self, trainer, *args) -> None:
        if self.warmup < 0:  # a "total" variant: from before the weights are fitted
            self.t0 = time.perf_counter()

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.warmup:
            self.t0 = time.perf_counter()
        self.t1 = time.perf_counter()


def plain(expert: dict, supp: dict, steps: int, warmup: int, joint: bool) -> float:
    torch.manual_seed(0)
    obs = torch.cat([expert["obs"], supp["obs"]])
    act = torch.cat([expert["action"], supp["action"]])
    n, ne = len(obs), len(expert["obs"])
    pi = TanhGaussian(obs.shape[1], act.shape[1])
    opt = torch.optim.Adam(pi.parameters(), lr=3e-4)
    disc = Discriminator(obs.shape[1], IdentityEmbedding(act.shape[1]))
    dopt = torch.optim.Adam(disc.parameters(), lr=3e-4)
    for i in range(steps + warmup):
        if i == warmup:
            t0 = time.perf_counter()
        idx = torch.randint(n, (BATCH,))
        o, a = obs[idx], act[idx]
        w = None
        if joint:
            e = torch.randint(ne, (BATCH,))
            ze, zu = disc.head_input(obs[e], act[e]), disc.head_input(o, a)
            lu = disc.head(zu)
            w = importance_weights(lu.detach())
            loss_d = discriminator_loss(disc.head(ze), lu) + gradient_penalty_interpolates(disc.head, ze, zu)
            dopt.zero_grad()
            loss_d.backward()
            dopt.step()
        lp = pi.log_prob(o, a)
        loss = -(lp if w is None else w * lp).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return steps / (time.perf_counter() - t0)


def lightning(expert: dict, supp: dict, steps: int, warmup: int, schedule: str | None, **paper_kwargs) -> float:
    """Steps/s of a Lightning run; ``schedule``: ``None`` (NBCU), ``demodice``, ``default`` (the
    callback's default estimator, fitted before training) or the paper's discriminator's schedule,
    with ``paper_kwargs`` for :class:`~lightning_iswbc.PaperDiscriminator`."""
    torch.manual_seed(0)
    union = make_union(expert, supp)
    module = PolicyModule(expert["obs"].shape[1], expert["action"].shape[1])
    callbacks: list[L.Callback] = [_Clock(warmup)]
    if schedule == "demodice":
        callbacks.append(DemoDICECallback(expert, union))
    elif schedule == "default":
        callbacks.append(DiscriminatorCallback(expert, union))
    elif schedule is not None:
        paper = PaperDiscriminator(**{"steps": 50 if schedule == "pretrain" else 0, "gradient_penalty": "interpolates",
                                      **paper_kwargs})  # fmt: skip
        callbacks.append(DiscriminatorCallback(expert, union, paper, schedule=schedule))
    total = steps + max(warmup, 0)
    sampler = RandomSampler(union, replacement=True, num_samples=total * BATCH)
    loader = DataLoader(union, batch_size=BATCH, sampler=sampler, collate_fn=batch_collate)
    trainer = L.Trainer(
        max_steps=total,
        callbacks=callbacks,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
        devices=1,
    )
    trainer.fit(module, loader)
    clock = callbacks[0]
    return (steps if warmup < 0 else steps - 1) / (clock.t1 - clock.t0)


def load(synthetic: bool, env: str) -> tuple[dict, dict]:
    keys = ("obs", "action", "next_obs", "done", "is_init")
    if synthetic:
        g = torch.Generator().manual_seed(0)

        def fake(n: int) -> dict:
            return {"obs": torch.randn(n, 11, generator=g), "action": torch.rand(n, 3, generator=g) * 2 - 1,
                    "next_obs": torch.randn(n, 11, generator=g), "done": torch.zeros(n),
                    "is_init": torch.arange(n) % 1000 == 0}

        return fake(50), fake(15000)
    from recipes.mujoco.train import Config, load_data

    data = load_data(Config(env=env, setting="noisy_expert"))
    return {k: data.expert[k] for k in keys}, {k: data.supplementary[k] for k in keys}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="timed steps per measurement")
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--total-steps", type=int, default=6000,
                   help="steps of the total_* variants (the recipe's budget), timed with the weights' fit")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--variants", default="", help="comma-separated subset of the variants (default: all)")
    p.add_argument("--synthetic", action="store_true", help="random tensors of Hopper's shapes instead of data")
    args = p.parse_args()
    torch.set_num_threads(1)
    expert, supp = load(args.synthetic, args.env)
    variants = {
        "plain_nbcu": lambda: plain(expert, supp, args.steps, args.warmup, joint=False),
        "plain_iswbc_joint": lambda: plain(expert, supp, args.steps, args.warmup, joint=True),
        "lightning_nbcu": lambda: lightning(expert, supp, args.steps, args.warmup, None),
        "lightning_iswbc_joint": lambda: lightning(expert, supp, args.steps, args.warmup, "joint"),
        "lightning_iswbc_pretrain": lambda: lightning(expert, supp, args.steps, args.warmup, "pretrain"),
        # What the joint step's cost is made of, and the cheaper joint settings:
        "lightning_iswbc_joint_nogp": lambda: lightning(expert, supp, args.steps, args.warmup, "joint",
                                                        gradient_penalty=None),
        "lightning_iswbc_joint_every2": lambda: lightning(expert, supp, args.steps, args.warmup, "joint",
                                                          update_every=2),
        "lightning_iswbc_joint_every4": lambda: lightning(expert, supp, args.steps, args.warmup, "joint",
                                                          update_every=4),
        "lightning_iswbc_joint_lazygp4": lambda: lightning(expert, supp, args.steps, args.warmup, "joint",
                                                           gp_every=4),
        "lightning_iswbc_joint_every2_lazygp4": lambda: lightning(expert, supp, args.steps, args.warmup, "joint",
                                                                  update_every=2, gp_every=4),
        "lightning_demodice": lambda: lightning(expert, supp, args.steps, args.warmup, "demodice"),
        # Whole runs, timed from the start of training: the default estimator's fit is included.
        "total_nbcu": lambda: lightning(expert, supp, args.total_steps, -1, None),
        "total_iswbc_default": lambda: lightning(expert, supp, args.total_steps, -1, "default"),
    }
    if args.variants:
        variants = {k: variants[k] for k in args.variants.split(",")}
    rates: dict[str, list[float]] = {k: [] for k in variants}
    for r in range(args.rounds):
        for name, fn in variants.items():
            rates[name].append(fn())
            print(f"round {r} {name}: {rates[name][-1]:.0f} steps/s", flush=True)
    base_name = "plain_nbcu" if "plain_nbcu" in rates else next(iter(rates))
    base = statistics.median(rates[base_name])
    print(f"\n| variant | steps/s (median of {args.rounds}) | × {base_name} |\n|---|---|---|")
    for name, rs in rates.items():
        m = statistics.median(rs)
        print(f"| {name} | {m:.0f} | {m / base:.2f} |")
    if "total_nbcu" in rates and "total_iswbc_default" in rates:
        cost = statistics.median(a / b for a, b in zip(rates["total_nbcu"], rates["total_iswbc_default"]))
        print(f"\nthe default ISW-BC's wall time per step, fit included: {cost:.2f}× NBCU's (target ≤ 1.25)")


if __name__ == "__main__":
    main()
