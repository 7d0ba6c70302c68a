"""The shared recipe machinery: the command line from a dataclass, the grid runner, the results writer."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from recipes.common.cli import CLI, GridOptions
from recipes.common.grid import Cell, MixedGridError, run_grid
from recipes.common.results import Stat, count, mean_std, paired, paper_column, pivot, read_csv, summary, write_csv


@dataclass
class Toy:
    """A toy config.

    Attributes:
        steps: gradient steps.
        names: methods to run.
    """

    steps: int = 10
    names: tuple[str, ...] = ("a", "b")
    rate: float | None = None
    """A rate, or none."""
    seed: int = 0
    flag: bool = False


def _cli() -> CLI:
    cli = CLI("toy")
    cli.add(Toy, axes={"seed": "seeds"})
    cli.add(GridOptions)
    return cli


def test_flags_docs_lists_and_bools(capsys: pytest.CaptureFixture) -> None:
    args = _cli().parse(["--steps", "3", "--names", "x,y", "--seeds", "0,1,2", "--flag", "--no-progress", "--rate", "0.5"])
    toy, opts = args.make(Toy), args.make(GridOptions)
    assert (toy.steps, toy.names, toy.rate, toy.flag, toy.seed) == (3, ("x", "y"), 0.5, True, 0)
    assert args.axis("seeds") == [0, 1, 2] and opts.progress is False and opts.logger == "csv"
    assert _cli().parse(["--names", "[p, q]"]).make(Toy).names == ("p", "q")
    with pytest.raises(SystemExit):
        _cli().parse(["--help"])
    text = capsys.readouterr().out
    for doc in ("gradient steps.", "methods to run.", "A rate, or none.", "--no-progress", "--config"):
        assert doc in text, doc
    with pytest.raises(SystemExit):
        _cli().parse(["--seeds", "a,b"])
    assert "comma-separated list of int (ranges as 0-9)" in capsys.readouterr().err


def test_whole_number_lists_take_ranges(capsys: pytest.CaptureFixture) -> None:
    assert _cli().parse(["--seeds", "0-9"]).axis("seeds") == list(range(10))
    assert _cli().parse(["--seeds=0-2,5,7-8"]).axis("seeds") == [0, 1, 2, 5, 7, 8]
    with pytest.raises(SystemExit):
        _cli().parse(["--seeds", "3-1"])
    assert "ranges as 0-9" in capsys.readouterr().err
    assert _cli().parse(["--names", "a-b"]).make(Toy).names == ("a-b",)  # text stays text


def test_method_names_mean_one_thing_in_every_recipe() -> None:
    import torch

    from lightning_iswbc import DiscriminatorCallback, PaperDiscriminator, TensorDictDataset, UnionDataset
    from recipes.common.methods import make_weighting, training_set

    trusted = {"obs": torch.randn(8, 2), "action": torch.randint(0, 2, (8,))}
    supp = {"obs": torch.randn(20, 2), "action": torch.randint(0, 2, (20,))}
    bad = torch.arange(20) < 5
    sizes = {m: len(training_set(m, trusted, supp, is_corrupted=bad)) for m in ("bc", "nbcu", "iswbc", "oracle")}
    assert sizes == {"bc": 8, "nbcu": 28, "iswbc": 28, "oracle": 8 + 15}
    assert isinstance(training_set("bc", trusted, supp), TensorDictDataset)
    union = training_set("iswbc", trusted, supp, is_corrupted=bad)
    assert isinstance(union, UnionDataset)
    with pytest.raises(ValueError, match="no known corruption"):
        training_set("oracle", trusted, supp)
    with pytest.raises(ValueError, match="unknown method 'iswbc_xfit'"):
        training_set("iswbc_xfit", trusted, supp)
    assert all(make_weighting(m, trusted, union) is None for m in ("bc", "nbcu", "oracle"))
    default = make_weighting("iswbc", trusted, union, target_embedding="onehot")
    paper = make_weighting("iswbc_paper", trusted, union, target_embedding="onehot")
    assert isinstance(default, DiscriminatorCallback) and default.estimator.name == "auto"
    assert isinstance(paper.estimator, PaperDiscriminator) and paper.schedule == "joint"
    mine = make_weighting("iswbc_paper", trusted, union, seed=3,
                          iswbc_paper={"estimator": PaperDiscriminator(steps=5), "schedule": "pretrain"})
    assert (mine.schedule, mine.estimator.steps, mine.seed) == ("pretrain", 5, 3)


def test_config_round_trip(tmp_path: Path) -> None:
    cli = _cli()
    args = cli.parse(["--steps", "7", "--seeds", "3,4", "--logger", "none", "--out", str(tmp_path)])
    first = cli.save(tmp_path / "config.yaml", args, args.make(Toy))
    saved = yaml.safe_load(first.read_text())
    assert saved["steps"] == 7 and saved["seeds"] == [3, 4] and saved["names"] == ["a", "b"] and "config" not in saved
    again = cli.parse(["--config", str(first)])
    assert again.make(Toy) == args.make(Toy) and again.axis("seeds") == [3, 4]
    second = cli.save(tmp_path / "again.yaml", again, again.make(Toy))
    assert second.read_text() == first.read_text()
    assert cli.parse(["--config", str(first), "--steps", "9"]).make(Toy).steps == 9  # a flag after it wins


def test_presets_say_what_was_given() -> None:
    cli = CLI()
    cli.add(Toy, presets=True)
    args = cli.parse(["--steps", "4"])
    assert args.given(Toy) == {"steps": 4}


def _square(x: int) -> dict:
    return {"x": x, "y": x * x}


def test_grid_resumes_refuses_mixing_and_runs_in_processes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cells = [Cell(f"x{i}", f"x={i}", (i,), {"scale": 1}) for i in range(3)]
    rows, failed = run_grid(cells, _square, tmp_path, progress=False, line=lambda r: f"y {r['y']}")
    assert failed == 0 and [r["y"] for r in rows] == [0, 1, 4]
    assert "x=2: y 4" in capsys.readouterr().out
    assert json.loads((tmp_path / "runs" / "x1.json").read_text())["settings"] == {"scale": 1}
    rows, _ = run_grid(cells, _square, tmp_path, progress=False)
    assert "0 runs to do, 3 done already" in capsys.readouterr().out and len(rows) == 3
    with pytest.raises(MixedGridError, match=r"other settings \(scale=1\) than this grid's \(scale=2\)"):
        run_grid([Cell("x0", "x=0", (0,), {"scale": 2})], _square, tmp_path, progress=False)
    # A setting the finished runs predate is not compared, unless `legacy` says what they had.
    new_field = [Cell("x0", "x=0", (0,), {"scale": 1, "refine": "auto"})]
    assert len(run_grid(new_field, _square, tmp_path, progress=False)[0]) == 1
    with pytest.raises(MixedGridError, match=r"other settings \(refine='weighted'\) than this grid's \(refine='auto'\)"):
        run_grid(new_field, _square, tmp_path, progress=False, legacy={"refine": "weighted"})
    # The same inside nested settings (a recipe's `train` config that gains a field).
    nested = [Cell(f"n{i}", f"n={i}", (i,), {"train": {"lr": 0.1}}) for i in range(2)]
    run_grid(nested, _square, tmp_path, progress=False)
    grown = [Cell(f"n{i}", f"n={i}", (i,), {"train": {"lr": 0.1, "estimator": "auto"}}) for i in range(2)]
    assert "0 runs to do, 2 done already" in (run_grid(grown, _square, tmp_path, progress=False), capsys.readouterr().out)[1]
    with pytest.raises(MixedGridError, match=r"other settings \(train=\{'lr': 0.1\}\) than this grid's \(train=\{'lr': 0.2"):
        run_grid([Cell("n0", "n=0", (0,), {"train": {"lr": 0.2, "estimator": "auto"}})], _square, tmp_path, progress=False)
    # In processes the costliest cell starts first; the rows keep the grid's order.
    more = [*cells, Cell("x3", "x=3", (3,), {"scale": 1}), Cell("x4", "x=4", (4,), {"scale": 1}, cost=5.0)]
    capsys.readouterr()
    rows, failed = run_grid(more, _square, tmp_path, jobs=2, progress=False)
    assert failed == 0 and [r["y"] for r in rows] == [0, 1, 4, 9, 16]
    said = capsys.readouterr().out
    assert said.index("x=4: done") < said.index("x=3: done")
    rows, failed = run_grid([Cell("bad", "bad", ("s",), {})], _square, tmp_path, progress=False)
    assert failed == 1 and rows == [] and "bad: FAILED TypeError" in capsys.readouterr().out


def test_results_tables_and_csv(tmp_path: Path) -> None:
    rows = [{"m": "bc", "g": "A", "acc": 0.5, "curve": [1, 2]}, {"m": "bc", "g": "A", "acc": 0.7},
            {"m": "bc", "g": "B", "acc": ""}, {"m": "iswbc", "g": "A", "acc": 0.9}]  # fmt: skip
    assert mean_std([0.5, 0.7], scale=100) == "60.0 ± 10.0" and mean_std([0.5, 0.7], ddof=1, digits=2) == "0.60 ± 0.14"
    assert mean_std(["", "nan"]) == "–" and mean_std([1.0], count=True) == "1.0 ± 0.0 (n=1)"
    columns = [count(), Stat("acc (%)", "acc", scale=100), paper_column("paper", lambda m: m.upper())]
    md = summary(rows, by=("m",), columns=columns)
    assert md.splitlines()[0] == "| m | seeds | acc (%) | paper |" and "| bc | 3 | 60.0 ± 10.0 | BC |" in md
    wide = pivot(rows, by=("m",), across="g", stat=Stat("acc", "acc", mean=".2f"))
    assert "| m | A | B |" in wide and "| bc | 0.60 | – |" in wide and "| iswbc | 0.90 | – |" in wide
    path = write_csv(tmp_path / "results.csv", rows)
    back = read_csv(path)
    assert list(back[0]) == ["m", "g", "acc"] and back[1]["acc"] == "0.7"  # the curve stays in the per-run file


def test_paired_difference_uses_the_seeds_both_arms_ran() -> None:
    rows = [{"method": "a", "seed": s, "score": v} for s, v in ((0, 10.0), (1, 12.0), (2, 17.0), (3, 99.0))]
    rows += [{"method": "b", "seed": s, "score": v} for s, v in ((0, 9.0), (1, 10.0), (2, 14.0), (4, 0.0))]
    rows.append({"method": "b", "seed": 3, "score": ""})  # a failed run's blank cell is not a seed b ran
    p = paired(rows, "method", "a", "b", "score")
    assert p is not None and p.n == 3 and p.mean == pytest.approx(2.0)  # differences 1, 2, 3 on seeds 0-2
    assert p.se == pytest.approx(1 / 3**0.5) and p.z == pytest.approx(2 * 3**0.5)
    assert p.format(2) == "+2.00 ± 0.58 *" and p.format(1, apart=4.0) == "+2.0 ± 0.6"
    assert paired(rows, "method", "b", "a", "score").format(1) == "-2.0 ± 0.6 *"
    one = paired(rows[:1] + rows[4:5], "method", "a", "b", "score")
    assert one is not None and one.n == 1 and one.format(1) == "+1.0 (1 seed)"
    assert paired(rows, "method", "a", "c", "score") is None


GRID_SCRIPT = """
import os, sys, time
from recipes.common.grid import Cell, run_grid

def sleeper(i, folder):
    with open(os.path.join(folder, f"pid{i}"), "w") as f:
        f.write(str(os.getpid()))
    time.sleep(120)
    return {"i": i}

if __name__ == "__main__":
    run_grid([Cell(f"c{i}", f"c{i}", (i, sys.argv[1])) for i in range(2)], sleeper, sys.argv[1], jobs=2, progress=False)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in state  # a zombie has stopped; only its exit status is left


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_grid_stopped_with_sigterm_stops_its_workers(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "grid_script.py"
    script.write_text(GRID_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    pids = [tmp_path / "pid0", tmp_path / "pid1"]
    deadline = time.monotonic() + 120
    while not all(p.exists() and p.read_text() for p in pids):
        assert proc.poll() is None and time.monotonic() < deadline, "the workers did not start"
        time.sleep(0.2)
    workers = [int(p.read_text()) for p in pids]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) != 0
    deadline = time.monotonic() + 30
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers), "SIGTERM to the grid left its workers running"
    assert not list((tmp_path / "runs").glob("*.json"))
