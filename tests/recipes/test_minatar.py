"""MinAtar recipe: a tiny DQN run writes replay checkpoints that the replay loader reads, and resumes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from lightning_iswbc import fetch_batch
from recipes.atari.replay import ReplayDataset, load_setting, read_checkpoint, write_checkpoint

TINY = dict(game="breakout", seed=0, buffer_size=200, batch_size=8, target_update=20, replay_start=50, eps_frames=100,
            eval_episodes=2, eval_max_steps=50, log_every=0)  # fmt: skip


def _cfg(**kw):
    from recipes.atari.minatar import Config

    return Config(**{**TINY, **kw})


def test_channel_frames_with_stack_one(tmp_path):
    # Frames of C channels ([n, C, H, W]) are states as they are with stack=1; no minatar needed.
    n = 12
    obs = np.zeros((n, 3, 10, 10), np.uint8)
    obs[np.arange(n), np.arange(n) % 3, np.arange(n) % 10, 0] = 1
    term = np.zeros(n, np.uint8)
    term[4] = 1
    write_checkpoint(str(tmp_path), 0, obs, np.arange(n) % 3, np.zeros(n), term, frame_shape=(3, 10, 10))
    with pytest.raises(ValueError, match=r"\(3, 10, 10\) frames"):
        write_checkpoint(str(tmp_path), 1, obs[:, :2], np.zeros(n), np.zeros(n), term, frame_shape=(3, 10, 10))
    d = read_checkpoint(str(tmp_path), 0)
    assert d["observation"].shape == (n, 3, 10, 10)
    ds = ReplayDataset([d], with_next=True, stack=1)
    b = ds.__getitems__(list(range(n)))
    assert b["obs"].dtype == torch.uint8 and b["obs"].shape == (n, 3, 10, 10)
    assert torch.equal(b["obs"], torch.from_numpy(obs))
    # The next state is the next frame, or the same one at a terminal (4) or the slice end (11).
    nxt = [4 if i == 4 else 11 if i == 11 else i + 1 for i in range(n)]
    assert torch.equal(b["next_obs"], torch.from_numpy(obs[nxt]))
    assert b["is_init"].nonzero().reshape(-1).tolist() == [0, 5]
    # Stacked channel frames are concatenated channel-wise, oldest first, zeros across a terminal.
    s2 = ReplayDataset([d], stack=2).__getitems__([3, 5, 6])["obs"]
    assert s2.shape == (3, 6, 10, 10)
    assert torch.equal(s2[0], torch.from_numpy(np.concatenate([obs[2], obs[3]])))
    assert not s2[1, :3].any() and torch.equal(s2[1, 3:], torch.from_numpy(obs[5]))
    with pytest.raises(ValueError, match="one shape"):
        ReplayDataset([d, {**d, "observation": d["observation"][:, :2]}], stack=1)


def test_tiny_dqn_run_writes_readable_checkpoints(tmp_path):
    pytest.importorskip("minatar")
    from recipes.atari.minatar import train

    out = str(tmp_path / "breakout")
    scores = train(_cfg(frames=300, checkpoints=2), out)
    for k in (0, 1):
        d = read_checkpoint(out, k)
        assert d["observation"].dtype == np.uint8 and d["observation"].shape == (150, 4, 10, 10)
        assert set(np.unique(d["observation"])) <= {0, 1}
        assert d["action"].dtype == np.int32 and d["action"].min() >= 0 and d["action"].max() < 3
        assert d["reward"].dtype == np.float32 and d["terminal"].dtype == np.uint8
    on_disk = json.loads((tmp_path / "breakout" / "scores.json").read_text())
    assert on_disk == json.loads(json.dumps(scores))
    assert on_disk["meta"]["stack"] == 1 and on_disk["meta"]["frame_shape"] == [4, 10, 10]
    assert on_disk["meta"]["num_actions"] == 3 and len(on_disk["random"]["scores"]) == 2
    assert on_disk["ckpt1"]["frames"] == 300 and len(on_disk["ckpt1"]["greedy_scores"]) == 2
    assert on_disk["ckpt0"]["behaviour_episodes"] >= 1  # random-play Breakout episodes are short
    data = load_setting(out, "noisy_expert", expert_ckpt=1, supplementary_ckpts=(0,), noisy_ckpt=0, first=None,
                        num_actions=3, stack=1, with_next=True)  # fmt: skip
    assert len(data.union) == 300 and data.union.buffer_ranges == [(0, 150), (150, 300)]
    b = fetch_batch(data.union, torch.tensor([0, 149, 150, 299]))
    assert b["obs"].shape == (4, 4, 10, 10) and b["obs"].dtype == torch.uint8
    assert torch.equal(b["obs"][1], torch.from_numpy(read_checkpoint(out, 1)["observation"][149]))
    assert b["next_obs"].shape == (4, 4, 10, 10) and b["done"][1] == 1.0


def test_resume_continues_from_the_saved_step(tmp_path, capsys):
    pytest.importorskip("minatar")
    from recipes.atari import minatar

    whole, parts = str(tmp_path / "whole"), str(tmp_path / "parts")
    minatar.train(_cfg(frames=300, checkpoints=2), whole)
    minatar.train(_cfg(frames=150, checkpoints=1), parts)  # stops after checkpoint 0
    state = torch.load(os.path.join(parts, "state.pt"), weights_only=True)
    assert state["step"] == 150 and state["next_ckpt"] == 1 and state["buffer"]["size"] == 150
    mtime = os.path.getmtime(os.path.join(parts, "$store$_observation_ckpt.0.gz"))
    capsys.readouterr()
    # Same slice length, more checkpoints: continues at step 150 instead of starting again.
    minatar.main(["--out", parts, "--frames", "300", "--checkpoints", "2", *_flags()])
    assert "resuming breakout at step 150 (checkpoint 1)" in capsys.readouterr().out
    assert os.path.getmtime(os.path.join(parts, "$store$_observation_ckpt.0.gz")) == mtime
    assert torch.load(os.path.join(parts, "state.pt"), weights_only=True)["step"] == 300
    # The resumed run is the uninterrupted run: same transitions, same greedy scores.
    for k in (0, 1):
        a, b = read_checkpoint(whole, k), read_checkpoint(parts, k)
        for key in a:
            assert np.array_equal(a[key], b[key]), (k, key)
    sw = json.loads((tmp_path / "whole" / "scores.json").read_text())
    sp = json.loads((tmp_path / "parts" / "scores.json").read_text())
    assert sw["ckpt1"]["greedy_scores"] == sp["ckpt1"]["greedy_scores"]
    # A finished run does nothing; other settings are refused.
    minatar.train(_cfg(frames=300, checkpoints=2), parts)
    assert os.path.getmtime(os.path.join(parts, "$store$_observation_ckpt.0.gz")) == mtime
    with pytest.raises(SystemExit, match="lr"):
        minatar.train(_cfg(frames=300, checkpoints=2, lr=1e-3), parts)
    with pytest.raises(SystemExit, match="frames / checkpoints"):
        minatar.train(_cfg(frames=600, checkpoints=2), parts)


def _flags() -> list[str]:
    return [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_benchmark_on_a_tiny_dqn_run_trains_and_scores_every_method(tmp_path, capsys):
    pytest.importorskip("minatar")
    import csv

    from recipes.atari import benchmark, minatar

    data = tmp_path / "data"
    minatar.train(_cfg(frames=240, checkpoints=3), str(data / "breakout"))  # checkpoints 0, 1, 2 of 80 steps
    out = tmp_path / "out"
    args = ["--suite", "minatar", "--games", "breakout", "--data-dir", str(data), "--out", str(out), "--seeds", "0",
            "--steps", "2", "--batch-size", "9", "--eval-episodes", "1", "--eval-max-steps", "30",
            "--methods", "bc,nbcu,iswbc_paper,iswbc,demodice,dwbc,oracle",
            "--estimator", "factorised@steps=5@refine_steps=5@rounds=1@folds=2@hidden_sizes=8"]  # fmt: skip
    benchmark.main(args)
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    # Expert = the last checkpoint, supplementary = the earlier ones, noisy = the one before the expert;
    # the oracle (noisy expert only) drops the noisy checkpoint.
    got = [(r["setting"], r["method"]) for r in rows]
    assert got == [("full_replay", m) for m in ("bc", "nbcu", "iswbc_paper", "iswbc", "demodice", "dwbc")] + [
        ("noisy_expert", m) for m in ("bc", "nbcu", "iswbc_paper", "iswbc", "demodice", "dwbc", "oracle")
    ]
    for r in rows:
        assert (r["suite"], r["expert_ckpt"], r["supplementary_ckpts"], r["noisy_ckpt"]) == ("minatar", "2", "0 1", "1")
        assert r["episodes"] == "1" and float(r["score"]) >= 0
        assert r["union_size"] == ("160" if r["method"] == "oracle" else "240")
    for method in ("iswbc_paper", "iswbc"):
        iswbc_noisy = next(r for r in rows if (r["setting"], r["method"]) == ("noisy_expert", method))
        assert float(iswbc_noisy["weights/ess"]) > 0 and "weights/auc_clean_vs_corrupted" in iswbc_noisy
    table = (out / "results.md").read_text()
    scores = json.loads((data / "breakout" / "scores.json").read_text())
    for setting, method in got:
        assert f"| {setting} | {method} |" in table
    assert f"| | Random | {scores['random']['mean']:.2f} |" in table
    assert f"| | Expert | {scores['ckpt2']['mean']:.2f} |" in table
    # Beside the table: every source checkpoint's greedy score and the random policy's.
    assert f"| random policy | 0% | – | {scores['random']['mean']:.2f} (2) | – |" in table
    assert f"| ckpt 1 | supplementary (noisy: actions made random) | 160 | {scores['ckpt1']['mean']:.2f} (2) |" in table
    assert f"| ckpt 2 | expert | 240 | {scores['ckpt2']['mean']:.2f} (2) |" in table
    # Under it, the methods paired over the seeds and what a valid table needs.
    assert "Paired over seeds, breakout" in table and "| noisy_expert | oracle |" in table
    assert "- the oracle leads or ties: " in table and "- pairs told apart (more than 2 SE): " in table
    assert "(1 seed)" in table  # one seed: a difference, no standard error
    assert (out / "breakout_noisy_expert.png").exists()
    # Resumes: a second call trains nothing; other checkpoints are refused.
    mtime = os.path.getmtime(out / "runs" / "breakout_noisy_expert_bc_s0.json")
    benchmark.main(args)
    assert os.path.getmtime(out / "runs" / "breakout_noisy_expert_bc_s0.json") == mtime
    with pytest.raises(SystemExit, match=r"other settings \(noisy_ckpt=1\) than this grid's \(noisy_ckpt=0\)"):
        benchmark.main([*args, "--noisy-ckpt", "0"])


def test_minatar_policy_is_minatars_network():
    from recipes.atari.train import AtariPolicy, MinAtarCNN

    torch.manual_seed(0)
    pol = AtariPolicy(num_actions=3, suite="minatar", in_channels=4)
    assert isinstance(pol.encoder, MinAtarCNN)
    obs = torch.randint(0, 2, (5, 4, 10, 10), dtype=torch.uint8)
    assert pol.features(obs).shape == (5, 128) and pol(obs).shape == (5, 3)
    convs = [m for m in pol.encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [(16, (3, 3), (1, 1))]


def test_oracle_is_refused_where_every_buffer_is_clean(tmp_path):
    from recipes.atari.train import Config, run

    with pytest.raises(ValueError, match="oracle"):
        run(Config(suite="minatar", data_dir=str(tmp_path), method="oracle", setting="full_replay"))
    with pytest.raises(ValueError, match="clean supplementary"):
        run(Config(suite="minatar", data_dir=str(tmp_path), method="oracle", setting="noisy_expert", expert_ckpt=1,
                   supplementary_ckpts=(0,), noisy_ckpt=0))  # fmt: skip


def test_comparisons_say_whether_the_oracle_leads_and_which_methods_are_apart(tmp_path):
    from recipes.atari.benchmark import comparisons

    (tmp_path / "pong").mkdir()
    (tmp_path / "pong" / "scores.json").write_text(json.dumps({"random": {"mean": 1.0}, "ckpt2": {"mean": 9.0}}))
    base = {"game": "pong", "setting": "noisy_expert", "expert_ckpt": "2"}
    scores = {"bc": (2.0, 3.0, 2.5, 2.0), "nbcu": (6.0, 7.5, 6.5, 7.0), "oracle": (5.0, 6.0, 5.5, 6.5)}
    rows = [{**base, "method": m, "seed": s, "score": v} for m, vs in scores.items() for s, v in enumerate(vs)]
    text = comparisons(rows, str(tmp_path))
    assert "| noisy_expert | nbcu | 6.75 ± 0.65 | best | +1.00 ± 0.20 * |" in text
    assert "| noisy_expert | oracle | 5.75 ± 0.65 | -1.00 ± 0.20 * | |" in text
    assert "- the expert well above random: expert 9.00, random 1.00" in text
    assert ("- the oracle leads or ties: no (above it by more than 2 SE: noisy_expert: nbcu +1.00 ± 0.20 *; "
            "below it: noisy_expert: bc -3.38 ± 0.38 *)") in text
    assert "  - noisy_expert: nbcu over bc by 4.38 ± 0.24 (18.3 SE)" in text
    # The oracle ahead of every method, none of them apart from each other but for it: it leads.
    scores["nbcu"] = (4.0, 5.0, 4.5, 5.5)
    rows = [{**base, "method": m, "seed": s, "score": v} for m, vs in scores.items() for s, v in enumerate(vs)]
    assert "- the oracle leads or ties: yes (above it by more than 2 SE: none;" in comparisons(rows, str(tmp_path))
