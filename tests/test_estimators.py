"""Cross-fitted ratio estimators: out-of-fold honesty, a known ratio, resume and errors."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from helpers import TinyClassifier, TinyRegressor, action_noise_problem, label_noise_problem, quiet_trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader

import lightning_iswbc
from lightning_iswbc import DiscriminatorCallback, OneHotEmbedding, WeightResult, batch_collate, make_union
from lightning_iswbc.estimators import (
    AutoEstimator,
    ConditionalRatio,
    CrossFitDiscriminator,
    EnsembleMLP,
    EpisodePooled,
    FactorisedClassifierRatio,
    FitContext,
    FoldSplit,
    HeldOutSelection,
    LabelRatio,
    MixtureActionRatio,
    PaperDiscriminator,
    ProductRatio,
    RatioEstimator,
    fit_label_channel,
    make_estimator,
)


def fit_weights(expert: dict, supp: dict, estimator, bad=None, num_classes=None, **kw) -> WeightResult:  # type: ignore[no-untyped-def]
    """The library call, labelled for the tests (``num_classes`` fixes a one-hot embedding's size)."""
    if num_classes is not None:
        kw["target_embedding"] = OneHotEmbedding(num_classes)
    return lightning_iswbc.fit_weights(expert, supp, estimator, is_corrupted=bad, **kw)


def test_fold_split_is_balanced_and_draws_only_outside_the_fold() -> None:
    split = FoldSplit(103, folds=5, seed=1)
    assert sorted(torch.bincount(split.fold).tolist()) == [20, 20, 21, 21, 21]
    w = torch.rand(103, generator=torch.Generator().manual_seed(0))
    w[::7] = 0
    idx = split.draw_outside(torch.arange(5), 2000, w, torch.Generator().manual_seed(2))
    for k in range(5):
        assert (split.fold[idx[k]] != k).all()
        assert (w[idx[k]] > 0).all()  # zero-weight samples are never drawn
    # Draws follow the weights: counts are proportional to w over the allowed samples.
    counts = torch.bincount(idx[0], minlength=103).double()
    allowed = split.fold != 0
    expected = w.double() * allowed / (w.double() * allowed).sum() * 2000
    assert float(torch.corrcoef(torch.stack([counts[allowed], expected[allowed]]))[0, 1]) > 0.9


def test_fold_split_keeps_the_sums_of_as_many_weight_tensors_as_it_is_told(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fit drawing by six tensors at every step (the selection with ``refit=True``) computes each
    cumulative sum once when ``cache_size`` covers them, and again at every round when it does not."""
    calls = {"n": 0}
    real = torch.cumsum

    def counting(*args: object, **kwargs: object) -> torch.Tensor:
        calls["n"] += 1
        return real(*args, **kwargs)

    fold = torch.arange(60) % 3
    ws = [torch.rand(60, generator=torch.Generator().manual_seed(i)) + 0.1 for i in range(6)]
    for size, expected in ((6, 6), (4, 18)):
        split = FoldSplit.from_assignment(fold, 3, cache_size=size)
        monkeypatch.setattr(torch, "cumsum", counting)
        calls["n"] = 0
        for _ in range(3):
            for w in ws:
                split.draw_outside(torch.tensor([0, 1]), 4, w, torch.Generator().manual_seed(0))
        monkeypatch.setattr(torch, "cumsum", real)
        assert calls["n"] == expected, size


def test_fold_split_errors_name_the_fix() -> None:
    with pytest.raises(ValueError, match="`folds` >= 2"):
        FoldSplit(10, folds=1, seed=0)
    with pytest.raises(ValueError, match="lower `folds`"):
        FoldSplit(3, folds=5, seed=0)
    split = FoldSplit(10, folds=2, seed=0)
    only_fold0 = (split.fold == 0).double()
    with pytest.raises(ValueError, match="too few trusted samples"):
        split.draw_outside(torch.tensor([0]), 3, only_fold0, torch.Generator())


def test_ensemble_members_are_independent() -> None:
    net = EnsembleMLP(3, 4, (8,), 1)
    x = torch.randn(3, 5, 4)
    y = net(x)
    x2 = x.clone()
    x2[1] += 10  # member 1's input only
    y2 = net(x2)
    assert torch.equal(y[0], y2[0]) and torch.equal(y[2], y2[2]) and not torch.equal(y[1], y2[1])


@pytest.mark.parametrize("name", ["crossfit", "factorised", "conditional"])
def test_out_of_fold_weights_do_not_depend_on_their_own_fold(name: str) -> None:
    expert, supp, bad = label_noise_problem(n_e=40, n_s=200)

    def estimator():  # type: ignore[no-untyped-def]
        if name == "crossfit":
            return CrossFitDiscriminator(folds=4, steps=60, batch_size=32, hidden_sizes=(16,))
        if name == "conditional":  # the residual form: marginal and residual nets per fold
            return ConditionalRatio(folds=4, steps=60, batch_size=32, hidden_sizes=(16,), residual=True)
        # Calibration fits one temperature per head group on every fold's held-out predictions, and
        # the default label channel one C x C matrix on all of them: the quantities shared across
        # folds (a few numbers fitted on every sample, not a network), switched off here.
        return FactorisedClassifierRatio(folds=4, steps=60, rounds=0, batch_size=32, hidden_sizes=(16,), calibrate=False,
                                         channel=False)  # fmt: skip

    cb = fit_weights(expert, supp, estimator(), target_embedding="onehot", num_classes=2)
    split = FoldSplit(240, folds=4, seed=0 + 7919 * (1 if name == "crossfit" else 3))
    fold0 = split.fold == 0
    # Change the labels of fold 0's supplementary samples: only fold 0's own members saw them
    # as input, and member 0, the one that weights fold 0, never trained on them.
    supp2 = {k: v.clone() for k, v in supp.items()}
    changed = fold0[40:]
    supp2["action"][changed] = 1 - supp2["action"][changed]
    cb2 = fit_weights(expert, supp2, estimator(), target_embedding="onehot", num_classes=2)
    w1, w2 = cb.weights, cb2.weights
    assert w1 is not None and w2 is not None
    # Weights of the unchanged samples of fold 0 come from the same member 0: unchanged.
    keep = fold0.clone()
    keep[40:] &= ~changed
    assert keep.sum() > 0
    torch.testing.assert_close(w1[keep], w2[keep], rtol=1e-5, atol=1e-6)
    # Every other fold's member trained on the changed samples: their weights moved.
    assert not torch.allclose(w1[~fold0], w2[~fold0])


def test_trusted_points_get_their_true_ratio_with_a_small_trusted_set() -> None:
    # Expert (x, y) ~ N(0, I_2); supplementary ~ N((1.5, 1.5), I_2); 40 trusted, 800 others.
    g = torch.Generator().manual_seed(0)
    n_e, n_s = 40, 800
    ze, zs = torch.randn(n_e, 2, generator=g), torch.randn(n_s, 2, generator=g) + 1.5
    expert = {"obs": ze[:, :1], "action": ze[:, 1:]}
    supp = {"obs": zs[:, :1], "action": zs[:, 1:]}
    union_z = torch.cat([ze, zs]).double()

    def log_n(z: torch.Tensor, mu: float) -> torch.Tensor:
        return -0.5 * ((z - mu) ** 2).sum(1)

    d_e, d_s = log_n(union_z, 0.0).exp(), log_n(union_z, 1.5).exp()
    true = d_e / ((n_e * d_e + n_s * d_s) / (n_e + n_s))
    est = CrossFitDiscriminator(batch_size=128)  # the defaults: 256-256, at most 1000 steps, early stopping
    cb = fit_weights(expert, supp, est, target_embedding="identity")
    w = cb.weights
    assert w is not None
    ratio = float(w[:n_e].mean() / true[:n_e].mean())
    assert 0.75 <= ratio <= 1.25, ratio
    # The paper's in-sample discriminator, same budget, inflates the trusted points' weights.
    paper = fit_weights(expert, supp, PaperDiscriminator(steps=3000, hidden_sizes=(32, 32), batch_size=128,
                                                         optimizer_kwargs={"lr": 3e-3}), target_embedding="identity")
    wp = paper.weights
    assert wp is not None
    assert float(wp[:n_e].mean() / true[:n_e].mean()) > 1.25 * ratio


@pytest.mark.parametrize("channel", [True, False])
def test_factorised_finds_label_noise_and_reports_honest_diagnostics(channel: bool) -> None:
    expert, supp, bad = label_noise_problem(n_e=40, n_s=400)
    est = FactorisedClassifierRatio(folds=4, steps=150, refine_steps=150, rounds=1, batch_size=32, hidden_sizes=(16,),
                                    channel=channel)  # fmt: skip
    cb = fit_weights(expert, supp, est, bad=bad, target_embedding="onehot", num_classes=2)
    m = cb.metrics()
    assert m["weights/auc_clean_vs_corrupted"] > 0.9
    d = est.diagnostics
    common = {"disc/heldout_trusted_logloss", "disc/rounds_kept", "disc/memorisation", "disc/temperature_expert"}
    extra = ({"disc/channel_clean_fraction", "disc/heldout_union_logloss", "disc/forward_refits"} if channel
             else {"disc/temperature_union"})  # fmt: skip
    assert set(d) == common | extra
    assert math.isfinite(d["disc/heldout_trusted_logloss"]) and d["disc/rounds_kept"] in (0.0, 1.0)
    assert len(est.round_logloss) == 2
    if channel:  # the channel's estimate of the clean fraction of the union's labels
        truth = (40 + float((~bad).sum())) / 440
        assert abs(d["disc/channel_clean_fraction"] - truth) < 0.08, (d, truth)
        assert est.channel_matrix is not None and est.channel_matrix.shape == (2, 2)
        restored = FactorisedClassifierRatio(channel=True)
        restored.load_state_dict(est.state_dict())
        assert restored.channel_matrix is not None and torch.equal(restored.channel_matrix, est.channel_matrix)


def test_factorised_repeats_average_the_fits_of_different_fold_splits() -> None:
    """Repeated cross-fitting: the log-ratio of ``repeats=2`` is the mean of two single-split fits, and
    split ``r`` of the first fit has the seeds of the ``r``-th single fit (``repeats=1`` is unchanged)."""
    expert, supp, bad = label_noise_problem(n_e=40, n_s=200)
    kw = {"folds": 4, "steps": 60, "refine_steps": 60, "rounds": 1, "batch_size": 32, "hidden_sizes": (16,)}
    single = FactorisedClassifierRatio(**kw)
    first = fit_weights(expert, supp, single, bad=bad, target_embedding="onehot", num_classes=2)
    loss_first, clean_first = single.round_logloss, single.diagnostics["disc/channel_clean_fraction"]
    second = fit_weights(expert, supp, single, bad=bad, target_embedding="onehot", num_classes=2)  # the next split's seeds
    assert not torch.allclose(first.log_ratio, second.log_ratio)
    both = FactorisedClassifierRatio(**kw, repeats=2)
    avg = fit_weights(expert, supp, both, bad=bad, target_embedding="onehot", num_classes=2)
    torch.testing.assert_close(avg.log_ratio, (first.log_ratio + second.log_ratio) / 2)
    assert both.diagnostics["disc/repeats"] == 2.0
    clean = (clean_first + single.diagnostics["disc/channel_clean_fraction"]) / 2
    assert both.diagnostics["disc/channel_clean_fraction"] == pytest.approx(clean)
    assert both.round_logloss == pytest.approx([(a + b) / 2 for a, b in zip(loss_first, single.round_logloss)])
    for bad_value in (0, 1.5, True):
        with pytest.raises(ValueError, match="repeats"):
            FactorisedClassifierRatio(repeats=bad_value)  # type: ignore[arg-type]


def pair_flip_with_an_untrusted_mode(seed: int = 0, n_e: int = 60,
                                     n_s: int = 900) -> tuple[dict, dict, torch.Tensor, torch.Tensor]:  # fmt: skip
    """Three classes on a line; half of class 0 sits in a second mode above class 1 where no trusted
    sample is; 60% of the supplementary labels flipped k -> k+1 (mod 3). Returns the second mode's mask."""
    g = torch.Generator().manual_seed(seed)
    centres, far = torch.tensor([[0.0, 0.0], [4.0, 0.0], [8.0, 0.0]]), torch.tensor([4.0, 4.0])

    def draw(n: int, with_far: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        y = torch.randint(3, (n,), generator=g)
        x = centres[y] + 0.7 * torch.randn(n, 2, generator=g)
        mode = (y == 0) & (torch.rand(n, generator=g) < 0.5) & with_far
        x[mode] = far + 0.7 * torch.randn(int(mode.sum()), 2, generator=g)
        return x, y, mode

    (xe, ye, _), (xs, ys, mode) = draw(n_e, False), draw(n_s, True)
    bad = torch.rand(n_s, generator=g) < 0.6
    return {"obs": xe, "action": ye}, {"obs": xs, "action": (ys + bad.long()) % 3}, bad, mode


def test_forward_refinement_does_not_learn_a_flip_the_trusted_set_cannot_see() -> None:
    # Round 0's trusted-only heads read the untrusted mode of class 0 as class 1. Refitted on the
    # union drawn by those weights ("weighted"), the heads keep its flipped labels (1) and learn
    # the flip; the forward-corrected refit reads the mode's labels (40% 0, 60% 1) through the
    # channel, which makes them likely only as class 0, and drops the flipped ones there.
    expert, supp, bad, mode = pair_flip_with_an_untrusted_mode()
    n_e = len(expert["obs"])
    contrast = {}
    for refine in ("weighted", "forward"):
        est = FactorisedClassifierRatio(folds=4, steps=200, refine_steps=200, rounds=2, batch_size=32, hidden_sizes=(32,),
                                        refine=refine)  # fmt: skip
        w = fit_weights(expert, supp, est, bad=bad, target_embedding="onehot", num_classes=3).weights
        assert w is not None
        w = w[n_e:]
        contrast[refine] = float(w[mode & ~bad].mean() / w[mode & bad].mean())
    assert contrast["forward"] > 10 and contrast["weighted"] < 5, contrast


def test_label_channel_is_recovered_from_clean_posteriors() -> None:
    g = torch.Generator().manual_seed(0)
    n, c = 6000, 3
    p = torch.distributions.Dirichlet(torch.full((c,), 0.3)).sample((n,))  # clean-label posteriors
    clean = torch.multinomial(p, 1, generator=g).squeeze(1)
    true_t = torch.tensor([[0.6, 0.4, 0.0], [0.0, 0.8, 0.2], [0.1, 0.1, 0.8]])
    observed = torch.multinomial(true_t[clean], 1, generator=g).squeeze(1)
    fitted = fit_label_channel(p.clamp_min(1e-12).log(), observed)
    assert torch.allclose(fitted.sum(1), torch.ones(c), atol=1e-5)
    torch.testing.assert_close(fitted, true_t, atol=0.06, rtol=0.0)


@pytest.mark.parametrize("residual", [False, True])
def test_conditional_ratio_divides_out_the_state_ratio(residual: bool) -> None:
    # Actions are the same function of the state in both sets; only the states differ.
    g = torch.Generator().manual_seed(1)
    se, ss = torch.randn(60, 2, generator=g), torch.randn(600, 2, generator=g) + 1.0
    expert, supp = {"obs": se, "action": se.sum(1, keepdim=True)}, {"obs": ss, "action": ss.sum(1, keepdim=True)}
    kw = dict(folds=4, steps=300, batch_size=64, hidden_sizes=(32,))
    joint = fit_weights(expert, supp, CrossFitDiscriminator(**kw), target_embedding="identity").weights
    cond = fit_weights(expert, supp, ConditionalRatio(residual=residual, **kw), target_embedding="identity").weights
    assert joint is not None and cond is not None
    # The joint ratio follows the states; the conditional one is flat (up to estimation noise).
    assert float(joint.log().std()) > 2 * float(cond.log().std())


def test_residual_conditional_ratio_finds_wrong_actions_away_from_the_trusted_states() -> None:
    # Trusted states are a narrow slice of the union's; a quarter of the union's actions are
    # random. Dividing two ratio estimates that both vanish away from the trusted states gives
    # noise there; the residual form learns the action's log-ratio on top of the state's.
    g = torch.Generator().manual_seed(0)
    se, ss = torch.randn(40, 3, generator=g), torch.randn(800, 3, generator=g) * 2.0
    actions = ss.sum(1, keepdim=True).clone()
    bad = torch.zeros(800, dtype=torch.bool)
    bad[::4] = True
    actions[bad] = torch.rand(int(bad.sum()), 1, generator=g) * 12 - 6
    expert, supp = {"obs": se, "action": se.sum(1, keepdim=True)}, {"obs": ss, "action": actions}
    kw = dict(folds=4, steps=300, batch_size=64, hidden_sizes=(32, 32))
    ratio = {}
    for residual in (False, True):
        m = fit_weights(expert, supp, ConditionalRatio(residual=residual, **kw), bad=bad,
                        target_embedding="identity").metrics()  # fmt: skip
        ratio[residual] = m["weights/mean_corrupted"] / m["weights/mean_clean"]
    assert ratio[True] < 0.6 and ratio[True] < ratio[False] - 0.1


def run_resumable(out: Path, epochs: int, schedule: str, ckpt: Path | None = None,  # type: ignore[no-untyped-def]
                  name: str = "factorised"):  # fmt: skip
    continuous = name in ("mixture", "product", "pooled")
    expert, supp, bad = action_noise_problem() if continuous else label_noise_problem()
    if name == "pooled":  # episodes of 16 samples
        for d in (expert, supp):
            d["is_init"] = torch.arange(len(d["obs"])) % 16 == 0
    union = make_union(expert, supp, is_corrupted=bad)
    est = (FactorisedClassifierRatio(folds=3, steps=30, refine_steps=30, rounds=1, batch_size=16, hidden_sizes=(8,))
           if name == "factorised" else
           MixtureActionRatio(folds=3, steps=30, refine_steps=30, rounds=1, batch_size=16, hidden_sizes=(8,))
           if name == "mixture" else
           ProductRatio(ConditionalRatio(folds=3, steps=30, batch_size=16, hidden_sizes=(8,)),
                        MixtureActionRatio(folds=3, steps=30, refine_steps=30, rounds=1, batch_size=16, hidden_sizes=(8,)))
           if name == "product" else
           EpisodePooled(MixtureActionRatio(folds=3, steps=30, refine_steps=30, rounds=1, batch_size=16, hidden_sizes=(8,)))
           if name == "pooled" else
           ConditionalRatio(folds=3, steps=30, batch_size=16, hidden_sizes=(8,), residual=name == "residual"))  # fmt: skip
    emb = "identity" if continuous else "onehot"
    cb = DiscriminatorCallback(expert, union, target_embedding=emb, estimator=est, schedule=schedule,
                               refresh_every_n_epochs=2 if schedule == "refresh" else None)  # fmt: skip
    model = TinyRegressor() if continuous else TinyClassifier()
    loader = DataLoader(union, batch_size=32, collate_fn=batch_collate, shuffle=False)
    trainer = quiet_trainer(max_epochs=epochs, callbacks=[cb, ModelCheckpoint(dirpath=out, save_last=True)],
                            enable_checkpointing=True)  # fmt: skip
    trainer.fit(model, loader, ckpt_path=ckpt)
    return cb, model


@pytest.mark.parametrize(("schedule", "name"), [("pretrain", "factorised"), ("refresh", "factorised"),
                                                 ("refresh", "conditional"), ("refresh", "residual"), ("refresh", "mixture"),
                                                 ("refresh", "product"), ("refresh", "pooled")])
def test_estimator_resume_is_exact(tmp_path: Path, schedule: str, name: str) -> None:
    cb_full, model_full = run_resumable(tmp_path / "full", 4, schedule, name=name)
    run_resumable(tmp_path / "part", 3, schedule, name=name)
    cb_res, model_res = run_resumable(tmp_path / "res", 4, schedule, ckpt=tmp_path / "part" / "last.ckpt", name=name)
    assert cb_full.weights is not None and cb_res.weights is not None
    assert torch.equal(cb_full.weights, cb_res.weights)
    assert cb_res._num_fits == cb_full._num_fits == (1 if schedule == "pretrain" else 3)
    for a, b in zip(model_full.parameters(), model_res.parameters()):
        assert torch.equal(a, b)


def test_estimator_options_are_checked() -> None:
    expert, supp, _ = label_noise_problem(n_e=8, n_s=16)
    union = make_union(expert, supp)
    with pytest.raises(TypeError, match="unexpected keyword argument 'gradient_penalty'"):
        DiscriminatorCallback(expert, union, estimator="factorised", gradient_penalty="points")  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="unknown estimator 'magic': choose one of auto, paper"):
        DiscriminatorCallback(expert, union, estimator="magic")
    with pytest.raises(ValueError, match="from the same expert set"):
        DiscriminatorCallback({k: v[:4] for k, v in expert.items()}, union, estimator="crossfit")
    assert isinstance(DiscriminatorCallback(expert, union, schedule="joint").estimator, PaperDiscriminator)
    assert isinstance(DiscriminatorCallback(expert, union).estimator, AutoEstimator)
    # What "auto" picks, by the data's kind.
    ctx = FitContext(union, target_embedding="onehot")
    assert AutoEstimator().choose(ctx) == "select"
    assert make_estimator("select").candidates == ("labels", "bc", "labels@defensive=0.5")
    cont_e, cont_s, _ = action_noise_problem(n_e=8, n_s=16)
    assert AutoEstimator().choose(FitContext(make_union(cont_e, cont_s))) == "conditional"
    starts = {"is_init": torch.arange(len(cont_e["obs"])) % 4 == 0}
    episodic = make_union({**cont_e, **starts}, {**cont_s, "is_init": torch.arange(len(cont_s["obs"])) % 4 == 0})
    est = make_estimator(AutoEstimator().choose(FitContext(episodic)))
    assert isinstance(est, EpisodePooled) and est.strength == "auto" and est.name == "mixture+episodes"
    assert isinstance(est.inner, MixtureActionRatio) and est.inner.outlier == "auto"
    # The small, quick heads of the default (the cost target), not the estimator's own defaults.
    assert (est.inner.hidden_sizes, est.inner.steps, est.inner.refine_steps, est.inner.rounds) == ((64, 64), 300, 500, 2)
    assert est.statistic == "auto"
    with pytest.raises(ValueError, match="`marginal_power` should be in"):
        ConditionalRatio(marginal_power=2.0)
    # A name with options, as a command line writes it.
    spec = "conditional@marginal_power=0.5@hidden_sizes=8x8@residual=true"
    est = DiscriminatorCallback(expert, union, estimator=spec).estimator
    assert isinstance(est, ConditionalRatio) and est.marginal_power == 0.5 and est.residual
    assert est.joint.hidden_sizes == (8, 8)
    with pytest.raises(ValueError, match="written key=value"):
        make_estimator("conditional@marginal_power")
    with pytest.raises(ValueError, match="cannot read the estimator option value 'half'"):
        make_estimator("conditional@marginal_power=half")
    with pytest.raises(ValueError, match="`marginal_power` should be in"):
        make_estimator("conditional@marginal_power=-1")
    # An unknown option names the valid ones; an option given twice, differently, is refused.
    with pytest.raises(ValueError, match="has no option 'hidden'; its options are marginal_power, max_log_ratio"):
        make_estimator("conditional@hidden=8")
    with pytest.raises(ValueError, match="has no option 'bogus'"):
        make_estimator("paper", bogus=1)
    with pytest.raises(ValueError, match="'folds' is given twice with different values: 3"):
        make_estimator("conditional@folds=3", folds=5)
    assert make_estimator("conditional@folds=3", folds=3).folds == 3  # type: ignore[attr-defined]
    assert isinstance(make_estimator("paper"), PaperDiscriminator)


def test_estimators_follow_the_parameter_conventions() -> None:
    """Constructors store their arguments by name; get_params/clone round-trip; learned state is apart."""
    for name in ("paper", "crossfit", "conditional", "factorised", "mixture", "auto"):
        est = make_estimator(name)
        params = est.get_params()
        assert list(params) == est.param_names()
        clone = est.clone()
        assert type(clone) is type(est) and clone is not est and clone.get_params().keys() == params.keys()
        assert repr(clone) == repr(est)
    est = make_estimator("conditional@folds=3@hidden_sizes=8")
    assert repr(est) == "ConditionalRatio(folds=3, hidden_sizes=(8,))"
    est.set_params(folds=4)
    assert est.get_params()["folds"] == 4
    with pytest.raises(ValueError, match="has no parameter 'nope'"):
        est.set_params(nope=1)
    assert est.joint.folds == est.marginal.folds == 4  # type: ignore[attr-defined]  # the parts follow
    with pytest.raises(ValueError, match="`marginal_power` should be in"):
        est.set_params(marginal_power=2.0)  # checked as the constructor checks it
    assert est.get_params()["marginal_power"] == 0.0
    factorised = make_estimator("factorised@marginal_power=0.5").set_params(marginal={"steps": 7})
    assert factorised._marginal_ratio.steps == 7  # type: ignore[attr-defined]
    pooled = make_estimator("mixture@pool_episodes=auto@steps=7")
    assert pooled.clone().inner.steps == 7  # type: ignore[attr-defined]
    product = make_estimator("conditional*mixture")
    assert [p.name for p in product.clone().parts] == ["conditional", "mixture"]  # type: ignore[attr-defined]
    # A fitted estimator's learned state round-trips through state_dict; its parameters do not change.
    expert, supp, _ = label_noise_problem(n_e=20, n_s=60)
    fitted = fit_weights(expert, supp, "paper@steps=5@hidden_sizes=8", target_embedding="onehot").estimator
    again = fit_weights(expert, supp, "paper@steps=0@hidden_sizes=8", target_embedding="onehot").estimator
    again.load_state_dict(fitted.state_dict())
    assert again.num_steps == 5 and again.steps == 0  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="hidden_sizes shape the discriminator, which is built already"):
        again.set_params(hidden_sizes=(4,))
    again.set_params(steps=3)  # what is read at the next fit can change
    for a, b in zip(again.network_.parameters(), fitted.network_.parameters()):  # type: ignore[attr-defined]
        assert torch.equal(a, b)


def test_factorised_on_continuous_targets_says_what_to_use() -> None:
    g = torch.Generator().manual_seed(0)
    expert = {"obs": torch.randn(8, 2, generator=g), "action": torch.randn(8, 1, generator=g)}
    with pytest.raises(ValueError, match="use 'conditional'"):
        fit_weights(expert, expert, FactorisedClassifierRatio(folds=2, steps=2), target_embedding="identity")
    with pytest.raises(ValueError, match="`refine` should be 'auto', 'forward' or 'weighted'"):
        FactorisedClassifierRatio(refine="both")
    with pytest.raises(ValueError, match="with `channel=False` use `refine='weighted'`"):
        FactorisedClassifierRatio(channel=False, refine="forward")
    assert FactorisedClassifierRatio(channel=False).refine == "weighted"
    assert FactorisedClassifierRatio().refine == "auto"


def test_early_stopping_keeps_the_step_with_the_best_heldout_auc() -> None:
    # Trusted and supplementary samples from one distribution: there is nothing to learn, and a
    # discriminator that trains on must memorise. Early stopping keeps it near its start.
    g = torch.Generator().manual_seed(3)
    z = torch.randn(640, 3, generator=g)
    expert, supp = {"obs": z[:40, :2], "action": z[:40, 2:]}, {"obs": z[40:, :2], "action": z[40:, 2:]}
    kw = dict(folds=4, steps=400, batch_size=64, hidden_sizes=(64, 64), check_every=50)
    stopped = CrossFitDiscriminator(early_stopping=True, **kw)
    w_stop = fit_weights(expert, supp, stopped, target_embedding="identity").weights
    w_full = fit_weights(expert, supp, CrossFitDiscriminator(**kw), target_embedding="identity").weights
    assert w_stop is not None and w_full is not None
    assert set(stopped.diagnostics) >= {"disc/joint_steps_kept", "disc/joint_heldout_auc"}
    assert stopped.diagnostics["disc/joint_steps_kept"] < 400
    assert float(w_stop.log().std()) < float(w_full.log().std())  # closer to the true, flat ratio


@pytest.mark.parametrize(("shift", "dof"), [(0.0, 0.0), (3.0, 0.0), (0.0, 3.0)])
def test_mixture_finds_random_actions_with_honest_trusted_weights(shift: float, dof: float) -> None:
    # A third of the union's actions are uniform; with shift > 0 they also sit at states the
    # trusted set never visits (expert & random), where a state ratio is all a discriminator has.
    expert, supp, bad = action_noise_problem(n_e=40, n_s=1200, seed=1, shift=shift)
    est = MixtureActionRatio(folds=4, steps=300, refine_steps=300, rounds=2, batch_size=64, hidden_sizes=(32, 32), dof=dof)
    cb = fit_weights(expert, supp, est, bad=bad, target_embedding="identity")
    m = cb.metrics()
    assert m["weights/auc_clean_vs_corrupted"] > 0.95
    # The share is overestimated by 0.05-0.07 on this problem (seeds 1-3, with and without the fused
    # Adam), rougher where the noise sits at states of its own (0.40 for 0.32 here).
    assert abs(est.noise_fraction - float(bad.float().mean())) < (0.08 if shift == 0 else 0.12)
    # No memorisation: the trusted points weigh what clean supplementary points weigh.
    assert m["weights/mean_expert"] == pytest.approx(m["weights/mean_clean"], rel=0.25)
    assert est.diagnostics["disc/memorisation"] == pytest.approx(1.0, abs=0.5)
    state = est.state_dict()
    again = MixtureActionRatio()
    again.load_state_dict(state)
    assert again.noise_fraction == est.noise_fraction and again.round_loglik == est.round_loglik


def test_mixture_student_heads_have_heavier_tails_and_options_are_checked() -> None:
    est = MixtureActionRatio(dof=3.0)
    out, a = torch.zeros(1, 2), torch.tensor([[0.0], [6.0]])
    gauss, student = MixtureActionRatio()._gaussian(out.expand(2, 2), a), est._gaussian(out.expand(2, 2), a)
    # Same scale: the Student-t's density falls far less at 6 scales off than the Gaussian's.
    assert float(student[0] - student[1]) < 8 < float(gauss[0] - gauss[1])
    with pytest.raises(ValueError, match="`dof` should be >= 0"):
        MixtureActionRatio(dof=-1)


def test_mixture_on_discrete_targets_says_what_to_use() -> None:
    expert, supp, _ = label_noise_problem()
    with pytest.raises(ValueError, match="continuous actions; for discrete targets use 'factorised'"):
        fit_weights(expert, supp, MixtureActionRatio(folds=3, steps=5, batch_size=8), target_embedding="onehot")


def test_mixture_outlier_share_keeps_clean_actions_with_one_bad_dimension() -> None:
    # 6-D actions. A fifth of the clean actions have one dimension far from the policy's (a hard
    # clean action: the heads predict it badly); a third of the supplementary actions are uniform
    # in every dimension. The plain heads drop most of the hard clean ones; a per-dimension outlier
    # share keeps them and still drops the uniform ones.
    g = torch.Generator().manual_seed(4)
    a_mat = torch.randn(4, 6, generator=g)

    def act(x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x @ a_mat) * 0.8 + 0.03 * torch.randn(len(x), 6, generator=g)

    xe, xs = torch.randn(60, 4, generator=g), torch.randn(1500, 4, generator=g)
    bad = torch.rand(1500, generator=g) < 1 / 3
    hard = ~bad & (torch.rand(1500, generator=g) < 0.2)
    ys = act(xs)
    dim = torch.randint(0, 6, (1500,), generator=g)
    ys[hard, dim[hard]] = -ys[hard, dim[hard]].sign() * 0.9  # the other side of the box
    ys = torch.where(bad[:, None], torch.rand(1500, 6, generator=g) * 2 - 1, ys)
    expert, supp = {"obs": xe, "action": act(xe)}, {"obs": xs, "action": ys}
    kept: dict[float | str, float] = {}
    auc: dict[float | str, float] = {}
    for outlier in (0.0, 0.1, "auto"):
        est = MixtureActionRatio(folds=4, steps=300, refine_steps=300, rounds=2, batch_size=64, hidden_sizes=(32, 32),
                                 outlier=outlier)  # fmt: skip
        cb = fit_weights(expert, supp, est, bad=bad, target_embedding="identity")
        w = cb.weights
        assert w is not None
        ws = w[60:]
        kept[outlier] = float((ws[hard] > 0.5 * w.max()).float().mean())
        assert float((ws[bad] > 0.5 * w.max()).float().mean()) < 0.05  # the uniform actions stay dropped
        auc[outlier] = cb.metrics()["weights/auc_clean_vs_corrupted"]
    assert kept[0.0] < 0.2 and kept[0.1] > 0.7  # measured: 0.02 and 0.86
    assert kept["auto"] > 0.6 and auc["auto"] > 0.95  # measured: 0.74 and 0.98 (it chose 0.02)
    assert auc[0.0] < 0.95 < auc[0.1]  # measured: 0.90 and 0.98
    with pytest.raises(ValueError, match="`outlier` is a share of action dimensions in"):
        MixtureActionRatio(outlier=1.0)
    with pytest.raises(ValueError, match="`max_leak` should be in"):
        MixtureActionRatio(outlier="auto", max_leak=0.0)
    assert make_estimator("mixture@outlier=auto").outlier == "auto"  # type: ignore[attr-defined]


def test_mixture_auto_outlier_share_stays_off_where_it_would_call_noise_clean() -> None:
    # 2-D actions: a uniform action matching the policy in one dimension looks like a clean one
    # with the other dimension off. A fixed share lets such noise pass; "auto" checks uniform
    # actions against the model and keeps the share small enough that they stay noise.
    expert, supp, bad = action_noise_problem(n_e=40, n_s=1200, seed=1)
    kw = dict(folds=4, steps=300, refine_steps=300, rounds=2, batch_size=64, hidden_sizes=(32, 32))
    fixed, auto = MixtureActionRatio(outlier=0.2, **kw), MixtureActionRatio(outlier="auto", **kw)  # type: ignore[arg-type]
    err = {}
    for est in (fixed, auto):
        fit_weights(expert, supp, est, bad=bad, target_embedding="identity")
        err[est.outlier] = abs(est.noise_fraction - float(bad.float().mean()))
    assert err[0.2] > 0.08  # measured: 0.10 (the noise share 0.22 for 0.32)
    assert err["auto"] < 0.06  # measured: 0.025 (it chose 0.1)
    assert auto.diagnostics["disc/outlier_share"] < 0.2


def test_product_multiplies_its_parts_and_finds_noise_the_conditional_ratio_cannot() -> None:
    # A third of the union's actions are uniform, at states the trusted set never visits: the
    # conditional ratio divides the state ratio out and cannot see them; the mixture's clean
    # posterior can, and the product keeps the conditional ratio among the clean transitions.
    expert, supp, bad = action_noise_problem(n_e=40, n_s=1200, seed=1, shift=3.0)
    cond_kw = dict(folds=4, steps=300, batch_size=64, hidden_sizes=(32, 32))
    mix_kw = dict(folds=4, steps=300, refine_steps=300, rounds=2, batch_size=64, hidden_sizes=(32, 32), outlier=0.2)
    metrics, weights, ests = {}, {}, {}
    for name, est in [("conditional", ConditionalRatio(**cond_kw)), ("mixture", MixtureActionRatio(**mix_kw)),
                      ("product", ProductRatio(ConditionalRatio(**cond_kw), MixtureActionRatio(**mix_kw)))]:
        cb = fit_weights(expert, supp, est, bad=bad, target_embedding="identity")
        metrics[name], weights[name], ests[name] = cb.metrics(), cb.weights, est
    # Each part is fitted as it is alone: the product's weights are theirs multiplied.
    torch.testing.assert_close(weights["product"], weights["conditional"] * weights["mixture"])
    # Measured: AUC 0.64 (conditional), 0.997 (mixture), 0.95 (product: the conditional ratio's
    # own noise among the clean transitions stays).
    assert metrics["conditional"]["weights/auc_clean_vs_corrupted"] < 0.75
    assert metrics["product"]["weights/auc_clean_vs_corrupted"] > 0.9
    est = make_estimator("conditional@folds=3*mixture@outlier=0.2")
    assert isinstance(est, ProductRatio) and est.name == "conditional*mixture"
    assert est.parts[0].joint.folds == 3 and est.parts[1].outlier == 0.2  # type: ignore[attr-defined]
    diag = ests["product"].diagnostics
    assert diag["disc/mixture/outlier_share"] == 0.2 and "disc/joint_memorisation" in diag  # the first part's names kept
    with pytest.raises(ValueError, match="unknown estimator .magic.: choose one of"):
        make_estimator("conditional*magic")
    with pytest.raises(ValueError, match="two or more"):
        ProductRatio(ConditionalRatio())


def test_mixture_refit_floor_brings_back_clean_actions_at_states_the_trusted_set_misses() -> None:
    # The trusted states are a narrow slice (std 0.4) of the union's (std 1.2), and the policy is
    # nonlinear: round 0's heads extrapolate badly to the far states, call their clean actions
    # noise, and plain EM never refits on them. With a floor the EM rounds see them and learn them,
    # at a price: more of the uniform actions pass as clean (1-D actions are easy to match).
    g = torch.Generator().manual_seed(0)

    def act(x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(3 * x[:, :1]) * torch.cos(2 * x[:, 1:]) + 0.03 * torch.randn(len(x), 1, generator=g)

    xe, xs = torch.randn(40, 2, generator=g) * 0.4, torch.randn(1200, 2, generator=g) * 1.2
    bad = torch.rand(1200, generator=g) < 0.3
    ys = torch.where(bad[:, None], torch.rand(1200, 1, generator=g) * 2 - 1, act(xs))
    expert, supp, far = {"obs": xe, "action": act(xe)}, {"obs": xs, "action": ys}, xs.norm(dim=1) > 1.2
    dropped_far, noise_kept = {}, {}
    for floor in (0.0, 0.3):
        est = MixtureActionRatio(folds=4, steps=300, refine_steps=300, rounds=3, batch_size=64, hidden_sizes=(32, 32),
                                 refit_floor=floor)  # fmt: skip
        cb = fit_weights(expert, supp, est, bad=bad, target_embedding="identity")
        assert cb.weights is not None
        drop = cb.weights[40:] < 0.5 * cb.weights.max()
        dropped_far[floor], noise_kept[floor] = float(drop[~bad & far].float().mean()), float((~drop[bad]).float().mean())
    # Measured: far clean actions dropped 62% → 28%; uniform actions kept 15% → 47%.
    assert dropped_far[0.3] < dropped_far[0.0] - 0.2
    assert noise_kept[0.3] > noise_kept[0.0]
    with pytest.raises(ValueError, match="`refit_floor` should be in"):
        MixtureActionRatio(refit_floor=1.0)
    with pytest.raises(ValueError, match="`floor_rounds` should be >= 0"):
        MixtureActionRatio(floor_rounds=-1)


class FixedRatio(RatioEstimator):
    """Returns given log-ratios: the pooling arithmetic, exactly."""

    name = "fixed"

    def __init__(self, log_w: torch.Tensor) -> None:
        super().__init__()
        self.log_w = log_w

    def fit(self, ctx: FitContext) -> torch.Tensor:
        self.diagnostics = {"disc/fixed": 1.0}
        return self.log_w.clone()


def test_episode_pooling_gives_each_sample_its_episode_mean_weight() -> None:
    # Trusted: one episode of 4; supplementary: two episodes of 3 (is_init marks their first samples).
    expert = {"obs": torch.randn(4, 2), "action": torch.zeros(4, 1), "is_init": torch.tensor([True, False, False, False])}
    supp = {"obs": torch.randn(6, 2), "action": torch.zeros(6, 1),
            "is_init": torch.tensor([True, False, False, True, False, False])}  # fmt: skip
    w = torch.tensor([1.0, 1.0, 1.0, 3.0, 2.0, 2.0, 0.5, 0.01, 0.01, 1.0])
    for strength in (1.0, 0.5):
        est = EpisodePooled(FixedRatio(w.log()), strength=strength)
        cb = fit_weights(expert, supp, est, target_embedding="identity")
        assert cb.weights is not None
        means = torch.tensor([1.5] * 4 + [1.5] * 3 + [0.34] * 3)  # episode means, trusted and supplementary apart
        torch.testing.assert_close(cb.weights, (1 - strength) * w + strength * means)
        assert est.diagnostics == {"disc/fixed": 1.0, "disc/pooled_episodes": 3.0, "disc/episode_strength": strength}
    assert est.state_dict()["inner"]["fits"] == 0  # FixedRatio does not count; the wrapper's own count does
    # Towards the episode median: one stray high weight does not lift a noisy episode, one hole does not sink a clean one.
    med = EpisodePooled(FixedRatio(w.log()), statistic="median")
    cb = fit_weights(expert, supp, med, target_embedding="identity")
    assert cb.weights is not None
    torch.testing.assert_close(cb.weights, torch.tensor([1.0] * 4 + [2.0] * 3 + [0.01] * 3))
    est_m = make_estimator("mixture@pool_episodes=1@pool_stat=median")
    assert isinstance(est_m, EpisodePooled) and est_m.statistic == "median"
    with pytest.raises(ValueError, match="should be one of \\('mean', 'median', 'auto'\\)"):
        EpisodePooled(FixedRatio(w.log()), statistic="mode")
    with pytest.raises(ValueError, match="add pool_episodes=λ"):
        make_estimator("mixture@pool_stat=median")
    est2 = make_estimator("mixture@outlier=auto@pool_episodes=0.5")
    assert isinstance(est2, EpisodePooled) and est2.strength == 0.5 and est2.name == "mixture+episodes"
    assert isinstance(est2.inner, MixtureActionRatio) and est2.inner.outlier == "auto"
    with pytest.raises(ValueError, match="should be in \\(0, 1\\]"):
        make_estimator("mixture@pool_episodes=0")
    no_starts = {k: v for k, v in supp.items() if k != "is_init"}
    with pytest.raises(ValueError, match="needs each sample's episode start"):
        fit_weights({k: v for k, v in expert.items() if k != "is_init"}, no_starts, EpisodePooled(FixedRatio(w.log())),
                    target_embedding="identity")  # fmt: skip


def test_episode_pooling_auto_statistic_takes_the_median_only_where_it_stands_for_its_episode() -> None:
    # Ten supplementary episodes of 10. "whole": clean episodes are mostly clean transitions (a few
    # holes), noisy ones all noise: the median stands for each episode. "replay": every episode is
    # mostly transitions called noise, the better ones with more called clean (a learning agent's
    # replay): the medians are all noise-class values and would rank nothing.
    n_ep, length = 10, 10
    starts = torch.arange(n_ep * length) % length == 0
    expert = {"obs": torch.randn(length, 2), "action": torch.zeros(length, 1), "is_init": starts[:length]}
    supp = {"obs": torch.randn(n_ep * length, 2), "action": torch.zeros(n_ep * length, 1), "is_init": starts}
    step = torch.arange(n_ep * length) % length
    episode = torch.arange(n_ep * length) // length
    whole = torch.where(episode % 2 == 0, torch.where(step == 0, 0.01, 1.5), torch.tensor(0.01))
    replay = torch.where(step < episode // 2, 2.0, 0.01 * (1 + episode / 10))  # episode k: k // 2 clean-looking steps
    for name, w_s, median in (("whole", whole, True), ("replay", replay, False)):
        w = torch.cat([torch.full((length,), 1.5), w_s])
        auto = EpisodePooled(FixedRatio(w.log()), statistic="auto")
        cb = fit_weights(expert, supp, auto, target_embedding="identity")
        want = EpisodePooled(FixedRatio(w.log()), statistic="median" if median else "mean")
        ref = fit_weights(expert, supp, want, target_embedding="identity")
        assert cb.weights is not None and ref.weights is not None
        torch.testing.assert_close(cb.weights, ref.weights)
        assert auto.diagnostics["disc/pool_median"] == float(median), name
        share = auto.diagnostics["disc/pool_median_share"]
        assert (share >= EpisodePooled.MEDIAN_SHARE) == median, (name, share)
    # On the replay the mean keeps the ranking of the episodes, the median flattens it to noise values.
    means = replay.reshape(n_ep, length).mean(1)
    assert bool((means[1:] >= means[:-1]).all()) and float(means[-1] / means[0]) > 10
    assert make_estimator("mixture@pool_episodes=auto@pool_stat=auto").statistic == "auto"  # type: ignore[attr-defined]


def test_episode_pooling_auto_pools_whole_episode_corruption_and_not_scattered_noise() -> None:
    g = torch.Generator().manual_seed(0)
    n_ep, length = 20, 10
    starts = torch.arange(n_ep * length) % length == 0
    expert = {"obs": torch.randn(length, 2, generator=g), "action": torch.zeros(length, 1), "is_init": starts[:length]}
    supp = {"obs": torch.randn(n_ep * length, 2, generator=g), "action": torch.zeros(n_ep * length, 1), "is_init": starts}
    # Whole episodes noisy (every other one), a few clean samples dropped by the inner estimator.
    clean = (torch.arange(n_ep * length) // length) % 2 == 0
    whole = torch.where(clean, torch.full((n_ep * length,), 1.5), torch.full((n_ep * length,), 0.005))
    whole[torch.rand(n_ep * length, generator=g) < 0.1] = 0.005
    # The same amount of noise scattered over every episode.
    scattered = torch.where(torch.rand(n_ep * length, generator=g) < 0.5, 1.5, 0.005)
    # Few noisy episodes among many clean ones: they hold little of the variance, but stand out.
    few = torch.full((n_ep * length,), 1.5)
    few[torch.rand(n_ep * length, generator=g) < 0.15] = 0.005
    few[:length] = 0.005
    lam: dict[tuple[str, str], float] = {}
    for rule in ("auto", "r2"):
        for name, w_s in (("whole", whole), ("scattered", scattered), ("few", few)):
            est = EpisodePooled(FixedRatio(torch.cat([torch.ones(length), w_s]).log()), strength=rule)
            fit_weights(expert, supp, est, target_embedding="identity")
            lam[rule, name] = est.diagnostics["disc/episode_strength"]
    # Measured: 1 - 1/F 0.96, 0 and 0.76; R² 0.74, 0.03 and 0.31 (the one noisy episode's share of the variance).
    assert lam["auto", "whole"] > 0.9 and lam["auto", "scattered"] == 0.0 and lam["auto", "few"] > 0.7
    assert lam["r2", "whole"] > 0.6 and lam["r2", "scattered"] < 0.15 and lam["r2", "few"] < 0.35
    assert make_estimator("mixture@pool_episodes=auto").strength == "auto"  # type: ignore[attr-defined]
    assert make_estimator("mixture@pool_episodes=r2").strength == "r2"  # type: ignore[attr-defined]


def test_fits_read_the_same_batches_with_and_without_the_union_table(monkeypatch: pytest.MonkeyPatch) -> None:
    # Small unions are encoded once into a table; larger ones are fetched batch by batch. Same weights.
    expert, supp, bad = action_noise_problem(n_e=20, n_s=200, seed=3)
    est = MixtureActionRatio(folds=3, steps=20, refine_steps=20, rounds=1, batch_size=16, hidden_sizes=(8,))
    with_table = fit_weights(expert, supp, est, bad=bad, target_embedding="identity").weights
    monkeypatch.setattr(FitContext, "table", lambda self: None)
    est = MixtureActionRatio(folds=3, steps=20, refine_steps=20, rounds=1, batch_size=16, hidden_sizes=(8,))
    streamed = fit_weights(expert, supp, est, bad=bad, target_embedding="identity").weights
    assert with_table is not None and streamed is not None
    torch.testing.assert_close(with_table, streamed)


def test_fit_weights_takes_a_ready_union_with_the_trusted_dict() -> None:
    expert, supp, bad = label_noise_problem(n_e=20, n_s=60)
    union = make_union(expert, supp, is_corrupted=bad)
    est = "crossfit@steps=5@folds=3@hidden_sizes=4"
    a = fit_weights(expert, union, est, target_embedding="onehot")
    b = fit_weights(expert, supp, est, bad=bad, target_embedding="onehot")
    torch.testing.assert_close(a.weights, b.weights)
    assert a.metrics().keys() == b.metrics().keys()
    with pytest.raises(ValueError, match="`is_corrupted` goes to make_union"):
        fit_weights(expert, union, est, bad=bad, target_embedding="onehot")
    with pytest.raises(ValueError, match="the trusted set has 5 samples but the union's trusted part has 20"):
        fit_weights({k: v[:5] for k, v in expert.items()}, union, est, target_embedding="onehot")


def covariate_shift_problem(n_e: int = 200, n_s: int = 1000, shift: bool = True, seed: int = 0):  # type: ignore[no-untyped-def]
    """Labels clean everywhere (y = [x0 > 0]); trusted x ~ N(0, I), supplementary x from 0.2 N(0, I)
    + 0.8 N(0, 4I) (or N(0, I) without the shift): the true d_E / d_U on every union sample."""
    g = torch.Generator().manual_seed(seed)
    xe = torch.randn(n_e, 2, generator=g)
    wide = (torch.rand(n_s, generator=g) >= 0.2) & shift
    xs = torch.where(wide[:, None], 2 * torch.randn(n_s, 2, generator=g), torch.randn(n_s, 2, generator=g))
    x = torch.cat([xe, xs]).double()

    def density(s: float) -> torch.Tensor:
        return (-0.5 * (x / s).pow(2).sum(1)).exp() / s**2

    d_s = 0.2 * density(1.0) + 0.8 * density(2.0) if shift else density(1.0)
    true = density(1.0) / ((n_e * density(1.0) + n_s * d_s) / (n_e + n_s))
    label = lambda z: (z[:, 0] > 0).long()  # noqa: E731
    return {"obs": xe, "action": label(xe)}, {"obs": xs, "action": label(xs)}, true


def test_label_ratio_follows_the_input_ratio_under_covariate_shift(monkeypatch: pytest.MonkeyPatch) -> None:
    """Through "labels" (the label ratio "auto" offers its selection): the input-shift test fires and
    the weights follow d_E/d_U (the factorised part shrunk to a quick fit for the test's time; the
    input ratio is the default's own)."""
    import lightning_iswbc.estimators.auto as auto

    monkeypatch.setattr(auto, "LABEL_RATIO", "factorised@steps=100@rounds=0")
    expert, supp, true = covariate_shift_problem()
    r = fit_weights(expert, supp, "labels", target_embedding="onehot")
    assert r.diagnostics["disc/input_shift"] == 1.0 and r.diagnostics["disc/input_shift_z"] > 5
    w = r.weights.double()
    ranks = torch.stack([w.argsort().argsort(), true.argsort().argsort()]).double()
    assert float(torch.corrcoef(ranks)[0, 1]) >= 0.9
    assert 0.75 <= float(w[:200].mean() / true[:200].mean()) <= 1.25
    # No shift: the test stays quiet and the weights are the factorised ratio's alone.
    expert, supp, _ = covariate_shift_problem(shift=False)
    r = fit_weights(expert, supp, "labels", target_embedding="onehot")
    assert r.diagnostics["disc/input_shift"] == 0.0
    alone = fit_weights(expert, supp, "factorised@steps=100@rounds=0", target_embedding="onehot")
    torch.testing.assert_close(r.weights, alone.weights)


def test_label_ratio_state_round_trip_keeps_the_next_fit_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    """A refit after load_state_dict (a resumed refresh) gives the weights the uninterrupted estimator gives."""
    import copy

    import lightning_iswbc.estimators.auto as auto

    monkeypatch.setattr(auto, "LABEL_RATIO", "factorised@steps=20@rounds=0@hidden_sizes=8")
    monkeypatch.setattr(auto, "INPUT_RATIO", "crossfit@use_target=false@steps=300@hidden_sizes=32")
    expert, supp, _ = covariate_shift_problem(n_e=100, n_s=400)
    union = make_union(expert, supp)
    a = LabelRatio()
    a.fit(FitContext(union, target_embedding="onehot"))
    b = LabelRatio()
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    again = FitContext(union, target_embedding="onehot", seed=1000)
    wa = a.fit(again)
    assert a.diagnostics["disc/input_shift"] == 1.0  # the input ratio is part of the weights
    torch.testing.assert_close(b.fit(FitContext(union, target_embedding="onehot", seed=1000)), wa)


# ----------------------------------------------------------------------------- held-out selection
def label_problem(n_e: int = 40, n_s: int = 400, flip: float = 0.0, seed: int = 0) -> tuple[dict, dict]:
    """Two Gaussian blobs per class of 3; a share ``flip`` of the supplementary labels moved to the next class."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[0.0, 2.0], [2.0, -1.0], [-2.0, -1.0]])

    def draw(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        y = torch.randint(0, 3, (n,), generator=g)
        return centres[y] + 0.8 * torch.randn(n, 2, generator=g), y

    xe, ye = draw(n_e)
    xs, ys = draw(n_s)
    moved = torch.rand(n_s, generator=g) < flip
    return {"obs": xe, "action": ye}, {"obs": xs, "action": torch.where(moved, (ys + 1) % 3, ys)}


def test_selection_falls_back_to_bc_or_nbcu_by_the_held_out_trusted_samples() -> None:
    """Every supplementary label moved to the next class: the trusted samples alone train the better
    classifier, and the selection keeps BC; clean supplementary labels and 6 trusted samples: NBCU."""
    cheap = {"steps": 300, "hidden_sizes": (16,), "folds": 3}
    expert, supp = label_problem(flip=1.0)
    r = fit_weights(expert, supp, HeldOutSelection(("bc", "nbcu"), **cheap), target_embedding="onehot")
    d = r.diagnostics
    assert d["disc/selected/bc"] == 1.0 and d["disc/select/bc/logloss"] < d["disc/select/nbcu/logloss"]
    assert float(r.supplementary.max()) < 1e-9 and torch.allclose(r.trusted, torch.ones(40))
    assert {f"disc/select/{c}/{k}" for c in ("bc", "nbcu") for k in ("logloss", "brier", "error")} <= set(d)
    # the standard error of each candidate's paired difference to the lowest: 0 for the lowest itself
    assert d["disc/select/bc/logloss_se"] == 0.0 and 0 < d["disc/select/nbcu/logloss_se"] < float("inf")
    expert, supp = label_problem(n_e=6, flip=0.0)
    r = fit_weights(expert, supp, HeldOutSelection(("bc", "nbcu"), **cheap), target_embedding="onehot")
    assert r.diagnostics["disc/selected/nbcu"] == 1.0 and torch.allclose(r.weights, torch.ones(406))


def test_weight_metrics_put_no_mass_on_corrupted_samples_where_the_supplementary_part_carries_none() -> None:
    from lightning_iswbc.fit import weight_metrics

    is_e = torch.arange(10) < 4
    bad = (torch.arange(10) >= 4) & (torch.arange(10) < 6)
    bc_like = torch.where(is_e, 1.0, math.exp(-30))  # the "bc" candidate's weights without a δ cut
    assert weight_metrics(bc_like, is_e, bad)["weights/mass_corrupted"] == 0.0
    flat = torch.ones(10)
    assert weight_metrics(flat, is_e, bad)["weights/mass_corrupted"] == pytest.approx(2 / 6)


def test_selection_keeps_an_earlier_candidate_unless_a_later_one_beats_it_by_more_than_one_se() -> None:
    """With ``tie_se`` the candidates' order is a preference: the earliest within ``tie_se`` standard
    errors of the lowest held-out score wins; ``tie_se=0`` (the default) is the lowest score."""
    assert HeldOutSelection(("labels", "bc", "nbcu")).tie_se == 0.0  # the lowest score, by default
    est = HeldOutSelection(("labels", "bc", "nbcu"), tie_se=1.0)
    est.scores_ = {"labels": {"logloss": 0.30, "logloss_se": 0.05}, "bc": {"logloss": 0.50, "logloss_se": 0.05},
                   "nbcu": {"logloss": 0.27, "logloss_se": 0.0}}  # fmt: skip
    assert est._best() == 0  # 0.03 better, under one SE of the paired difference (0.05)
    est.scores_["labels"] = {"logloss": 0.40, "logloss_se": 0.05}
    assert est._best() == 2  # 0.13 better: more than one SE
    est.tie_se = 3.0
    assert est._best() == 0
    est.tie_se = 0.0
    est.scores_["labels"] = {"logloss": 0.28, "logloss_se": 0.05}
    assert est._best() == 2
    with pytest.raises(ValueError, match="`tie_se` is a number of standard errors"):
        HeldOutSelection(("bc", "nbcu"), tie_se=-1)


def test_selection_scores_candidates_as_the_learner_meets_them() -> None:
    """The context's postprocess (fit_weights' and the callback's clip and δ) is what the criterion
    draws by: a candidate whose every weight falls under δ scores +inf, and the other one is kept."""
    expert, supp = label_problem(flip=0.0)
    union = make_union(expert, supp)
    seen: list[torch.Tensor] = []

    def post(log_ratio: torch.Tensor) -> torch.Tensor:
        seen.append(log_ratio)
        return torch.where(log_ratio < -1, 0.0, 1.0) if bool((log_ratio < -1).any()) else torch.zeros_like(log_ratio)

    ctx = FitContext(union, target_embedding="onehot", postprocess=post)
    est = HeldOutSelection(("nbcu", "bc"), steps=50, hidden_sizes=(8,), folds=2)
    est.fit(ctx)
    assert len(seen) == 2  # each candidate's log-ratio went through it
    assert est.scores_["nbcu"]["logloss"] == float("inf") and est.selected_ == "bc"


def test_selection_refuses_what_it_cannot_score_fairly() -> None:
    with pytest.raises(ValueError, match="fitted in sample"):
        HeldOutSelection(("paper", "nbcu"))
    with pytest.raises(ValueError, match="`criterion` should be one of logloss, brier, error"):
        HeldOutSelection(("bc", "nbcu"), criterion="accuracy")
    with pytest.raises(ValueError, match="at least two different candidates"):
        HeldOutSelection(("bc", "bc"))
    with pytest.raises(ValueError, match="unknown estimator"):
        HeldOutSelection(("bc", "magic"))
    cont_e, cont_s, _ = action_noise_problem(n_e=8, n_s=16)
    with pytest.raises(ValueError, match="needs discrete targets"):
        fit_weights(cont_e, cont_s, HeldOutSelection(("bc", "nbcu")))
    assert make_estimator("select@criterion=brier").criterion == "brier"
    from lightning_iswbc.estimators.registry import _WORDS
    from lightning_iswbc.estimators.select import CRITERIA

    assert set(CRITERIA) <= set(_WORDS)  # every criterion can be written as an option


@pytest.mark.parametrize("refit", [True, False])
def test_selection_state_round_trip_and_the_kept_candidates_diagnostics(refit: bool) -> None:
    """The kept estimator's diagnostics are the selection's own; with ``refit=False`` the others'
    (each fitted on everything) are logged under their names, with ``refit=True`` they were not
    fitted on everything, so there are none."""
    import copy

    expert, supp = label_problem(flip=0.5)
    cheap = "factorised@steps=30@rounds=0@hidden_sizes=8@folds=2"
    a = HeldOutSelection((cheap, "bc", "nbcu"), steps=100, hidden_sizes=(8,), folds=2, refit=refit)
    union = make_union(expert, supp)
    a.fit(FitContext(union, target_embedding="onehot"))
    picked = a.selected_
    assert a.diagnostics[f"disc/selected/{picked}"] == 1.0
    own = {k for k in a.diagnostics if not k.startswith(("disc/select/", "disc/selected/", f"disc/{cheap}/"))}
    others = {k for k in a.diagnostics if k.startswith(f"disc/{cheap}/")}
    assert bool(own) == (picked == cheap)
    assert bool(others) == (picked != cheap and not refit)
    b = HeldOutSelection((cheap, "bc", "nbcu"), steps=100, hidden_sizes=(8,), folds=2, refit=refit)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    assert (b.selected_, b.scores_) == (a.selected_, a.scores_)
    again = FitContext(union, target_embedding="onehot", seed=1000)
    torch.testing.assert_close(b.fit(again), a.fit(FitContext(union, target_embedding="onehot", seed=1000)))


def test_selection_refit_fits_each_estimator_candidate_without_each_folds_trusted_samples(
        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """``refit=True`` (the default): one fit per fold on the union without that fold's trusted
    samples, so no candidate has seen what it is scored on, then one on everything only for the
    candidate kept. ``refit=False``: one fit on everything, scored by its weights."""
    from lightning_iswbc.estimators import REGISTRY, RatioEstimator

    seen: list[tuple[int, int]] = []
    log_supp = {"value": -30.0}  # the candidate's log-ratio on supplementary samples (0 on trusted ones)

    class Counting(RatioEstimator):
        name = "counting"

        def fit(self, ctx: FitContext) -> torch.Tensor:
            seen.append((len(ctx.union), int(ctx.union.is_expert.sum())))
            return torch.where(ctx.union.is_expert, 0.0, log_supp["value"])

    monkeypatch.setitem(REGISTRY, "counting", Counting)
    expert, supp = label_problem(n_e=12, n_s=60, flip=1.0)  # every supplementary label wrong: BC-like wins
    union = make_union(expert, supp)
    assert HeldOutSelection(("counting", "nbcu"), steps=30, hidden_sizes=(8,), folds=3).refit
    est = HeldOutSelection(("counting", "nbcu"), steps=30, hidden_sizes=(8,), folds=3)
    w = est.fit(FitContext(union, target_embedding="onehot"))
    assert est.selected_ == "counting" and seen == [(68, 8)] * 3 + [(72, 12)]
    assert float(w[12:].max()) == -30.0
    seen.clear()
    log_supp["value"] = 0.0  # now NBCU-like, against BC: not kept, so never fitted on everything
    est = HeldOutSelection(("counting", "bc"), steps=30, hidden_sizes=(8,), folds=3)
    est.fit(FitContext(union, target_embedding="onehot"))
    assert est.selected_ == "bc" and seen == [(68, 8)] * 3
    assert not any(k.startswith("disc/counting/") for k in est.diagnostics)
    seen.clear()
    HeldOutSelection(("counting", "nbcu"), steps=30, hidden_sizes=(8,), folds=3, refit=False).fit(
        FitContext(union, target_embedding="onehot"))  # fmt: skip
    assert seen == [(72, 12)]
    seen.clear()  # a bound on the supplementary samples the per-fold fits see
    HeldOutSelection(("counting", "bc"), steps=30, hidden_sizes=(8,), folds=3, refit_supplementary=25).fit(
        FitContext(union, target_embedding="onehot"))  # fmt: skip
    assert seen == [(33, 8)] * 3
    with pytest.raises(ValueError, match="`refit_supplementary` should be a positive count or None"):
        HeldOutSelection(("counting", "bc"), refit_supplementary=0)
    with pytest.raises(ValueError, match="which refit=False does not make"):
        HeldOutSelection(("counting", "bc"), refit=False, refit_supplementary=25)


def test_defensive_mixture_is_the_ratio_towards_a_trusted_union_mixture() -> None:
    """``defensive=s``: ``w = (1 − s) w_inner + s``, never below ``s``; bad shares are refused."""
    from lightning_iswbc.estimators import DefensiveMixture, RatioEstimator

    class Fixed(RatioEstimator):
        name = "fixed"

        def fit(self, ctx: FitContext) -> torch.Tensor:
            return torch.where(ctx.union.is_expert, 1.0, -30.0)

    expert, supp = label_problem(n_e=6, n_s=20)
    ctx = FitContext(make_union(expert, supp), target_embedding="onehot")
    est = DefensiveMixture(Fixed(), share=0.25)
    w = est.fit(ctx).exp()
    assert torch.allclose(w[:6], torch.full((6,), 0.75 * math.e + 0.25)) and torch.allclose(w[6:], torch.full((20,), 0.25))
    assert est.name == "fixed+nbcu" and est.diagnostics["disc/defensive_share"] == 0.25
    assert make_estimator("factorised@steps=5@defensive=0.5").inner.steps == 5
    for bad in (0.0, 1.0, True):
        with pytest.raises(ValueError, match=r"NBCU's share of the mixture, in \(0, 1\)"):
            DefensiveMixture(Fixed(), bad)


def test_selection_mixture_candidate_is_made_from_its_sources_fits(monkeypatch: pytest.MonkeyPatch) -> None:
    """A candidate ``X@defensive=s`` beside ``X`` fits nothing of its own: the per-fold fits and the
    final one are ``X``'s, mixed; kept, it returns ``X``'s weights mixed with NBCU's."""
    from lightning_iswbc.estimators import REGISTRY, DefensiveMixture, RatioEstimator

    seen: list[int] = []

    class Counting(RatioEstimator):
        name = "counting"

        def fit(self, ctx: FitContext) -> torch.Tensor:
            seen.append(len(ctx.union))
            return torch.where(ctx.union.is_expert, 0.0, -30.0)

    monkeypatch.setitem(REGISTRY, "counting", Counting)
    expert, supp = label_problem(n_e=6, n_s=400)  # clean labels, few trusted: the mixture keeps the union
    union = make_union(expert, supp)
    for refit, fits in ((True, [404] * 3 + [406]), (False, [406])):
        seen.clear()
        est = HeldOutSelection(("counting@defensive=0.5", "counting", "bc"), steps=300, hidden_sizes=(16,), folds=3,
                               refit=refit)  # fmt: skip
        w = est.fit(FitContext(union, target_embedding="onehot"))
        assert est.selected_ == "counting@defensive=0.5" and seen == fits
        assert torch.allclose(w, DefensiveMixture.mix(torch.where(union.is_expert, 0.0, -30.0), 0.5))
        assert set(est.scores_) == {"counting@defensive=0.5", "counting", "bc"}
    seen.clear()  # alone, without its source among the candidates, it is an estimator like any other
    HeldOutSelection(("counting@defensive=0.5", "bc"), steps=10, hidden_sizes=(8,), folds=3).fit(
        FitContext(union, target_embedding="onehot"))  # fmt: skip
    assert seen[:3] == [404] * 3


def test_crossfit_early_stopping_with_folds_that_hold_no_trusted_sample() -> None:
    """Three trusted samples over five folds: the folds without one borrow another's for early
    stopping instead of failing (the input-shift test meets this on a handful of trusted samples)."""
    expert, supp = label_problem(n_e=3, n_s=200)
    r = fit_weights(expert, supp, "crossfit@use_target=false@early_stopping=true@steps=40@hidden_sizes=8",
                    target_embedding="onehot")  # fmt: skip
    assert r.weights.shape == (203,) and bool(torch.isfinite(r.log_ratio).all())
    assert "disc/input_steps_kept" in r.diagnostics or any(k.endswith("_steps_kept") for k in r.diagnostics)
