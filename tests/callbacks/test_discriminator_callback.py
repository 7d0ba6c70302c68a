"""DiscriminatorCallback end to end through a Lightning Trainer."""

from __future__ import annotations

import math

import lightning as L
import pytest
import torch
from helpers import TinyClassifier, label_noise_problem, quiet_trainer
from torch import nn
from torch.utils.data import DataLoader

from lightning_iswbc import (
    DiscriminatorCallback,
    ImportanceWeightedSampler,
    OneHotEmbedding,
    PaperDiscriminator,
    RandomProjectionEmbedding,
    WeightPostprocess,
    batch_collate,
    make_union,
    weighted_mean,
)


def loader(union, **kw) -> DataLoader:  # type: ignore[no-untyped-def]
    kw.setdefault("batch_size", 64)
    return DataLoader(union, collate_fn=batch_collate, **kw)


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    ra, rb = a.argsort().argsort().double(), b.argsort().argsort().double()
    return float(torch.corrcoef(torch.stack([ra, rb]))[0, 1])


def test_two_gaussians_weights_rank_correlate_with_true_ratio() -> None:
    # Expert x ~ N(1, 1), supplementary x ~ N(-1, 1): d_E/d_U is known in closed form.
    g = torch.Generator().manual_seed(0)
    n_e, n_s = 500, 2000
    xe, xs = torch.randn(n_e, 1, generator=g) + 1, torch.randn(n_s, 1, generator=g) - 1
    zeros = lambda n: torch.zeros(n, dtype=torch.long)  # noqa: E731  (a constant label: the ratio is over x)
    union = make_union({"obs": xe, "action": zeros(n_e)}, {"obs": xs, "action": zeros(n_s)})
    cb = DiscriminatorCallback(
        {"obs": xe, "action": zeros(n_e)}, union,
        PaperDiscriminator(steps=400, hidden_sizes=(32, 32), batch_size=256, optimizer_kwargs={"lr": 3e-3}),
        target_embedding=OneHotEmbedding(2), schedule="pretrain",
    )
    quiet_trainer(max_epochs=1, limit_train_batches=1, callbacks=[cb]).fit(TinyClassifier(in_dim=1), loader(union))
    x = union.tensors["obs"][:, 0].double()
    p_e, p_s = torch.exp(-0.5 * (x - 1) ** 2), torch.exp(-0.5 * (x + 1) ** 2)
    true_ratio = p_e / ((n_e * p_e + n_s * p_s) / (n_e + n_s))
    assert cb.weights is not None
    assert spearman(cb.weights.double(), true_ratio) > 0.95
    # ... and the level is right too: a calibrated ratio, not just a ranking.
    assert torch.corrcoef(torch.stack([cb.weights.double(), true_ratio]))[0, 1] > 0.9


@pytest.mark.parametrize("schedule", ["pretrain", "joint", "refresh"])
def test_schedules_weight_corrupted_samples_down(schedule: str) -> None:
    expert, supp, bad = label_noise_problem()
    union = make_union(expert, supp, is_corrupted=bad)
    est = PaperDiscriminator(steps=None if schedule == "joint" else 300, batch_size=None if schedule == "joint" else 64,
                             hidden_sizes=(32,), optimizer_kwargs={"lr": 3e-3}, gradient_penalty="interpolates")
    cb = DiscriminatorCallback(expert, union, est, target_embedding="onehot", schedule=schedule)
    model = TinyClassifier()
    epochs = 30 if schedule == "joint" else 2
    quiet_trainer(max_epochs=epochs, callbacks=[cb]).fit(model, loader(union, shuffle=True))
    m = cb.weight_metrics()
    assert m["weights/mean_clean"] > m["weights/mean_corrupted"]
    assert m["weights/auc_clean_vs_corrupted"] > 0.75
    assert 0 < m["weights/ess"] <= 1
    assert model.seen_weights and all(torch.isfinite(w).all() for w in model.seen_weights)


def test_pretrain_batch_weights_are_the_union_weights_at_index() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, PaperDiscriminator(steps=20, hidden_sizes=(8,)), target_embedding="onehot",
                               schedule="pretrain", postprocess=WeightPostprocess(clip_max=3.0))
    model = TinyClassifier()
    quiet_trainer(max_epochs=1, callbacks=[cb]).fit(model, loader(union, shuffle=False))
    assert cb.weights is not None
    seen = torch.cat(model.seen_weights)
    torch.testing.assert_close(seen, cb.weights)
    assert seen.max() <= 3.0


def test_joint_disc_update_every_steps_the_discriminator_on_every_kth_batch() -> None:
    expert, supp, bad = label_noise_problem()
    union = make_union(expert, supp, is_corrupted=bad)
    cb = DiscriminatorCallback(expert, union, PaperDiscriminator(hidden_sizes=(8,), update_every=3),
                               target_embedding="onehot", schedule="joint")
    model = TinyClassifier()
    quiet_trainer(max_epochs=2, callbacks=[cb]).fit(model, loader(union))  # 5 batches per epoch
    assert cb.estimator.num_steps == 4  # batches 0, 3, 6, 9 of 10
    assert len(model.seen_weights) == 10 and all(torch.isfinite(w).all() for w in model.seen_weights)


def test_lazy_gradient_penalty_is_applied_on_every_kth_discriminator_step(monkeypatch) -> None:
    import lightning_iswbc.estimators.paper as mod

    calls: list[int] = []
    real = mod.gradient_penalty_interpolates

    def spy(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(cb.estimator.num_steps)
        return real(*args, **kwargs)

    monkeypatch.setattr(mod, "gradient_penalty_interpolates", spy)
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    est = PaperDiscriminator(steps=9, hidden_sizes=(8,), gradient_penalty="interpolates", gp_every=4, batch_size=16)
    cb = DiscriminatorCallback(expert, union, est, target_embedding="onehot", schedule="pretrain")
    quiet_trainer(max_steps=1, callbacks=[cb]).fit(TinyClassifier(), loader(union))
    assert calls == [0, 4, 8]


def test_metrics_are_logged_with_namespaces() -> None:
    expert, supp, bad = label_noise_problem()
    union = make_union(expert, supp, is_corrupted=bad)
    cb = DiscriminatorCallback(expert, union, PaperDiscriminator(hidden_sizes=(8,)), target_embedding="onehot",
                               schedule="joint")
    trainer = quiet_trainer(max_epochs=1, callbacks=[cb])
    trainer.fit(TinyClassifier(), loader(union))
    for key in ("disc/loss", "disc/acc_expert", "disc/acc_union", "weights/ess", "weights/mean_expert",
                "weights/mean_supplementary", "weights/max", "weights/auc_clean_vs_corrupted"):
        assert key in trainer.callback_metrics, key


def test_sampler_mode_draws_by_weight_and_sets_unit_batch_weights() -> None:
    expert, supp, bad = label_noise_problem()
    union = make_union(expert, supp, is_corrupted=bad)
    sampler = ImportanceWeightedSampler(torch.ones(len(union)), num_samples=len(union), seed=0)
    est = PaperDiscriminator(steps=300, hidden_sizes=(32,), optimizer_kwargs={"lr": 3e-3})
    cb = DiscriminatorCallback(expert, union, est, target_embedding="onehot", schedule="pretrain", sampler=sampler)
    model = TinyClassifier()
    quiet_trainer(max_epochs=1, callbacks=[cb]).fit(model, loader(union, sampler=sampler))
    assert cb.weights is not None
    torch.testing.assert_close(sampler.weights.float(), cb.weights)
    assert all(torch.equal(w, torch.ones_like(w)) for w in model.seen_weights)
    drawn = torch.tensor(list(sampler))
    corrupted_share = union.is_corrupted[drawn].float().mean()  # type: ignore[index]
    assert corrupted_share < union.is_corrupted.float().mean() * 0.6  # type: ignore[union-attr]


def test_shared_backbone_reads_module_features_without_training_them() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, PaperDiscriminator(steps=5, hidden_sizes=()),
                               target_embedding=RandomProjectionEmbedding(2, dim=8), shared_backbone=True,
                               schedule="pretrain")
    model = TinyClassifier(lr=0.0)  # lr 0: any change to the backbone would come from the discriminator
    before = [p.clone() for p in model.body.parameters()]
    quiet_trainer(max_epochs=1, limit_train_batches=1, callbacks=[cb]).fit(model, loader(union))
    assert cb.discriminator is not None and cb.discriminator.input_dim == 16
    assert all(torch.equal(a, b) for a, b in zip(before, model.body.parameters()))


class NoFeatures(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Linear(4, 2)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return weighted_mean(nn.functional.cross_entropy(self.net(batch["obs"]), batch["action"], reduction="none"), batch)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_shared_backbone_without_features_says_what_to_add() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, target_embedding="onehot", shared_backbone=True, schedule="joint")
    with pytest.raises(TypeError, match=r"shared_backbone=True needs the LightningModule to define `features\(self, x\)"):
        quiet_trainer(max_epochs=1, callbacks=[cb]).fit(NoFeatures(), loader(union))


def test_batches_without_index_are_rejected() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, target_embedding="onehot", schedule="joint")
    plain = [{"obs": supp["obs"][:8], "action": supp["action"][:8]}]
    with pytest.raises(KeyError, match="carry `index`"):
        quiet_trainer(max_epochs=1, callbacks=[cb]).fit(TinyClassifier(), DataLoader(plain, batch_size=None))


def test_all_zero_weights_after_clipping_stop_training_with_a_reason() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, "paper@steps=2", target_embedding="onehot", schedule="pretrain",
                               postprocess=WeightPostprocess(clip_max=1e6, clip_min=1e5))
    with pytest.raises(ValueError, match="every importance weight is zero after clipping"):
        quiet_trainer(max_epochs=1, callbacks=[cb]).fit(TinyClassifier(), loader(union))


def test_all_zero_weights_in_the_joint_schedule_stop_at_the_first_batch() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, target_embedding="onehot", schedule="joint",
                               postprocess={"clip_max": 1e6, "clip_min": 1e5})
    trainer = quiet_trainer(max_epochs=1, callbacks=[cb])
    with pytest.raises(ValueError, match="every importance weight is zero after clipping"):
        trainer.fit(TinyClassifier(), loader(union))
    assert trainer.global_step == 0  # not after an epoch of all-zero batches


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"schedule": "sometimes"}, ValueError, "`schedule` should be"),
        ({"estimator": "paper@steps=-1"}, ValueError, "`steps` should be >= 0"),
        ({"estimator": "paper@gradient_penalty=wgan"}, ValueError, "cannot read the estimator option value 'wgan'"),
        ({"postprocess": {"clip_max": 0.1, "clip_min": 0.2}}, ValueError, "`clip_max` should be > `clip_min`"),
        ({"input_key": "state"}, KeyError, "no key 'state'"),
        ({"estimator": "paper@update_every=0"}, ValueError, "`update_every` should be >= 1"),
        ({"estimator": "paper@gp_every=0"}, ValueError, "`gp_every` should be >= 1"),
        ({"estimator": "conditional", "schedule": "joint"}, ValueError, "only the paper's in-sample discriminator"),
        ({"estimator": "paper@update_every=2", "schedule": "pretrain"}, ValueError, "spaces the steps of the joint"),
        ({"estimator": "paper@batch_size=32", "schedule": "joint"}, ValueError, "steps on the learner's own batches"),
        ({"estimator": "paper@refresh_steps=3", "schedule": "pretrain"}, ValueError, "nothing refreshes"),
        ({"refresh_every_n_epochs": 2}, ValueError, "nothing refreshes"),
        ({"estimator": "conditional@hidden=3"}, ValueError, "has no option 'hidden'; its options are marginal_power"),
        ({"estimator": "conditional@folds=3", "seed": 0, "postprocess": 3}, TypeError, "`postprocess` should be"),
    ],
)
def test_bad_settings_are_rejected(kwargs: dict, error: type, match: str) -> None:
    expert, supp, _ = label_noise_problem()
    with pytest.raises(error, match=match):
        DiscriminatorCallback(expert, make_union(expert, supp), **kwargs)


def test_empty_expert_and_wrong_union_are_rejected() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    with pytest.raises(ValueError, match="expert dataset is empty"):
        DiscriminatorCallback({"obs": torch.zeros(0, 4), "action": torch.zeros(0)}, union)
    with pytest.raises(TypeError, match="should be a UnionDataset"):
        DiscriminatorCallback(expert, supp)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="the sampler has 3 weights"):
        DiscriminatorCallback(expert, union, sampler=ImportanceWeightedSampler(torch.ones(3), 3))


def test_non_finite_logits_are_reported() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, "paper@steps=1", target_embedding="onehot", schedule="joint")
    trainer = quiet_trainer(max_epochs=1, callbacks=[cb])
    cb.setup(trainer, TinyClassifier(), "fit")
    assert cb.discriminator is not None
    with torch.no_grad():
        cb.discriminator.head_net[-1].bias.fill_(math.inf)
    with pytest.raises(ValueError, match="NaN or inf"):
        cb.postprocess(cb.estimator.union_logits(cb.context()))


def test_two_instances_have_distinct_state_keys() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    a = DiscriminatorCallback(expert, union, name="a")
    b = DiscriminatorCallback(expert, union, name="b")
    assert a.state_key != b.state_key
