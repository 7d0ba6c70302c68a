"""Atari recipe: the DQN Replay format loader, stacking, union batches, a tiny benchmark."""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from recipe_checks import LOGGERS, assert_logged, assert_round_trip, needs

from lightning_iswbc import fetch_batch
from recipes.atari.replay import (
    BYTES_PER_TRANSITION,
    ReplayDataset,
    SplitBatchSampler,
    checkpoint_exists,
    load_setting,
    read_checkpoint,
    write_checkpoint,
)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _frames(n: int) -> np.ndarray:
    # Frame i is filled with the value i + 1, so that stacks can be read back.
    vals = (np.arange(n) % 200 + 1).astype(np.uint8)
    return np.broadcast_to(vals[:, None, None], (n, 84, 84)).copy()


def _write(directory, ckpt: int, n: int, terminal_at=(), num_actions: int = 9) -> None:
    rng = np.random.default_rng(ckpt)
    term = np.zeros(n, np.uint8)
    term[list(terminal_at)] = 1
    write_checkpoint(str(directory), ckpt, _frames(n), rng.integers(num_actions, size=n).astype(np.int32),
                     rng.random(n).astype(np.float32), term)  # fmt: skip


@pytest.fixture
def replay_dir(tmp_path):
    for c in (45, 46, 47, 48, 49):
        _write(tmp_path, c, 40, terminal_at=(9, 25))
    return tmp_path


def test_files_are_the_dqn_replay_layout(replay_dir):
    names = sorted(os.listdir(replay_dir))
    for k in ("observation", "action", "reward", "terminal"):
        assert f"$store$_{k}_ckpt.49.gz" in names
    assert "add_count_ckpt.49.gz" in names and "invalid_range_ckpt.49.gz" in names
    with gzip.open(replay_dir / "$store$_observation_ckpt.49.gz") as f:
        obs = np.load(f, allow_pickle=False)
    assert obs.dtype == np.uint8 and obs.shape == (40, 84, 84)
    with gzip.open(replay_dir / "$store$_action_ckpt.49.gz") as f:
        assert np.load(f, allow_pickle=False).dtype == np.int32
    assert checkpoint_exists(str(replay_dir), 49) and not checkpoint_exists(str(replay_dir), 44)


def test_read_first_k_and_errors(replay_dir, tmp_path):
    d = read_checkpoint(str(replay_dir), 49, first=12)
    assert len(d["observation"]) == 12 and d["terminal"][9] == 1
    with pytest.raises(FileNotFoundError, match=r"observation_ckpt\.3\.gz"):
        read_checkpoint(str(replay_dir), 3)
    with pytest.raises(ValueError, match="single frames"):
        write_checkpoint(str(tmp_path / "x"), 0, np.zeros((2, 84, 84, 4), np.uint8), np.zeros(2), np.zeros(2), np.zeros(2))
    # A pickled object array is refused: replay files are data, never code.
    bad = tmp_path / "bad"
    _write(bad, 1, 5)
    with gzip.open(bad / "$store$_action_ckpt.1.gz", "wb") as f:
        np.save(f, np.array([{"a": 1}] * 5, dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="allow_pickle"):
        read_checkpoint(str(bad), 1)


def test_stacks_respect_episode_boundaries(replay_dir):
    ds = ReplayDataset([read_checkpoint(str(replay_dir), 49)])
    obs = ds.__getitems__([0, 2, 5, 10, 11, 13, 26])["obs"]
    assert obs.dtype == torch.uint8 and obs.shape == (7, 4, 84, 84)
    first_pixel = obs[:, :, 0, 0].tolist()  # frame i holds the value i + 1
    assert first_pixel == [
        [0, 0, 0, 1],  # start of the slice: zeros before it
        [0, 1, 2, 3],
        [3, 4, 5, 6],
        [0, 0, 0, 11],  # 9 is terminal: episode 2 starts at 10
        [0, 0, 11, 12],
        [11, 12, 13, 14],
        [0, 0, 0, 27],  # 25 is terminal
    ]
    # Single-sample access agrees with the batch, and frames are stored once.
    assert torch.equal(ds[13]["obs"], obs[5])
    assert ds.nbytes == len(ds) * BYTES_PER_TRANSITION + 84 * 84  # + the shared zero frame


def test_union_buffers_never_share_a_stack(replay_dir):
    data = load_setting(str(replay_dir), first=20)
    u = data.union
    assert len(u) == 100 and u.num_expert == 20
    assert u.buffer_ranges == [(0, 20), (20, 40), (40, 60), (60, 80), (80, 100)]
    b = fetch_batch(u, torch.tensor([0, 19, 20, 21, 99]))
    assert b["is_expert"].tolist() == [True, True, False, False, False]
    assert b["index"].tolist() == [0, 19, 20, 21, 99]
    px = b["obs"][:, :, 0, 0].tolist()
    assert px[2] == [0, 0, 0, 1]  # first transition of buffer 45: nothing from the expert buffer before it
    assert px[3] == [0, 0, 1, 2]
    assert px[1] == [17, 18, 19, 20]
    assert torch.equal(u[21]["obs"], b["obs"][3])
    assert data.num_actions == 9
    # Frames are held once: the expert and supplementary parts are views of the union's store.
    assert data.expert.base is u.all and u.supplementary_data.base is u.all
    assert torch.equal(data.expert.__getitems__([19])["obs"], b["obs"][1:2])
    with pytest.raises(IndexError, match=r"\[0, 20\)"):
        data.expert.__getitems__([20])


def test_noisy_setting_replaces_one_buffer(replay_dir):
    clean = load_setting(str(replay_dir), "full_replay", first=40)
    noisy = load_setting(str(replay_dir), "noisy_expert", first=40, num_actions=9, seed=3)
    a_c, a_n = clean.union.all.actions, noisy.union.all.actions
    changed = torch.zeros(200, dtype=torch.bool)
    changed[40:80] = True  # checkpoint 45 comes first among the supplementary buffers
    assert torch.equal(a_c[~changed], a_n[~changed])
    assert (a_c[changed] != a_n[changed]).float().mean() > 0.5
    assert int(a_n.max()) < 9
    assert noisy.union.is_corrupted.tolist() == changed.tolist()
    assert clean.union.is_corrupted is None
    again = load_setting(str(replay_dir), "noisy_expert", first=40, num_actions=9, seed=3)
    assert torch.equal(again.union.all.actions, a_n)
    with pytest.raises(ValueError, match="noisy_ckpt"):
        load_setting(str(replay_dir), "noisy_expert", noisy_ckpt=49)
    with pytest.raises(ValueError, match="setting"):
        load_setting(str(replay_dir), "mixed")


def test_split_batch_sampler_is_even_and_deterministic():
    s = SplitBatchSampler([(0, 10), (10, 1000), (1000, 1010)], batch_size=7, num_batches=50, seed=1)
    batches = list(s)
    assert len(batches) == len(s) == 50
    idx = torch.tensor(batches)
    assert ((idx[:, :3] >= 0) & (idx[:, :3] < 10)).all()
    assert ((idx[:, 3:5] >= 10) & (idx[:, 3:5] < 1000)).all()
    assert ((idx[:, 5:] >= 1000) & (idx[:, 5:] < 1010)).all()
    assert batches == list(s)
    s.set_epoch(1)
    assert batches != list(s)
    with pytest.raises(ValueError, match="number of buffers"):
        SplitBatchSampler([(0, 1), (1, 2)], batch_size=1, num_batches=1)
    with pytest.raises(ValueError, match="stop > start"):
        SplitBatchSampler([(3, 3)], batch_size=1, num_batches=1)


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\(\)`")
def test_policy_normalises_uint8_and_exposes_features():
    from recipes.atari.train import AtariPolicy

    torch.manual_seed(0)
    pol = AtariPolicy(num_actions=6)
    obs = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    assert pol.features(obs).shape == (3, 512)
    assert torch.allclose(pol(obs), pol(obs.float()))  # /255 happens inside, whatever the dtype
    batch = {"obs": obs, "action": torch.tensor([0, 5, 2])}
    lp = pol.log_prob(batch)
    assert lp.shape == (3,) and (lp < 0).all()
    loss = pol.training_step({**batch, "weight": torch.tensor([0.0, 0.0, 2.0])}, 0)
    assert torch.allclose(loss, -2 * lp[2] / 3)


def test_transitions_carry_next_stack_done_and_initial_flags(replay_dir):
    ds = ReplayDataset([read_checkpoint(str(replay_dir), 49)], with_next=True)
    b = ds.__getitems__([0, 8, 9, 10, 39])
    # Frame i holds i + 1; 9 is terminal, 39 ends the slice: their next stack is their own.
    assert b["next_obs"][:, :, 0, 0].tolist() == [[0, 0, 1, 2], [7, 8, 9, 10], [7, 8, 9, 10], [0, 0, 11, 12], [37, 38, 39, 40]]
    assert b["done"].tolist() == [0.0, 0.0, 1.0, 0.0, 1.0]
    assert b["is_init"].tolist() == [True, False, False, True, False]
    assert ds.initial_indices().tolist() == [0, 10, 26]
    plain = ReplayDataset([read_checkpoint(str(replay_dir), 49)]).__getitems__([0, 9, 10])
    assert "next_obs" not in plain and plain["is_init"].tolist() == [True, False, True]  # episode pooling reads it


def test_every_method_builds_its_callback(replay_dir):
    from lightning_iswbc import DemoDICECallback, DiscriminatorCallback, DWBCCallback
    from recipes.atari.train import Config, run, weighting_callback

    with pytest.raises(ValueError, match="`method` should be one of"):
        run(Config(data_dir=str(replay_dir), method="gail"))
    data = load_setting(str(replay_dir), first=20, num_actions=9, with_next=True)
    expected = {"bc": None, "nbcu": None, "oracle": None, "iswbc": DiscriminatorCallback,
                "iswbc_paper": DiscriminatorCallback, "iswbc_paper_cnn": DiscriminatorCallback,
                "dwbc": DWBCCallback, "demodice": DemoDICECallback}  # fmt: skip
    for method, cls in expected.items():
        cb = weighting_callback(Config(method=method), data)
        assert (cb is None) if cls is None else type(cb) is cls, method
    names = {m: weighting_callback(Config(method=m), data).estimator.name for m in ("iswbc", "iswbc_paper", "iswbc_paper_cnn")}
    assert names == {"iswbc": "factorised", "iswbc_paper": "paper", "iswbc_paper_cnn": "paper"}
    assert weighting_callback(Config(method="iswbc_paper"), data).schedule == "joint"
    cb = weighting_callback(Config(method="demodice"), data)
    assert len(cb.rule.initial_states) == 5 * 2  # each 20-step slice holds its own start and the episode after step 9


def test_benchmark_tiny_run_writes_results_and_resumes(tmp_path, capsys):
    pytest.importorskip("ale_py")
    pytest.importorskip("cv2")
    game = tmp_path / "data" / "MsPacman"
    for c in (45, 46, 47, 48, 49):
        _write(game, c, 30, terminal_at=(12,))
    (game / "scores.json").write_text(json.dumps({"random": {"mean": 100.0}, "ckpt49": {"mean": 1100.0}}))
    out = tmp_path / "out"
    args = ["--games", "MsPacman", "--settings", "noisy_expert", "--methods", "bc,iswbc_paper,dwbc,demodice", "--seeds", "0",
            "--steps", "2", "--batch-size", "10", "--eval-episodes", "1", "--eval-max-steps", "20",
            "--data", str(tmp_path / "data"), "--out", str(out)]  # fmt: skip
    proc = subprocess.run([sys.executable, "-m", "recipes.atari.benchmark", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    import csv

    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == ["bc", "iswbc_paper", "dwbc", "demodice"]
    assert {r["setting"] for r in rows} == {"noisy_expert"}
    assert float(rows[1]["weights/ess"]) > 0 and "weights/auc_clean_vs_corrupted" in rows[1]
    table = (out / "results.md").read_text()
    assert "| noisy_expert | iswbc_paper |" in table and "| | Expert | 1100 |" in table
    assert (out / "MsPacman_noisy_expert.png").exists()
    assert "runs: 4/4" in proc.stderr and "GPU available" not in proc.stdout + proc.stderr
    assert_logged(out / "logs", "csv", "atari", ["MsPacman_noisy_expert_bc_s0"], ["eval/score"])
    assert_logged(out / "logs", "csv", "atari", ["MsPacman_noisy_expert_iswbc_paper_s0"], ["eval/score", "weights/ess"])
    # A second call finds every run done and trains nothing.
    from recipes.atari import benchmark

    mtime = os.path.getmtime(out / "runs" / "MsPacman_noisy_expert_bc_s0.json")
    benchmark.main(args)
    assert "0 runs to do, 4 done already" in capsys.readouterr().out
    assert os.path.getmtime(out / "runs" / "MsPacman_noisy_expert_bc_s0.json") == mtime
    # Resuming with another budget would mix scales in one table: refused, nothing run.
    with pytest.raises(SystemExit, match=r"steps=2\).*\(steps=3\)"):
        benchmark.main([*args, "--steps", "3"])
    assert_round_trip(benchmark.main, out, tmp_path / "again")  # every run is found done there too


@pytest.mark.parametrize("logger", LOGGERS)
def test_train_command_logs_every_run(replay_dir, tmp_path, monkeypatch, logger):
    pytest.importorskip("ale_py")
    needs(logger)
    from recipes.atari.train import main

    monkeypatch.setenv("WANDB_MODE", "offline")
    out = tmp_path / "out"
    row = main(["--data-dir", str(replay_dir), "--setting", "noisy_expert", "--method", "iswbc_paper", "--steps", "2",
                "--batch-size", "10", "--first", "20", "--eval-episodes", "1", "--eval-max-steps", "20",
                "--logger", logger, "--out", str(out)])  # fmt: skip
    assert row["steps"] == 2 and (out / "MsPacman_noisy_expert_iswbc_paper_s0.json").exists()
    assert "first: 20" in (out / "config.yaml").read_text()
    assert_logged(out / "logs", logger, "atari", ["MsPacman_noisy_expert_iswbc_paper_s0"], ["eval/score", "weights/ess"])


def test_generate_writes_replay_checkpoints_and_resumes(tmp_path):
    pytest.importorskip("ale_py")
    pytest.importorskip("cv2")
    from recipes.atari import generate

    args = ["--games", "Qbert", "--transitions", "6", "--random-episodes", "1", "--out", str(tmp_path)]
    generate.main(args)
    game = tmp_path / "Qbert"
    scores = json.loads((game / "scores.json").read_text())
    assert scores["random"]["mean"] is not None and len(scores["random"]["scores"]) == 1
    assert {f"ckpt{c}" for c in (45, 46, 47, 48, 49)} <= set(scores)
    data = load_setting(str(game), first=None)
    assert len(data.union) == 30 and data.union.buffer_ranges[0] == (0, 6)
    assert fetch_batch(data.union, torch.arange(30))["obs"].shape == (30, 4, 84, 84)
    mtime = os.path.getmtime(game / "$store$_observation_ckpt.49.gz")
    generate.main(args)  # every checkpoint is there: nothing is regenerated
    assert os.path.getmtime(game / "$store$_observation_ckpt.49.gz") == mtime


def test_search_expert_breaks_ties_deterministically():
    from recipes.atari.generate import pick

    v = np.array([1.0, 3.0, 3.0, 0.0, 3.0])
    assert pick(v, previous=None) == 1  # lowest index among the best
    assert pick(v, previous=4) == 4  # the previous action, when it is among the best
    assert pick(v, previous=0) == 1  # not among the best: lowest index
    assert pick(np.zeros(4), previous=2) == 2  # all equal: keep going
