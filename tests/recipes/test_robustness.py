"""The robustness suite: its corrupted digits, checked cell by cell, and the suite run tiny."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

pytest.importorskip("sklearn")
from sklearn.datasets import load_digits  # noqa: E402
from sklearn.linear_model import LogisticRegression  # noqa: E402

from recipes.robustness.corruptions import KINDS, _split, make, parse, shift_score  # noqa: E402

CELLS = ["symmetric:0.4@100", "pairflip:0.45@100", "concentrated:0.6@100", "instance@100", "ood:0.3@100",
         "covariate@100"]  # fmt: skip


def _pixels() -> tuple[np.ndarray, np.ndarray]:
    d = load_digits()
    return (d.data / 16.0).astype(np.float32), d.target.astype(np.int64)


@pytest.mark.parametrize("spec", CELLS)
def test_every_cell_has_the_shapes_and_types_of_the_digits_data(spec: str) -> None:
    d = make(spec, seed=0)
    n_s = len(d.supplementary["action"])
    assert d.trusted["obs"].shape == (100, 64) and d.supplementary["obs"].shape == (n_s, 64)
    assert d.test["obs"].shape == (539, 64) and n_s == 1797 - 539 - 100
    for part in (d.trusted, d.supplementary, d.test):
        assert part["obs"].dtype == torch.float32 and part["action"].dtype == torch.int64
        assert int(part["action"].min()) >= 0 and int(part["action"].max()) <= 9
    assert d.is_corrupted.dtype == torch.bool and d.is_corrupted.shape == (n_s,)
    assert d.clean_action.shape == (n_s,)


@pytest.mark.parametrize("spec", CELLS)
def test_every_cell_is_a_function_of_its_seed(spec: str) -> None:
    a, b, c = make(spec, 3), make(spec, 3), make(spec, 4)
    for key in ("obs", "action"):
        assert torch.equal(a.supplementary[key], b.supplementary[key]) and torch.equal(a.trusted[key], b.trusted[key])
    assert torch.equal(a.is_corrupted, b.is_corrupted)
    assert not torch.equal(a.trusted["obs"], c.trusted["obs"])


@pytest.mark.parametrize("kind", ["symmetric", "pairflip"])
def test_symmetric_and_pairflip_corrupt_exactly_the_flagged_labels_at_the_rate(kind: str) -> None:
    d = make(f"{kind}:0.4@100", seed=1)
    bad, y, clean = d.is_corrupted, d.supplementary["action"], d.clean_action
    assert int(bad.sum()) == round(0.4 * len(bad))
    assert (y[bad] != clean[bad]).all() and (y[~bad] == clean[~bad]).all()
    if kind == "pairflip":
        assert (y[bad] == (clean[bad] + 1) % 10).all()


def test_the_split_is_the_digits_recipes() -> None:
    """Same permutation as ``recipes.digits.run.make_data``: its trusted rows are this suite's."""
    x, y = _pixels()
    rng = np.random.default_rng(5)
    perm = rng.permutation(len(x))
    test, train, _ = _split(5)
    assert (test == perm[:539]).all() and (train == perm[539:]).all()
    d = make("symmetric:0.4@100", 5)
    assert torch.equal(d.trusted["obs"], torch.as_tensor(x[train[:100]]))


def test_concentrated_noise_touches_two_classes_only() -> None:
    d = make("concentrated:0.6@100", seed=2)
    bad, y, clean = d.is_corrupted, d.supplementary["action"], d.clean_action
    pair = sorted(set(clean[bad].tolist()))
    assert len(pair) == 2 and sorted(set(y[bad].tolist())) == pair
    assert (y[bad] != clean[bad]).all() and (y[~bad] == clean[~bad]).all()
    for a in pair:  # the rate holds within each of the two classes
        assert int(bad[clean == a].sum()) == round(0.6 * int((clean == a).sum()))


def test_instance_noise_flips_exactly_where_the_weak_classifier_errs() -> None:
    x, y = _pixels()
    _, train, rng = _split(0)
    fit = rng.choice(len(train), size=40, replace=False)
    weak = LogisticRegression(max_iter=2000).fit(x[train[fit]], y[train[fit]])
    pred = weak.predict(x[train[100:]])
    d = make("instance@100", seed=0)
    assert (d.supplementary["action"].numpy() == pred).all()
    assert (d.is_corrupted.numpy() == (pred != y[train[100:]])).all()
    assert (d.clean_action.numpy() == y[train[100:]]).all()
    assert 0.15 < d.noise_rate < 0.35


def test_ood_rows_are_not_digits_and_are_flagged() -> None:
    x, _ = _pixels()
    d = make("ood:0.3@100", seed=0)
    bad = d.is_corrupted
    assert int(bad.sum()) == round(0.3 * len(bad))
    assert (d.clean_action[bad] == -1).all() and (d.clean_action[~bad] >= 0).all()
    digits = {row.tobytes() for row in x}
    rows = d.supplementary["obs"].numpy()
    assert all(r.tobytes() not in digits for r in rows[bad.numpy()])
    assert all(r.tobytes() in digits for r in rows[~bad.numpy()])
    # half noise (values off the 1/16 grid), half a digit's own pixels permuted (on the grid)
    on_grid = np.isclose(rows[bad.numpy()] * 16, np.round(rows[bad.numpy()] * 16)).all(1)
    assert abs(int(on_grid.sum()) - int(bad.sum()) // 2) <= 1


def test_covariate_shift_has_clean_labels_and_its_known_ratio() -> None:
    x, y = _pixels()
    _, train, _ = _split(0)
    d = make("covariate@100", seed=0, fresh=0.2, sharpness=2.0)
    assert not d.is_corrupted.any() and d.true_ratio is not None
    pop = x[train]
    index = {r.tobytes(): i for i, r in enumerate(pop)}
    union = torch.cat([d.trusted["obs"], d.supplementary["obs"]]).numpy()
    rows = np.array([index[r.tobytes()] for r in union])  # every row is a training-split row
    assert (torch.cat([d.trusted["action"], d.supplementary["action"]]).numpy() == y[train][rows]).all()
    q = 1 / (1 + np.exp(-2.0 * shift_score(pop, pop)))
    d_e, p = q / q.sum(), np.full(len(pop), 1 / len(pop))
    d_u = (100 * d_e + 1158 * (0.8 * p + 0.2 * d_e)) / 1258
    assert np.allclose(d.true_ratio.numpy(), (d_e / d_u)[rows], rtol=1e-5)
    # the trusted rows lean to the high end of s(x), the supplementary ones much less
    s = shift_score(pop, pop)[rows]
    assert s[:100].mean() > s[100:].mean() + 0.3
    assert float(d.true_ratio[:100].mean()) > float(d.true_ratio[100:].mean())
    # the test split is reweighted to d_E: its weight is q on each test row
    assert d.test["weight"].shape == (539,) and float(d.test["weight"].min()) > 0


def test_trusted_sizes_10_100_1000_fit_and_the_rest_is_refused() -> None:
    for n in (10, 100, 1000):
        d = make(f"symmetric:0.4@{n}", 0)
        assert len(d.trusted["action"]) == n and len(d.supplementary["action"]) == 1258 - n
    with pytest.raises(ValueError, match="trusted size should be in"):
        parse("symmetric:0.4@1258")
    with pytest.raises(ValueError, match="kind should be one of"):
        parse("gaussian:0.1@100")
    with pytest.raises(ValueError, match="noise rate should be in"):
        parse("symmetric:1.5@100")
    with pytest.raises(ValueError, match="takes no rate"):
        parse("instance:0.2@100")
    assert parse("pairflip") == ("pairflip", 0.45, 100) and set(KINDS) >= {"covariate", "ood"}


def test_weight_quality_reads_flat_weights_as_flat_however_they_rank() -> None:
    """An AUC near 1 with nearly flat weights: mass on corrupted = their share, ESS 1."""
    from recipes.robustness.report import weight_quality

    is_trusted = np.r_[np.ones(10, bool), np.zeros(100, bool)]
    bad = np.r_[np.zeros(70, bool), np.ones(30, bool)]
    w = np.r_[np.ones(10), np.full(70, 1.001), np.full(30, 0.999)]
    q = weight_quality(w, is_trusted, bad)
    assert q["auc_clean_vs_corrupted"] == 1.0 and q["ess"] > 0.999
    assert abs(q["mass_corrupted"] - 0.3) < 1e-3 and q["corrupted_share"] == 0.3
    q = weight_quality(np.r_[np.ones(80), np.zeros(30)], is_trusted, bad)
    assert q["mass_corrupted"] == 0.0 and abs(q["ess"] - 80 / 110) < 1e-9
    ratio = np.linspace(0.1, 2, 110)
    q = weight_quality(2 * ratio, is_trusted, bad, ratio)
    assert q["spearman_true_ratio"] == pytest.approx(1.0) and q["trusted_w_over_true"] == pytest.approx(2.0)


def test_suite_runs_tiny_writes_its_table_and_the_report_regenerates_from_run_files(tmp_path, capsys) -> None:  # noqa: ANN001
    import os
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("lightning_iswbc")
    root = Path(__file__).parents[2]
    out = tmp_path / "suite"
    cmd = [sys.executable, "-m", "recipes.robustness", "--cells", "instance@100,covariate@100", "--seeds", "0,1",
           "--methods", "bc,nbcu,iswbc", "--steps", "5", "--control", "", "--control-trained", "",
           "--default", "factorised@steps=5@refine_steps=5@rounds=1@folds=2@hidden_sizes=16", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(root)}, capture_output=True, text=True, timeout=300,
                          cwd=root)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(list((out / "runs").glob("*.json"))) == 12
    md = (out / "results.md").read_text()
    assert "| instance@100 | iswbc | 2 |" in md and "| covariate@100 | iswbc | 2 |" in md
    assert "Worst cell against max(BC, NBCU)" in md and (out / "paired.png").stat().st_size > 0
    csv_text = (out / "results.csv").read_text()
    assert csv_text.count("\n") == 13 and "mass_corrupted" in csv_text and "spearman_true_ratio" in csv_text
    # the table again from the run files alone, the CSV and Markdown gone
    from recipes.robustness.run import main

    (out / "results.md").unlink()
    (out / "results.csv").unlink()
    main(["--report-only", "--out", str(out), "--no-progress"])
    assert (out / "results.md").read_text() == md and (out / "results.csv").read_text() == csv_text
    # a finished run is not run again: the same command resumes with nothing to do
    capsys.readouterr()
    main(cmd[3:])
    assert "0 runs to do, 12 done already" in capsys.readouterr().out
    for noise in ("GPU available", "Tip", "Trainer.fit"):  # one quiet view: none of Lightning's banners
        assert noise not in proc.stdout + proc.stderr, noise


def test_control_cells_parse_and_the_weaker_policy_is_a_fixed_perturbation_of_the_expert() -> None:
    from recipes.robustness.control import parse as parse_control
    from recipes.robustness.control import weaker

    assert parse_control("Hopper-v5:worse") == ("Hopper-v5", "worse", 20)
    assert parse_control("Hopper-v5:noisy_expert:1") == ("Hopper-v5", "noisy_expert", 1)
    with pytest.raises(ValueError, match="SETTING one of"):
        parse_control("Hopper-v5:full_replay")
    with pytest.raises(ValueError, match="positive whole number"):
        parse_control("Hopper-v5:worse:0")
    assert parse_control("Ant-v5:gaussian") == ("Ant-v5", "gaussian", 20)
    from recipes.robustness.control import gaussian_policy

    low, high = -np.ones(3, dtype=np.float32), np.ones(3, dtype=np.float32)
    noisy = gaussian_policy(lambda obs: np.array([0.0, 0.0, 0.9]), low, high, 0.5, seed=0)
    acts = np.stack([noisy(None) for _ in range(4000)])
    assert acts.dtype == np.float32 and (acts >= -1).all() and (acts <= 1).all()
    assert np.abs(acts[:, :2].mean(0)).max() < 0.03 and np.allclose(acts[:, :2].std(0), 0.5, atol=0.03)
    assert (acts[:, 2] == 1).mean() > 0.3  # clipped at the box
    again = gaussian_policy(lambda obs: np.zeros(3), low, high, 0.5, seed=0)
    assert np.array_equal(again(None), gaussian_policy(lambda obs: np.zeros(3), low, high, 0.5, seed=0)(None))
    pytest.importorskip("gymnasium")
    from recipes.mujoco.experts import load_expert

    expert = load_expert("Hopper-v5")
    a, b, c = weaker(expert, 0.3, seed=0), weaker(expert, 0.3, seed=0), weaker(expert, 0.3, seed=0, draw=1)
    assert np.array_equal(a.weight, b.weight) and not np.array_equal(a.weight, c.weight)
    delta = a.weight - expert.weight
    assert np.abs(delta).mean() == pytest.approx(0.3 * np.abs(expert.weight).mean() * np.sqrt(2 / np.pi), rel=0.3)


def test_other_agent_and_replay_cells_add_a_second_agents_data_flagged_as_corrupted(monkeypatch, tmp_path) -> None:  # noqa: ANN001
    """``other_agent``: 10 clean expert trajectories and the second agent's own; ``replay``: the same
    10 and every transition of its training's replay; both flag exactly the second agent's part, and
    without its files the cell says which command makes them."""
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    pytest.importorskip("h5py")
    from recipes.mujoco import data as mujoco_data
    from recipes.mujoco import experts
    from recipes.mujoco.data import collect, to_hdf5
    from recipes.robustness import control

    rng = np.random.default_rng(0)
    source = collect("Hopper-v5", lambda obs: rng.uniform(-1, 1, 3).astype(np.float32), 11, seed=0, max_steps=30)
    monkeypatch.setattr(experts, "ensure_minari", lambda env: ("iswbc/hopper/expert-v0", None))
    monkeypatch.setattr(mujoco_data, "load_minari", lambda eid: source)
    with pytest.raises(FileNotFoundError, match="--algo sac"):
        control.load("Hopper-v5:other_agent", 0, agent_dir=str(tmp_path))
    g = np.random.default_rng(1)
    agent = experts.MLPExpert([g.normal(size=(8, 11)), g.normal(size=(3, 8))], [np.zeros(8), np.zeros(3)], 1.0, 0.0, 0.0)
    agent.save(tmp_path / "Hopper-v5.npz")
    replay = collect("Hopper-v5", lambda obs: rng.uniform(-1, 1, 3).astype(np.float32), 4, seed=5, max_steps=25)
    to_hdf5(tmp_path / "Hopper-v5_replay.hdf5", replay)
    clean = sum(len(t["reward"]) for t in source[1:11])
    for setting, n_worse in (("other_agent", 3), ("replay", 3)):
        d = control.load(f"Hopper-v5:{setting}", 0, n_worse=n_worse, agent_dir=str(tmp_path))
        flags = d.is_corrupted
        assert not flags[:clean].any() and flags[clean:].all()
        if setting == "replay":
            assert len(flags) - clean == sum(len(t["reward"]) for t in replay)
            assert np.isnan(d.worse_sigma)
    with pytest.raises(ValueError, match="SETTING one of"):
        control.parse("Hopper-v5:replays")
    with pytest.raises(ValueError, match="read by the other_agent and replay cells only"):
        control.load("Hopper-v5:worse", 0, agent_dir=str(tmp_path))


def test_a_trained_control_cell_trains_the_mujoco_recipes_policy_on_the_cells_data(monkeypatch, tmp_path, capsys) -> None:  # noqa: ANN001
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    from recipes.mujoco.data import collect, make_own
    from recipes.robustness import control, run

    rng = np.random.default_rng(0)
    trajs = collect("Hopper-v5", lambda obs: rng.uniform(-1, 1, 3).astype(np.float32), 6, seed=0, max_steps=40)
    offset, supp = 0, []
    for t in trajs[1:]:
        supp.append({**t, "row": np.arange(offset, offset + len(t["reward"]))})
        offset += len(t["reward"])
    flags = np.concatenate([np.full(len(t["reward"]), i >= 3) for i, t in enumerate(supp)])
    d = make_own(trajs[:1], supp, flags)
    monkeypatch.setattr(control, "load", lambda cell, seed: control.ControlData(d))
    from recipes.mujoco.train import Config as MujocoConfig
    from recipes.mujoco.train import run as train_run

    with pytest.raises(ValueError, match="would be ignored"):  # given data and a data field of the config
        train_run(MujocoConfig(env="Hopper-v5", subsample=5, steps=1), data=d)
    with pytest.raises(SystemExit):  # options of trained control cells, and none to read them
        run.main(["--quick", "--control-steps", "10", "--report-only", "--out", str(tmp_path)])
    assert "configure the trained control cells" in capsys.readouterr().err
    cfg = run.Config(control_steps=20, default="paper@steps=5")
    rows = [run.run_control("Hopper-v5:worse", m, 0, cfg) for m in ("nbcu", "iswbc")]
    for row, m in zip(rows, ("nbcu", "iswbc")):
        assert row["suite"] == "control" and row["method"] == m and np.isfinite(row["score"])
        assert row["noise_rate"] == pytest.approx(float(flags.mean()))
    assert 0 <= rows[1]["mass_corrupted"] <= 1 and rows[1]["corrupted_share"] == pytest.approx(float(flags.mean()))
    # two seeds of each into the report: the control table and the paired line for its cell
    two = [{**r, "seed": s, "score": r["score"] + 0.1 * s} for r in rows for s in (0, 1)]
    md = run.write_report(two, tmp_path, "# t")
    assert "## Trained control cells" in md and "| Hopper-v5:worse | iswbc | 2 |" in md
    assert "| Hopper-v5:worse |" in md.split("## The default")[1] and (tmp_path / "paired.png").exists()


def test_selection_table_scores_each_pick_against_the_candidates_runs() -> None:
    from recipes.robustness.report import selection_table

    def sel(picked: str) -> dict:
        return {"selected/select": 1.0, f"selected/{picked}": 1.0,
                **{f"select/{c}/logloss": v for c, v in (("labels", 0.3), ("bc", 0.5), ("nbcu", 0.9))}}

    acc = {("bc", 0): 0.90, ("nbcu", 0): 0.80, ("iswbc_labels", 0): 0.95,
           ("bc", 1): 0.90, ("nbcu", 1): 0.80, ("iswbc_labels", 1): 0.85}
    rows = [{"cell": "a@1", "method": m, "seed": s, "accuracy": a} for (m, s), a in acc.items()]
    rows += [{"cell": "a@1", "method": "iswbc", "seed": 0, "accuracy": 0.95, "selection": sel("labels")},
             {"cell": "a@1", "method": "iswbc", "seed": 1, "accuracy": 0.85, "selection": sel("labels")}]
    text, lines = selection_table(rows, ["a@1"])
    assert "| a@1 | labels, labels | 1/2 | 2.5 | labels 0.30, bc 0.50, nbcu 0.90 |" in text
    assert lines == ["Hit rate 1 of 2 (cell, seed) pairs; regret 2.5 points on average, 5.0 at worst."]
    # a seed without every candidate's run is not scored
    text, lines = selection_table([r for r in rows if (r["method"], r["seed"]) != ("bc", 1)], ["a@1"])
    assert "| a@1 | labels | 1/1 | 0.0 |" in text


def test_demodice_and_dwbc_train_on_a_digits_cell_each_row_a_one_step_episode() -> None:
    import torch

    from recipes.robustness import run

    d = {"obs": torch.rand(3, 64), "action": torch.tensor([0, 1, 2])}
    ep = run._one_step_episodes(d)
    assert ep["done"].tolist() == [1.0, 1.0, 1.0] and ep["is_init"].all() and torch.equal(ep["next_obs"], d["obs"])
    cfg = run.Config(steps=5)
    dice = run.run_trained("symmetric:0.4@100", "demodice", 0, cfg)
    dwbc = run.run_trained("symmetric:0.4@100", "dwbc", 0, cfg)
    assert 0 <= dice["accuracy"] <= 1 and 0 <= dwbc["accuracy"] <= 1
    assert 0 <= dice["mass_corrupted"] <= 1 and dice["corrupted_share"] == pytest.approx(0.4, abs=0.01)
    assert "mass_corrupted" not in dwbc and "selection" not in dice  # DWBC keeps no weight per row
    with pytest.raises(ValueError, match="unknown method"):
        run.run_trained("symmetric:0.4@100", "demo_dice", 0, cfg)


def test_paired_rows_break_a_tie_the_same_way_whatever_the_order_of_the_runs() -> None:
    """Two methods level on a cell: the default is paired with the same one (the first by name),
    however the run files were listed."""
    from recipes.robustness.report import paired_rows

    rows = [{"cell": "a@1", "method": m, "seed": s, "accuracy": acc}
            for s in (0, 1) for m, acc in (("iswbc", 0.9), ("iswbc_labels", 0.95), ("bc", 0.95), ("nbcu", 0.5))]  # fmt: skip
    for order in (rows, rows[::-1]):
        (row,) = paired_rows(order, ["a@1"])
        assert (row["best_vs"], row["base_vs"]) == ("bc", "bc")


def test_a_minatar_cell_trains_the_atari_recipes_policy_on_a_learning_dqns_replay(monkeypatch, tmp_path, capsys) -> None:  # noqa: ANN001
    pytest.importorskip("minatar")
    import json

    from recipes.atari import benchmark
    from recipes.atari.minatar import Config as DQNConfig
    from recipes.atari.minatar import train
    from recipes.robustness import control, run

    assert control.parse("MinAtar/breakout:full_replay") == ("MinAtar/breakout", "full_replay", 1)
    for bad in ("MinAtar/breakout:worse", "MinAtar/:full_replay", "MinAtar/breakout:noisy_expert:5"):
        with pytest.raises(ValueError, match="MinAtar/breakout:full_replay"):
            control.parse(bad)
    cfg = run.Config(minatar_dir=str(tmp_path / "data"), default="factorised@steps=20@rounds=1")
    with pytest.raises(FileNotFoundError, match=r"python -m recipes.atari.minatar --game breakout --frames 200000"):
        run.run_control("MinAtar/breakout:full_replay", "nbcu", 0, cfg)
    with pytest.raises(ValueError, match="atari recipe"):
        control.load("MinAtar/breakout:full_replay", 0)
    with pytest.raises(SystemExit):  # a MinAtar cell has no weight-only form
        run.main(["--control", "MinAtar/breakout:full_replay", "--report-only", "--out", str(tmp_path)])
    assert "pass it in --control-trained" in capsys.readouterr().err
    for flags, message in ((["--control-trained", "", "--minatar-dir", "x"], "--minatar-dir is read by"),  # read by none
                           (["--control-trained", "MinAtar/breakout:full_replay", "--control-steps", "10"],
                            "--control-steps is the MuJoCo cells' budget")):  # fmt: skip
        with pytest.raises(SystemExit):
            run.main([*flags, "--report-only", "--out", str(tmp_path)])
        assert message in capsys.readouterr().err

    train(DQNConfig(game="breakout", frames=240, checkpoints=3, buffer_size=200, batch_size=8, target_update=20,
                    replay_start=50, eps_frames=100, eval_episodes=1, eval_max_steps=20, log_every=0),
          str(tmp_path / "data" / "breakout"))  # fmt: skip
    scores_path = tmp_path / "data" / "breakout" / "scores.json"
    scores = json.loads(scores_path.read_text())
    scores["random"]["mean"], scores["ckpt2"]["mean"] = 0.5, 2.5  # a known scale for the normalised score
    scores_path.write_text(json.dumps(scores))
    monkeypatch.setattr(benchmark, "MINATAR", dict(steps=3, batch_size=8, first=None, eval_episodes=1, eval_max_steps=20))
    acfg = control.minatar_config("MinAtar/breakout:noisy_expert", "iswbc", 0, "auto", cfg.minatar_dir)
    assert (acfg.expert_ckpt, acfg.supplementary_ckpts, acfg.noisy_ckpt, acfg.estimator) == (2, (0, 1), 1, "auto")
    assert acfg.iswbc_l2 == 0.0  # one learner for every method: no ISW-BC-only L2 term
    minatar_cells = [c for c in run.grid(run.Config(control_trained=["MinAtar/breakout:full_replay"]), tmp_path)
                     if c.name.startswith("c_MinAtar")]  # fmt: skip
    assert minatar_cells and all(c.settings["iswbc_l2"] == 0.0 for c in minatar_cells)
    with pytest.raises(ValueError, match="noisy_expert only"):
        control.minatar_config("MinAtar/breakout:full_replay", "oracle", 0, "auto", cfg.minatar_dir)
    rows = {m: run.run_control("MinAtar/breakout:noisy_expert", m, 0, cfg) for m in ("nbcu", "iswbc")}
    for m, row in rows.items():
        assert row["suite"] == "control" and row["method"] == m and row["union_size"] == 240
        assert row["score"] == pytest.approx((row["return"] - 0.5) / 2.0) and row["noise_rate"] == 0.5
    assert 0 <= rows["iswbc"]["mass_corrupted"] <= 1 and 0 < rows["iswbc"]["ess"] <= 1
    # the grid: no oracle where nothing is corrupted, the atari recipe's budget recorded
    names = [c.name for c in run.grid(replace(cfg, cells=[], control=[], control_trained_seeds=[0], control_trained=[
        "MinAtar/breakout:full_replay", "MinAtar/breakout:noisy_expert"]), tmp_path)]  # fmt: skip
    assert "c_MinAtar_breakout_noisy_expert-oracle-s0" in names and "c_MinAtar_breakout_full_replay-oracle-s0" not in names
