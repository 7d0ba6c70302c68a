"""Worker for the 2-process DDP test (run as a script; Lightning re-launches it per rank).

Usage: python tests/ddp_worker.py OUT_DIR MAX_EPOCHS [CKPT_TO_RESUME]
With ISWBC_ESTIMATOR=factorised (or conditional, or mixture, product or pooled: continuous actions and a linear
policy) the callback uses that cross-fitted estimator, refitted every epoch, instead of the
paper's joint discriminator; with ISWBC_ESTIMATOR=demodice it is DemoDICECallback (its cost network,
the same in-sample discriminator, and ν) on trajectory data.
Each rank writes OUT_DIR/rank{r}.pt with the union weights, the indices it trained on per
epoch, the sampler's global draw per epoch, and the final parameters.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent / "callbacks"))
from helpers import TinyClassifier, TinyRegressor, action_noise_problem, label_noise_problem  # noqa: E402
from test_demodice import chain_problem  # noqa: E402

from lightning_iswbc import (  # noqa: E402
    DemoDICE,
    DemoDICECallback,
    DiscriminatorCallback,
    ImportanceWeightedSampler,
    PaperDiscriminator,
    batch_collate,
    make_union,
)
from lightning_iswbc.estimators import (  # noqa: E402
    ConditionalRatio,
    EpisodePooled,
    FactorisedClassifierRatio,
    MixtureActionRatio,
    ProductRatio,
    RatioEstimator,
)


class SeenRecorder:
    """Mixin for a learner: records, per epoch, the union indices this rank trained on."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: dict[int, list[int]] = {}

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        self.seen.setdefault(self.current_epoch, []).extend(batch["index"].tolist())  # type: ignore[attr-defined]
        return super().training_step(batch, batch_idx)  # type: ignore[misc]


class Recorder(SeenRecorder, TinyClassifier):
    pass


class RegressionRecorder(SeenRecorder, TinyRegressor):
    pass


class ChainRecorder(RegressionRecorder):
    """The same linear policy on the chain problem's 2-d states."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Linear(2, 2)


class DrawRecorder(L.Callback):
    def __init__(self, sampler: ImportanceWeightedSampler) -> None:
        self.sampler, self.draws = sampler, {}

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.draws[trainer.current_epoch] = list(self.sampler)


def main(out: Path, max_epochs: int, ckpt: str | None) -> None:
    torch.set_num_threads(1)
    mixture = os.environ.get("ISWBC_ESTIMATOR") in ("mixture", "product", "pooled")  # continuous actions
    demodice = os.environ.get("ISWBC_ESTIMATOR") == "demodice"  # trajectories
    expert, supp, bad = chain_problem() if demodice else action_noise_problem() if mixture else label_noise_problem()
    if os.environ.get("ISWBC_ESTIMATOR") == "pooled":  # episodes of 16 samples
        for d in (expert, supp):
            d["is_init"] = torch.arange(len(d["obs"])) % 16 == 0
    union = make_union(expert, supp, is_corrupted=bad)
    sampler = ImportanceWeightedSampler(torch.ones(len(union)), num_samples=256, seed=3)
    cb: DiscriminatorCallback | DemoDICECallback
    if demodice:
        cb = DemoDICECallback(expert, union, DemoDICE(hidden_sizes=(16,), nu_hidden_sizes=(16,)), sampler=sampler)
    elif mixture:
        est_m: RatioEstimator = MixtureActionRatio(folds=3, steps=20, refine_steps=20, rounds=1, batch_size=16,
                                                   hidden_sizes=(8,))  # fmt: skip
        if os.environ["ISWBC_ESTIMATOR"] == "product":
            est_m = ProductRatio(ConditionalRatio(folds=3, steps=20, batch_size=16, hidden_sizes=(8,)), est_m)
        elif os.environ["ISWBC_ESTIMATOR"] == "pooled":
            est_m = EpisodePooled(est_m)
        cb = DiscriminatorCallback(expert, union, target_embedding="identity", estimator=est_m, schedule="refresh",
                                   refresh_every_n_epochs=1, sampler=sampler)
    elif os.environ.get("ISWBC_ESTIMATOR") in ("factorised", "conditional"):
        est = (FactorisedClassifierRatio(folds=3, steps=20, refine_steps=20, rounds=1, batch_size=16, hidden_sizes=(8,))
               if os.environ["ISWBC_ESTIMATOR"] == "factorised"
               else ConditionalRatio(folds=3, steps=20, batch_size=16, hidden_sizes=(8,)))
        cb = DiscriminatorCallback(expert, union, target_embedding="onehot", estimator=est, schedule="refresh",
                                   refresh_every_n_epochs=1, sampler=sampler)
    else:
        cb = DiscriminatorCallback(expert, union, PaperDiscriminator(hidden_sizes=(16,), gradient_penalty="interpolates"),
                                   target_embedding="onehot", schedule="joint", sampler=sampler)
    draws = DrawRecorder(sampler)
    model = ChainRecorder() if demodice else RegressionRecorder() if mixture else Recorder()
    trainer = L.Trainer(
        accelerator="cpu", devices=2, strategy="ddp", max_epochs=max_epochs, logger=False,
        enable_progress_bar=False, enable_model_summary=False,
        callbacks=[cb, draws, ModelCheckpoint(dirpath=out / "ckpt", save_last=True, every_n_epochs=1)],
    )
    trainer.fit(model, DataLoader(union, batch_size=32, sampler=sampler, collate_fn=batch_collate), ckpt_path=ckpt)
    # The union-wide pass is sharded: record which union samples this rank computed itself.
    computed: list[int] = []

    def record(batch: dict) -> torch.Tensor:
        computed.extend(batch["index"].tolist())
        return batch["index"].float()

    gathered = cb.context(model).over_union(record, 50)
    torch.save(
        {
            "computed": computed,
            "gathered": gathered,
            "weights": cb.weights,
            "seen": model.seen,
            "draws": draws.draws,
            "params": [p.detach().clone() for p in model.parameters()],
            "disc": [] if cb.discriminator is None else [p.detach().clone() for p in cb.discriminator.parameters()]
            + ([p.detach().clone() for p in cb.rule.nu.parameters()] if isinstance(cb, DemoDICECallback) and cb.rule.nu else []),
        },
        out / f"rank{trainer.global_rank}.pt",
    )
    # Lightning leaves the process group alive after fit; without this, gloo's worker threads can
    # outlive the interpreter and abort the process at exit ("terminate called without an active
    # exception", SIGABRT; seen once in CI, on 2026-12-17).
    if torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else None)
