"""Every argument is used or refused: each constructor argument of each callback, changed from its
default, changes what the learner gets or raises; none is silently ignored.

A few arguments change nothing in the weights by contract (``name``: the checkpoint key;
``inference_batch_size``: the chunk size of a pass); for those the test checks where they act.
"""

from __future__ import annotations

import inspect
from typing import Any

import pytest
import torch
from helpers import TinyClassifier, TinyRegressor, action_noise_problem, label_noise_problem, quiet_trainer
from torch.utils.data import DataLoader

from lightning_iswbc import (
    DWBC,
    DemoDICE,
    DemoDICECallback,
    DiscriminatorCallback,
    DWBCCallback,
    ImportanceWeightedSampler,
    OneHotEmbedding,
    WeightingCallback,
    WeightPostprocess,
    batch_collate,
    fit_weights,
    make_union,
)

#: Tiny settings of every named estimator (the walk is over the callback's arguments). "auto" is
#: one of the others, picked by the data's kind, and has no option of its own.
ESTIMATORS = {
    "paper": "paper@hidden_sizes=8",
    "crossfit": "crossfit@steps=10@hidden_sizes=8@batch_size=16@folds=3",
    "conditional": "conditional@steps=10@hidden_sizes=8@batch_size=16@folds=3",
    "factorised": "factorised@steps=10@refine_steps=5@rounds=1@hidden_sizes=8@batch_size=16@folds=3",
    "mixture": "mixture@steps=10@refine_steps=5@rounds=1@hidden_sizes=8@batch_size=16@folds=3",
}
DISCRETE = {"factorised", "paper", "crossfit"}


def data(discrete: bool) -> tuple[dict, dict]:
    e, s, _ = label_noise_problem(n_e=24, n_s=72) if discrete else action_noise_problem(n_e=24, n_s=72)
    return e, s


def learn(cb: Any, model: Any, loader: DataLoader, **trainer: Any) -> tuple[Any, torch.Tensor]:
    """Fit ``model`` under ``cb``; the batch weights it saw, in order."""
    seen: list[torch.Tensor] = []
    original = model.training_step

    def step(batch: dict, batch_idx: int) -> torch.Tensor:
        seen.append(batch["weight"].detach().clone())
        return original(batch, batch_idx)

    model.training_step = step
    quiet_trainer(callbacks=[cb], **trainer).fit(model, loader)
    return cb, torch.cat(seen)


def run(cb: Any, discrete: bool, sampler: ImportanceWeightedSampler | None = None) -> tuple[Any, torch.Tensor]:
    """Two epochs of a tiny learner; the batch weights it saw, in order."""
    loader = DataLoader(cb.union, batch_size=32, collate_fn=batch_collate, sampler=sampler, shuffle=False)
    return learn(cb, TinyClassifier() if discrete else TinyRegressor(), loader, max_epochs=2)


def changed(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape != b.shape or not torch.allclose(a, b)


def own_parameters(cls: type) -> list[str]:
    """The keyword arguments a callback takes, its base's included where it forwards ``**kwargs``."""
    params = [p for p in inspect.signature(cls.__init__).parameters.values() if p.name not in ("self", "expert", "union")]
    names = [p.name for p in params if p.kind is not inspect.Parameter.VAR_KEYWORD]
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        names += [n for n in own_parameters(WeightingCallback) if n not in names]
    return names


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_every_discriminator_callback_argument_changes_the_result_or_raises(name: str) -> None:
    discrete = name in DISCRETE
    expert, supp = data(discrete)
    union = make_union(expert, supp)
    emb = "onehot" if discrete else "identity"
    base_kw: dict[str, Any] = {"target_embedding": emb}

    def make(**kw: Any) -> DiscriminatorCallback:
        return DiscriminatorCallback(expert, union, ESTIMATORS[name], **{**base_kw, **kw})

    _, base = run(make(), discrete)
    variants: dict[str, Any] = {
        "estimator": None,  # the walk's other axis
        "schedule": "refresh",
        "refresh_every_n_epochs": 2,
        "postprocess": WeightPostprocess(clip_max=0.5),
        "input_key": "nope",
        "target_key": "nope",
        "target_embedding": OneHotEmbedding(4) if discrete else "onehot",
        "shared_backbone": True,
        "sampler": "sampler",
        "seed": 1,
        "name": "other",
        "inference_batch_size": 7,
    }
    assert set(variants) == set(own_parameters(DiscriminatorCallback)), "a new argument needs a line in this walk"
    for arg, value in variants.items():
        if arg == "estimator":
            continue
        if arg == "sampler":
            sampler = ImportanceWeightedSampler(torch.ones(len(union)), num_samples=len(union), seed=0)
            cb, seen = run(make(sampler=sampler), discrete, sampler=sampler)
            assert torch.equal(seen, torch.ones_like(seen)), "resampling applies the weights by the draws"
            assert changed(sampler.weights.float(), torch.ones(len(union)))
            continue
        try:
            cb, seen = run(make(**{arg: value}), discrete)
        except (ValueError, KeyError, TypeError):
            continue  # refused, with a message (the misuse tests check the messages)
        if arg == "name":
            assert cb.state_key != make().state_key
            assert not changed(seen, base)
        elif arg == "inference_batch_size":
            assert cb.context().inference_batch_size == 7
            torch.testing.assert_close(seen, base)  # a chunk size: the same weights
        else:
            assert changed(seen, base), f"{arg}={value!r} did not change what the learner got with estimator {name!r}"


def _baseline_run(cls: type, expert: dict, union: Any, **kw: Any) -> tuple[Any, torch.Tensor]:
    """Three steps of a tiny learner under a baseline's callback; the batch weights it saw."""
    from callbacks.test_demodice import TinyPolicy

    model = TinyClassifier() if cls is DWBCCallback else TinyPolicy()
    loader = DataLoader(union, batch_size=16, collate_fn=batch_collate, sampler=kw.get("sampler"))
    return learn(cls(expert, union, **kw), model, loader, max_steps=3)


@pytest.mark.parametrize("cls", [DWBCCallback, DemoDICECallback])
def test_the_baselines_callback_arguments_change_the_result_or_raise(cls: type) -> None:
    discrete = cls is DWBCCallback
    if discrete:
        expert, supp = data(True)
    else:
        from callbacks.test_demodice import chain_problem

        expert, supp, _ = chain_problem(n_traj=4)
    union = make_union(expert, supp)
    kw0: dict[str, Any] = {"target_embedding": "onehot" if discrete else "identity"}
    fresh = (lambda: {"rule": DWBC(update_every=1)}) if discrete else dict  # a rule holds its fitted networks
    _, base = _baseline_run(cls, expert, union, **kw0, **fresh())
    variants = {
        "rule": DWBC(update_every=1, alpha=2.0) if discrete else DemoDICE(alpha=1.0),
        "input_key": "nope",
        "target_key": "nope",
        "target_embedding": OneHotEmbedding(4) if discrete else "onehot",
        "shared_backbone": True,
        "sampler": ImportanceWeightedSampler(torch.ones(len(union)), num_samples=len(union), seed=0),
        "seed": 1,
        "name": "other",
        "inference_batch_size": 7,
    }
    assert set(variants) == set(own_parameters(cls))
    for arg, value in variants.items():
        try:
            cb, seen = _baseline_run(cls, expert, union, **{**kw0, **fresh(), arg: value})
        except (ValueError, KeyError, TypeError):
            continue
        if arg == "name":
            assert cb.state_key != cls(expert, union, **kw0).state_key
        elif arg == "inference_batch_size":
            assert cb.context().inference_batch_size == 7
        elif arg == "sampler":
            assert torch.equal(seen, torch.ones_like(seen))
        else:
            assert changed(seen, base), f"{cls.__name__}({arg}={value!r}) did not change the weights"


def test_fit_weights_arguments_are_used_or_refused() -> None:
    expert, supp = data(True)
    base = fit_weights(expert, supp, ESTIMATORS["crossfit"], target_embedding="onehot").weights
    for kw in ({"seed": 1}, {"postprocess": {"clip_max": 0.5}}, {"target_embedding": OneHotEmbedding(4)}):
        kw = {"target_embedding": "onehot", **kw}
        assert changed(fit_weights(expert, supp, ESTIMATORS["crossfit"], **kw).weights, base), kw  # type: ignore[arg-type]
    for kw in ({"input_key": "nope"}, {"target_key": "nope"}, {"target_embedding": "identity"}):
        kw = {"target_embedding": "onehot", **kw}
        with pytest.raises((KeyError, ValueError)):
            fit_weights(expert, supp, ESTIMATORS["crossfit"], **kw)  # type: ignore[arg-type]
    same = fit_weights(expert, supp, ESTIMATORS["crossfit"], target_embedding="onehot", inference_batch_size=7).weights
    torch.testing.assert_close(same, base)
    bad = torch.zeros(len(supp["obs"]), dtype=torch.bool)
    bad[:10] = True
    assert "weights/auc_clean_vs_corrupted" in fit_weights(expert, supp, ESTIMATORS["crossfit"], target_embedding="onehot",
                                                           is_corrupted=bad).metrics()  # fmt: skip
