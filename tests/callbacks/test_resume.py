"""Interrupted and resumed from a checkpoint == uninterrupted: weights, draws, parameters."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers import TinyClassifier, label_noise_problem, quiet_trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader

from lightning_iswbc import (
    DiscriminatorCallback,
    ImportanceWeightedSampler,
    OneHotEmbedding,
    PaperDiscriminator,
    SeededShuffleSampler,
    batch_collate,
    make_union,
)


def run(out: Path, epochs: int, schedule: str, resampling: bool, ckpt: Path | None = None,  # type: ignore[no-untyped-def]
        shuffle: bool = False):  # fmt: skip
    expert, supp, bad = label_noise_problem()
    union = make_union(expert, supp, is_corrupted=bad)
    sampler = ImportanceWeightedSampler(torch.ones(len(union)), num_samples=192, seed=1) if resampling else None
    joint = schedule == "joint"
    est = PaperDiscriminator(steps=None if joint else 30, batch_size=None if joint else 32, hidden_sizes=(16,),
                             gradient_penalty="interpolates")
    cb = DiscriminatorCallback(expert, union, est, target_embedding="onehot", schedule=schedule, sampler=sampler)
    model = TinyClassifier()
    order = SeededShuffleSampler(len(union), seed=5) if shuffle else sampler
    loader = DataLoader(union, batch_size=32, collate_fn=batch_collate, sampler=order, shuffle=False)
    trainer = quiet_trainer(max_epochs=epochs, callbacks=[cb, ModelCheckpoint(dirpath=out, save_last=True)],
                            enable_checkpointing=True)
    trainer.fit(model, loader, ckpt_path=ckpt)
    return cb, model, sampler


@pytest.mark.parametrize(("schedule", "resampling"), [("joint", True), ("refresh", False), ("pretrain", True)])
def test_resume_is_exact(tmp_path: Path, schedule: str, resampling: bool) -> None:
    cb_full, model_full, s_full = run(tmp_path / "full", 4, schedule, resampling)
    run(tmp_path / "part", 2, schedule, resampling)
    cb_res, model_res, s_res = run(tmp_path / "res", 4, schedule, resampling, ckpt=tmp_path / "part" / "last.ckpt")
    assert cb_full.weights is not None and cb_res.weights is not None
    assert torch.equal(cb_full.weights, cb_res.weights)
    assert cb_res.estimator.num_steps == cb_full.estimator.num_steps > 0
    for a, b in zip(model_full.parameters(), model_res.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(cb_full.discriminator.parameters(), cb_res.discriminator.parameters()):  # type: ignore[union-attr]
        assert torch.equal(a, b)
    if resampling:
        assert list(s_full) == list(s_res)  # type: ignore[arg-type]
    # The resumed run trained only the last two epochs: the model saw half the batches.
    assert len(model_res.seen_weights) * 2 == len(model_full.seen_weights)


@pytest.mark.parametrize("change", ["same_size_other_content", "bigger", "smaller", "other_trusted"])
def test_resume_with_other_data_is_refused_by_name(tmp_path: Path, change: str) -> None:
    expert, supp, _ = label_noise_problem()

    def fit(e: dict, s: dict, out: Path, ckpt: Path | None = None) -> None:
        union = make_union(e, s)
        cb = DiscriminatorCallback(e, union, "paper@hidden_sizes=8", target_embedding=OneHotEmbedding(2),
                                   schedule="joint")  # fmt: skip
        trainer = quiet_trainer(max_epochs=1, callbacks=[cb, ModelCheckpoint(dirpath=out, save_last=True)],
                                enable_checkpointing=True)  # fmt: skip
        trainer.fit(TinyClassifier(), DataLoader(union, batch_size=32, collate_fn=batch_collate), ckpt_path=ckpt)

    fit(expert, supp, tmp_path / "a")
    e2, s2 = dict(expert), dict(supp)
    if change == "same_size_other_content":
        s2["action"] = 1 - supp["action"]
    elif change == "bigger":
        s2 = {k: torch.cat([v, v[:10]]) for k, v in supp.items()}
    elif change == "smaller":
        s2 = {k: v[:-10] for k, v in supp.items()}
    else:
        e2 = {k: v.flip(0) for k, v in expert.items()}
    part = "expert" if change == "other_trusted" else "union"
    with pytest.raises(ValueError, match=f"written for another {part}.*Resume with the same data"):
        fit(e2, s2, tmp_path / "b", ckpt=tmp_path / "a" / "last.ckpt")


def test_resume_with_the_seeded_shuffle_is_exact(tmp_path: Path) -> None:
    # shuffle=True draws from the global RNG, which a checkpoint does not restore; this sampler
    # is a pure function of (seed, epoch).
    cb_full, model_full, _ = run(tmp_path / "full", 4, "joint", False, shuffle=True)
    run(tmp_path / "part", 2, "joint", False, shuffle=True)
    cb_res, model_res, _ = run(tmp_path / "res", 4, "joint", False, ckpt=tmp_path / "part" / "last.ckpt", shuffle=True)
    assert cb_full.weights is not None and cb_res.weights is not None
    assert torch.equal(cb_full.weights, cb_res.weights)
    for a, b in zip(model_full.parameters(), model_res.parameters()):
        assert torch.equal(a, b)
    assert len(model_res.seen_weights) * 2 == len(model_full.seen_weights)
