"""The examples a user copies from run as shipped."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def test_quickstart_runs_and_downweights_flipped_labels() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py")], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = proc.stdout.strip().splitlines()[-1]
    words = line.replace(",", "").replace(";", "").split()
    acc, clean, flipped = float(words[2]), float(words[7]), float(words[-1])
    assert acc > 0.8 and clean > flipped, line


def test_weights_only_example_needs_no_lightning_object() -> None:
    import ast

    path = ROOT / "examples" / "weights_only.py"
    tree = ast.parse(path.read_text())
    imported = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    imported += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert not [m for m in imported if m.startswith(("lightning", "pytorch_lightning")) and m != "lightning_iswbc"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(path)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    words = proc.stdout.strip().splitlines()[-1].replace(",", "").replace(";", "").split()
    clean, flipped = float(words[-4]), float(words[-1])
    assert clean > 2 * flipped, proc.stdout
