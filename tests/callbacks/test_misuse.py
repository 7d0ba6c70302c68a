"""Misuses that would silently train the wrong thing stop with a message that names the fix."""

from __future__ import annotations

import pytest
import torch
from helpers import TinyClassifier, label_noise_problem, quiet_trainer
from torch import nn
from torch.utils.data import DataLoader

from lightning_iswbc import DiscriminatorCallback, ImportanceWeightedSampler, PaperDiscriminator, batch_collate, make_union


def callback(union, expert, **kw):  # type: ignore[no-untyped-def]
    return DiscriminatorCallback(expert, union, PaperDiscriminator(hidden_sizes=(8,)), target_embedding="onehot",
                                 schedule="joint", **kw)  # fmt: skip


class IgnoresWeight(TinyClassifier):
    """Averages its loss itself: the callback's weights never reach the gradient."""

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return nn.functional.cross_entropy(self.out(self.features(batch["obs"])), batch["action"])


class ReadsWeightByHand(TinyClassifier):
    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        loss = nn.functional.cross_entropy(self.out(self.features(batch["obs"])), batch["action"], reduction="none")
        return (loss * batch["weight"]).mean()


def with_sampler():  # type: ignore[no-untyped-def]
    """A union, a sampler over it and a callback given that sampler."""
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    sampler = ImportanceWeightedSampler(torch.ones(len(union)), num_samples=64)
    return union, sampler, callback(union, expert, sampler=sampler)


def test_sampler_given_but_the_loader_shuffles() -> None:
    union, _, cb = with_sampler()
    loader = DataLoader(union, batch_size=16, shuffle=True, collate_fn=batch_collate)
    with pytest.raises(ValueError, match="draws with RandomSampler, not with that ImportanceWeightedSampler"):
        quiet_trainer(max_steps=2, callbacks=[cb]).fit(TinyClassifier(), loader)


def test_sampler_given_and_used_trains() -> None:
    union, sampler, cb = with_sampler()
    loader = DataLoader(union, batch_size=16, sampler=sampler, collate_fn=batch_collate)
    quiet_trainer(max_steps=3, callbacks=[cb]).fit(TinyClassifier(), loader)
    assert cb.weights is not None


def test_a_module_that_never_reads_the_weight_is_stopped_at_the_first_step() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    trainer = quiet_trainer(max_steps=5, callbacks=[callback(union, expert)])
    with pytest.raises(RuntimeError, match=r"never read batch\['weight'\].*weighted_mean"):
        trainer.fit(IgnoresWeight(), DataLoader(union, batch_size=16, collate_fn=batch_collate))
    assert trainer.global_step == 1  # stopped after the first step, not after an epoch


def test_reading_the_weight_by_hand_counts() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    trainer = quiet_trainer(max_steps=3, callbacks=[callback(union, expert)])
    trainer.fit(ReadsWeightByHand(), DataLoader(union, batch_size=16, collate_fn=batch_collate))
    assert trainer.global_step == 3


def test_weight_metrics_of_a_callback_never_attached() -> None:
    expert, supp, _ = label_noise_problem()
    cb = callback(make_union(expert, supp), expert)
    with pytest.raises(RuntimeError, match="not been attached to a fit"):
        cb.weight_metrics()


def test_integer_labels_with_the_identity_embedding_point_to_onehot() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DiscriminatorCallback(expert, union, estimator="paper@hidden_sizes=8", schedule="joint")
    with pytest.raises(ValueError, match="integers.*target_embedding='onehot'"):
        quiet_trainer(max_steps=1, callbacks=[cb]).fit(TinyClassifier(), DataLoader(union, batch_size=16,
                                                                                     collate_fn=batch_collate))


def test_swapped_make_union_arguments_warn() -> None:
    expert, supp, _ = label_noise_problem()
    with pytest.warns(UserWarning, match="trusted set .* is larger than the supplementary"):
        make_union(supp, expert)


SWAPPED = r"rank the union's trusted samples below its supplementary ones.*make_union\(trusted, supplementary\)"


def fit_in_sample(expert, union, epochs: int = 1, **kw):  # type: ignore[no-untyped-def]
    """The paper's in-sample discriminator, fitted before training (and refitted every epoch)."""
    est = PaperDiscriminator(steps=300, hidden_sizes=(32, 32), batch_size=64)
    if kw.get("schedule") == "refresh":
        kw["refresh_every_n_epochs"] = 1
    cb = DiscriminatorCallback(expert, union, est, target_embedding="onehot", **kw)
    loader = DataLoader(union, batch_size=64, shuffle=True, collate_fn=batch_collate)
    quiet_trainer(max_epochs=epochs, limit_train_batches=2, callbacks=[cb]).fit(TinyClassifier(), loader)
    return cb


def test_a_correct_union_does_not_warn_that_it_is_swapped(recwarn: pytest.WarningsRecorder) -> None:
    expert, supp, bad = label_noise_problem()
    cb = fit_in_sample(expert, make_union(expert, supp, is_corrupted=bad), schedule="pretrain")
    assert cb.weight_metrics()["weights/auc_expert_vs_supplementary"] > 0.7
    assert not [w for w in recwarn if "rank the union's trusted" in str(w.message)]


def test_a_swapped_union_warns_once_per_fit_after_the_discriminator_fits() -> None:
    expert, supp, _ = label_noise_problem()
    with pytest.warns(UserWarning, match="larger than the supplementary"):
        union = make_union(supp, expert)  # swapped; the callback is given the real trusted set
    with pytest.warns(UserWarning, match=SWAPPED) as rec:
        fit_in_sample(expert, union, epochs=3, schedule="refresh")  # three fits, one warning
    assert len([w for w in rec if "rank the union's trusted" in str(w.message)]) == 1


def test_the_supplementary_set_given_as_the_callbacks_expert_warns() -> None:
    expert, supp, _ = label_noise_problem()
    with pytest.warns(UserWarning, match=SWAPPED):
        fit_in_sample(supp, make_union(expert, supp), schedule="pretrain")


def test_a_swapped_union_with_a_cross_fitted_estimator_is_refused_by_name() -> None:
    expert, supp, _ = label_noise_problem()
    with pytest.warns(UserWarning, match="larger than the supplementary"):
        union = make_union(supp, expert)
    with pytest.raises(ValueError, match=r"sets look swapped; build the union as make_union\(trusted, supplementary\)"):
        DiscriminatorCallback(expert, union, target_embedding="onehot")
    with pytest.raises(ValueError, match="sets look swapped"):  # the union right, the callback given the other set
        DiscriminatorCallback(supp, make_union(expert, supp), target_embedding="onehot")


def test_a_loader_without_batch_collate_names_it() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    with pytest.raises(KeyError, match="collate_fn=lightning_iswbc.batch_collate"):
        next(iter(DataLoader(union, batch_size=8)))


def test_float64_numpy_inputs_become_float32() -> None:
    import numpy as np

    union = make_union({"obs": np.zeros((2, 3)), "action": np.zeros((2, 1))}, {"obs": np.ones((4, 3)),
                                                                              "action": np.ones((4, 1))})  # fmt: skip
    batch = next(iter(DataLoader(union, batch_size=8, collate_fn=batch_collate)))
    assert batch["obs"].dtype == torch.float32 and batch["action"].dtype == torch.float32


def test_one_hot_labels_and_nan_labels_name_the_fix() -> None:
    expert, supp, _ = label_noise_problem()
    one_hot = {k: (nn.functional.one_hot(v, 2) if k == "action" else v) for k, v in expert.items()}
    union = make_union(one_hot, {k: (nn.functional.one_hot(v, 2) if k == "action" else v) for k, v in supp.items()})
    cb = DiscriminatorCallback(one_hot, union, target_embedding="onehot", estimator="paper", schedule="joint")
    with pytest.raises(ValueError, match=r"per-sample shape \(2,\).*argmax\(-1\)"):
        quiet_trainer(max_steps=1, callbacks=[cb]).fit(TinyClassifier(), DataLoader(union, batch_size=16,
                                                                                     collate_fn=batch_collate))

    class Listed(torch.utils.data.Dataset):
        def __init__(self, obs: torch.Tensor, y: list[float]) -> None:
            self.obs, self.y = obs, y

        def __len__(self) -> int:
            return len(self.y)

        def __getitem__(self, i: int) -> dict:
            return {"obs": self.obs[i], "action": torch.tensor(self.y[i])}

    labels = [float(v) for v in supp["action"]]
    labels[5] = float("nan")
    e = Listed(expert["obs"], [float(v) for v in expert["action"]])
    union = make_union(e, Listed(supp["obs"], labels))
    cb = DiscriminatorCallback(e, union, target_embedding="onehot", estimator="paper", schedule="joint")
    with pytest.raises(ValueError, match="non-negative integers, but union sample 69 has nan"):
        quiet_trainer(max_steps=1, callbacks=[cb]).fit(TinyClassifier(), DataLoader(union, batch_size=16))


def test_arguments_that_were_silently_ignored_now_raise_or_take_effect() -> None:
    from lightning_iswbc.estimators import EPISODIC_DEFAULT, make_estimator

    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    # Options of one estimator are not the callback's: a misplaced one is refused by Python itself.
    for kw in ({"batch_size": 7}, {"optimizer_kwargs": {"lr": 10.0}}, {"hidden_sizes": (128, 128)}):
        with pytest.raises(TypeError, match="unexpected keyword argument"):
            DiscriminatorCallback(expert, union, target_embedding="onehot", **kw)
    # An option string and an explicit argument that disagree.
    with pytest.raises(ValueError, match="'hidden_sizes' is given twice with different values"):
        make_estimator(EPISODIC_DEFAULT, hidden_sizes=(128, 128))
    # Options that another option switches off.
    for spec, match in (("crossfit@holdout_size=10", "read by early stopping only"),
                        ("conditional@residual=true@marginal_floor=0.1", "reads none"),
                        ("factorised@rounds=0@refine_steps=3", "rounds=0 runs none"),
                        ("mixture@max_leak=0.2", "read only by outlier='auto'"),
                        ("mixture@floor_rounds=1", "the EM floor, which is off"),
                        ("factorised@marginal_power=0", None)):  # fmt: skip
        if match is None:
            make_estimator(spec)
            continue
        with pytest.raises(ValueError, match=match):
            make_estimator(spec)


def test_float64_data_is_converted_once_with_a_warning_or_refused_with_the_fix() -> None:
    expert, supp, _ = label_noise_problem()
    e64 = {"obs": expert["obs"].double(), "action": expert["action"]}
    with pytest.warns(UserWarning, match="float64; converted to float32"):
        union = make_union(e64, supp)
    assert union.tensors["obs"].dtype == torch.float32

    class Doubles(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return 4

        def __getitem__(self, i: int) -> dict:
            return {"obs": torch.zeros(4, dtype=torch.float64), "action": torch.tensor(0)}

    with pytest.raises(ValueError, match=r"returns float64 tensors \(obs\).*Return float32"):
        make_union(Doubles(), supp)
