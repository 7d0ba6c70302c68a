"""Training speed: steps/s with the replay input pipeline vs synthetic batches already on the device.

The ratio ``pipeline / synthetic`` says whether the loader (building 4-frame stacks from
single frames) limits training: near 1, the network is the bottleneck.

    python -m recipes.atari.speed --batch-size 256 --steps 20 --out runs/atari_speed.json

``--compile`` also times the policy (and the shared-backbone discriminator, which reads the
same encoder) with its CNN torso compiled by ``torch.compile`` (``--compile-mode
reduce-overhead`` uses CUDA graphs on a GPU). ``recipes/atari/gpu_check.sh`` runs the grid.
"""

from __future__ import annotations

import argparse
import json
import time

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from lightning_iswbc import batch_collate
from recipes.atari.replay import BYTES_PER_TRANSITION, ReplayData, ReplayUnion, SplitBatchSampler
from recipes.atari.train import AtariPolicy, Config, weighting_callback


class _Clock(L.Callback):
    """Wall time of the steps after ``warmup`` (skips Lightning's start-up)."""

    def __init__(self, warmup: int) -> None:
        self.warmup, self.t0, self.t1, self.n = warmup, 0.0, 0.0, 0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.strategy.root_device.type == "cuda":
            torch.cuda.synchronize()
        if batch_idx + 1 == self.warmup:
            self.t0 = time.perf_counter()
        elif batch_idx + 1 > self.warmup:
            self.t1, self.n = time.perf_counter(), self.n + 1


def _fake_data(per_buffer: int, num_actions: int, seed: int = 0) -> ReplayData:
    rng = np.random.default_rng(seed)

    def buf():
        term = (rng.random(per_buffer) < 0.002).astype(np.uint8)
        return {"observation": rng.integers(0, 256, (per_buffer, 84, 84), dtype=np.uint8),
                "action": rng.integers(num_actions, size=per_buffer).astype(np.int32), "terminal": term}  # fmt: skip

    union = ReplayUnion(buf(), [buf() for _ in range(4)])
    return ReplayData(union=union, expert=union.expert_data, num_actions=num_actions)


def measure(
    method: str,
    synthetic: bool,
    data: ReplayData,
    batch_size: int,
    steps: int,
    accelerator: str,
    compile_mode: str | None = None,
    warmup: int = 3,
) -> float:
    """Policy steps per second of ``method`` (bc, nbcu, iswbc_paper), over ``steps`` timed steps.

    ``compile_mode``: ``None`` (eager) or a ``torch.compile`` mode (``default``,
    ``reduce-overhead``, ``max-autotune``) for the policy's CNN torso, compiled in place;
    the ``warmup`` steps before the clock starts absorb the compilation.
    """
    cfg = Config(method=method, batch_size=batch_size, steps=steps + warmup)
    policy = AtariPolicy(data.num_actions, l2=1e-4 if method.startswith("iswbc") else 0.0)
    if compile_mode is not None:
        policy.encoder.compile(mode=compile_mode)
    clock = _Clock(warmup=warmup)
    cb = weighting_callback(cfg, data)
    trainer = L.Trainer(max_steps=cfg.steps, accelerator=accelerator, devices=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        callbacks=[clock] + ([cb] if cb else []))  # fmt: skip
    ranges = [(0, len(data.expert))] if method == "bc" else data.union.buffer_ranges
    ds = data.expert if method == "bc" else data.union
    sampler = SplitBatchSampler(ranges, batch_size, cfg.steps)
    if synthetic:
        device = torch.device("cuda" if accelerator != "cpu" and torch.cuda.is_available() else "cpu")
        b = {k: v.to(device) for k, v in ds.__getitems__(next(iter(sampler))).items()}
        # The same ready batch every step: no indexing, no stacking, no host-to-device copy.
        loader = DataLoader(
            [b] * cfg.steps,
            batch_size=None,
            collate_fn=lambda x: {k: v.clone() if k == "index" else v for k, v in x.items()},
        )
    else:
        loader = DataLoader(ds, batch_sampler=sampler, collate_fn=batch_collate)
    trainer.fit(policy, loader)
    return clock.n / (clock.t1 - clock.t0)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--steps", type=int, default=20, help="timed steps per measurement")
    p.add_argument("--per-buffer", type=int, default=2000, help="transitions per replay buffer (5 buffers)")
    p.add_argument("--methods", default="nbcu,iswbc_paper")
    p.add_argument("--accelerator", default="auto")
    p.add_argument("--compile", action="store_true", help="also time the policy with a torch.compile'd CNN torso")
    p.add_argument("--compile-mode", default="default", help="torch.compile mode (reduce-overhead: CUDA graphs)")
    p.add_argument("--out", default="runs/atari_speed.json")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    data = _fake_data(args.per_buffer, num_actions=9)
    t0 = time.perf_counter()
    n = 20
    sampler = SplitBatchSampler(data.union.buffer_ranges, args.batch_size, n)
    for idx in sampler:
        data.union.__getitems__(idx)
    result = {"batch_size": args.batch_size, "bytes_per_transition": BYTES_PER_TRANSITION,
              "loader_batches_per_s": n / (time.perf_counter() - t0), "torch_threads": torch.get_num_threads(),
              "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"}  # fmt: skip
    for m in args.methods.split(","):
        real = measure(m, False, data, args.batch_size, args.steps, args.accelerator)
        synth = measure(m, True, data, args.batch_size, args.steps, args.accelerator)
        result[m] = {"pipeline_steps_per_s": real, "synthetic_steps_per_s": synth, "ratio": real / synth}
        if args.compile:
            creal = measure(m, False, data, args.batch_size, args.steps, args.accelerator, args.compile_mode)
            csynth = measure(m, True, data, args.batch_size, args.steps, args.accelerator, args.compile_mode)
            result[m].update({"compile_mode": args.compile_mode, "compiled_pipeline_steps_per_s": creal,
                              "compiled_synthetic_steps_per_s": csynth})  # fmt: skip
        print(m, result[m], flush=True)
    print(json.dumps(result, indent=1))
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
