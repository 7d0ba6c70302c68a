"""The GPU check of issue 12, in one call that fits a lent machine's 8 minutes.

1. Steps/s of the ALE Nature-CNN policy at batch 256 for NBCU and ISW-BC (shared-backbone,
   joint): the replay pipeline (stacks of 4 built from single frames at sampling time) vs
   one synthetic batch already on the device, each eager and with the CNN torso compiled by
   ``torch.compile`` (and NBCU with ``mode="reduce-overhead"``, CUDA graphs, if time is left).
   Measured by :func:`recipes.atari.speed.measure`.
2. As much of one paper-configuration run as the time left allows: ISW-BC, noisy expert,
   5 buffers × 100k transitions (the paper's K; synthetic random frames unless ``--data``
   names real DQN Replay checkpoints 45..49), batch 256, Adam 2.5e-4, L2 1e-4, depth-3
   discriminator, weights clipped at 5, threshold 0.2, for at most 200k steps cut at the
   time budget (``Trainer(max_time=...)``). It records the steps done, steps/s and the hours
   200k steps would take. No evaluation episodes (no time, and synthetic frames have no game).

Every number is written to ``<out>/gpu_check.json`` as soon as it exists, so a run cut short
still leaves what it measured; a measurement that fails is recorded with its error.

    python -m recipes.atari.gpu_check --out "$OUT"              # on the GPU machine
    python -m recipes.atari.gpu_check --cpu-smoke --out /tmp/x   # tiny, on a CPU, to check it runs
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time
import traceback

import lightning as L
import numpy as np
import torch

from recipes.atari.replay import ReplayData, ReplayUnion, load_setting
from recipes.atari.speed import _Clock, _fake_data, measure
from recipes.atari.train import AtariPolicy, Config, train_loader, weighting_callback


def _write(path: str, result: dict) -> None:
    with open(path + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
    os.replace(path + ".tmp", path)


def _noisy_fake_data(per_buffer: int, num_actions: int, seed: int = 0) -> ReplayData:
    """5 buffers of random uint8 frames; buffer 1 (checkpoint 45) flagged as the corrupted one."""
    rng = np.random.default_rng(seed)

    def buf():
        return {"observation": rng.integers(0, 256, (per_buffer, 84, 84), dtype=np.uint8),
                "action": rng.integers(num_actions, size=per_buffer).astype(np.int32),
                "terminal": (rng.random(per_buffer) < 0.002).astype(np.uint8)}  # fmt: skip

    flags = torch.zeros(4 * per_buffer, dtype=torch.bool)
    flags[:per_buffer] = True
    union = ReplayUnion(buf(), [buf() for _ in range(4)], flags)
    return ReplayData(union=union, expert=union.expert_data, num_actions=num_actions)


class _Progress(_Clock):
    """The clock, and every ``every`` steps the steps done and the rate so far, handed to ``report``."""

    def __init__(self, warmup: int, every: int, report) -> None:
        super().__init__(warmup)
        self.every, self.report, self.start = every, report, time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        if (batch_idx + 1) % self.every == 0:
            rate = self.n / (self.t1 - self.t0) if self.n > 0 and self.t1 > self.t0 else None
            self.report({"steps_so_far": batch_idx + 1, "seconds_so_far": round(time.perf_counter() - self.start, 1),
                         "steps_per_s_so_far": rate})  # fmt: skip


def paper_run(cfg: Config, data: ReplayData, seconds: float, accelerator: str, report=lambda _: None) -> dict:
    """Train ``cfg`` (at most ``cfg.steps``) for at most ``seconds``; what it did. ``report`` gets the progress."""
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    policy = AtariPolicy(data.num_actions, lr=cfg.lr, l2=cfg.iswbc_l2 if cfg.method.startswith("iswbc") else 0.0)
    cb = weighting_callback(cfg, data)
    clock = _Progress(warmup=20, every=200 if cfg.batch_size >= 64 else 10, report=report)
    trainer = L.Trainer(
        max_steps=cfg.steps, max_time=datetime.timedelta(seconds=max(1.0, seconds)), accelerator=accelerator, devices=1,
        logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[clock] + ([cb] if cb else []),
    )  # fmt: skip
    t0 = time.perf_counter()
    trainer.fit(policy, train_loader(cfg, data))
    wall = time.perf_counter() - t0
    done = int(trainer.global_step)
    rate = clock.n / (clock.t1 - clock.t0) if clock.n > 0 and clock.t1 > clock.t0 else None
    out = {"method": cfg.method, "setting": cfg.setting, "batch_size": cfg.batch_size, "steps_asked": cfg.steps,
           "steps_done": done, "wall_s": round(wall, 2), "steps_per_s_after_warmup": rate,
           "hours_for_200k_steps": None if not rate else round(200_000 / rate / 3600, 3),
           "num_workers": cfg.num_workers, "union_transitions": len(data.union),
           "train_nll_last": float(trainer.callback_metrics.get("train/nll", float("nan")))}  # fmt: skip
    if cb is not None and hasattr(cb, "weight_metrics"):
        out.update({k: round(v, 4) for k, v in cb.weight_metrics().items()})
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=os.environ.get("OUT", "runs/gpu_check"), help="folder of gpu_check.json (default $OUT)")
    p.add_argument("--cpu-smoke", action="store_true", help="tiny sizes on the CPU: checks that the script runs")
    p.add_argument("--budget-s", type=float, default=420.0, help="wall-clock seconds for everything (the machine gives 8 min)")
    p.add_argument("--speed-budget-s", type=float, default=240.0, help="of which, at most, the speed grid")
    p.add_argument("--data", help="a directory with DQN Replay checkpoints 45..49 (default: synthetic frames)")
    p.add_argument("--num-workers", type=int, default=4, help="loader workers of the paper-configuration run")
    args = p.parse_args(argv)
    start = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "gpu_check.json")
    smoke = args.cpu_smoke
    accelerator = "cpu" if smoke else "auto"
    batch, steps, per_buffer = (16, 3, 300) if smoke else (256, 100, 2000)
    paper_per_buffer = 500 if smoke else 100_000
    cuda = torch.cuda.is_available() and not smoke
    result: dict = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "cpu_smoke": smoke,
        "device": torch.cuda.get_device_name() if cuda else "cpu", "torch": torch.__version__,
        "lightning": L.__version__, "cuda": torch.version.cuda, "python": platform.python_version(),
        "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "speed": {"batch_size": batch, "timed_steps": steps, "per_buffer": per_buffer, "rows": []},
    }  # fmt: skip
    _write(path, result)
    torch.manual_seed(0)
    data = _fake_data(per_buffer, num_actions=9)
    grid = [(m, synth, mode) for mode in (None, "default") for m in ("nbcu", "iswbc_paper") for synth in (False, True)]
    if cuda:
        grid += [("nbcu", True, "reduce-overhead"), ("nbcu", False, "reduce-overhead")]
    for method, synth, mode in grid:
        elapsed = time.perf_counter() - start
        row = {"method": method, "input": "synthetic on-device" if synth else "replay pipeline", "compile": mode or "eager"}
        if elapsed > args.speed_budget_s:
            row["skipped"] = f"speed budget spent ({elapsed:.0f} s)"
        else:
            t0 = time.perf_counter()
            try:
                # Compiled runs get more warm-up steps: the first ones compile (and, with CUDA graphs, record).
                row["steps_per_s"] = measure(
                    method, synth, data, batch, steps, accelerator, mode, warmup=3 if mode is None else 10
                )
            except Exception as err:  # record and go on: one failing variant must not lose the others
                row["error"] = f"{type(err).__name__}: {err}"[:2000]
                row["traceback"] = traceback.format_exc()[-3000:]
            row["wall_s"] = round(time.perf_counter() - t0, 1)
        result["speed"]["rows"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "traceback"}), flush=True)
        _write(path, result)
    del data

    # The paper configuration, for the time that is left.
    cfg = Config(method="iswbc_paper", setting="noisy_expert", steps=200_000, batch_size=256 if not smoke else batch,
                 first=100_000, accelerator=accelerator, num_workers=0 if smoke else args.num_workers)  # fmt: skip
    t0 = time.perf_counter()
    try:
        if args.data:
            pdata = load_setting(args.data, "noisy_expert", first=cfg.first, num_actions=None, seed=cfg.seed)
            source = f"DQN Replay checkpoints 45..49 in {args.data}"
        else:
            pdata = _noisy_fake_data(paper_per_buffer, num_actions=9)
            source = f"synthetic random frames, 5 x {paper_per_buffer} transitions"
        load_s = time.perf_counter() - t0
        left = args.budget_s - (time.perf_counter() - start) - 60  # for start-up, the full-union weight passes, writing
        run = {"data": source, "data_load_s": round(load_s, 1), "time_budget_s": round(left, 1)}
        result["paper_run"] = run
        _write(path, result)
        if left < 20:
            run["skipped"] = f"{left:.0f} s left"
        else:

            def report(progress: dict) -> None:  # a hard stop during the run still leaves its progress
                run.update(progress)
                _write(path, result)

            run.update(paper_run(cfg, pdata, left, accelerator, report))
    except Exception as err:
        result.setdefault("paper_run", {})["error"] = f"{type(err).__name__}: {err}"[:2000]
        result["paper_run"]["traceback"] = traceback.format_exc()[-3000:]
    if cuda:
        result["max_memory_allocated_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
    result["total_s"] = round(time.perf_counter() - start, 1)
    _write(path, result)
    print(json.dumps({k: v for k, v in result.items() if k != "speed"}, indent=1), flush=True)
    print(f"wrote {path}", flush=True)


if __name__ == "__main__":
    main()
