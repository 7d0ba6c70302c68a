"""recipes/common/suspects.py: the weights table and the picture of the lowest-weight samples."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("matplotlib")
PIL = pytest.importorskip("PIL.Image")

from recipes.common.suspects import lowest_weight_supplementary, write_suspects, write_weights_csv  # noqa: E402


def test_lowest_weight_supplementary_skips_trusted_and_breaks_ties_by_disagreement() -> None:
    w = torch.tensor([0.0, 0.0, 0.5, 0.0, 0.0, 2.0])
    trusted = torch.tensor([True, False, False, False, False, False])
    given = torch.tensor([0, 1, 1, 1, 1, 1])
    pred = torch.tensor([0, 1, 1, 0, 1, 1])  # sample 3 disagrees with its label
    assert lowest_weight_supplementary(w, trusted, 3).tolist() == [1, 3, 4]
    assert lowest_weight_supplementary(w, trusted, 3, given, pred).tolist() == [3, 1, 4]
    assert lowest_weight_supplementary(w, trusted, 10).tolist() == [1, 3, 4, 2, 5]


def test_both_files_one_row_per_sample(tmp_path: Path) -> None:
    n, g = 50, torch.Generator().manual_seed(0)
    w, label = torch.rand(n, generator=g), torch.randint(3, (n,), generator=g)
    trusted, bad = torch.arange(n) < 5, (torch.arange(n) % 3 == 0) & (torch.arange(n) >= 5)
    rgb = np.zeros((n, 10, 10, 3), dtype=np.uint8)
    csv_path, png_path = write_suspects(tmp_path / "w.csv", tmp_path / "s.png", lambda i: rgb[i], weight=w,
                                        given_label=label, prediction=label, trusted=trusted, corrupted=bad,
                                        true_label=label, ids=[f"img{i}" for i in range(n)],
                                        class_names=["cat", "dog", "a_very_long_class_name"], count=20)  # fmt: skip
    rows = list(csv.DictReader(csv_path.open()))
    assert len(rows) == n and rows[7]["id"] == "img7" and float(rows[7]["weight"]) == pytest.approx(float(w[7]), 1e-5)
    assert list(rows[0]) == ["id", "weight", "given_label", "prediction", "trusted", "corrupted", "true_label"]
    assert sum(r["trusted"] == "1" for r in rows) == 5 and sum(r["corrupted"] == "1" for r in rows) == int(bad.sum())
    with PIL.open(png_path) as im:
        assert im.format == "PNG" and im.size[0] > im.size[1] > 300


def test_unknown_corruption_and_no_prediction(tmp_path: Path) -> None:
    w, label, trusted = torch.tensor([1.0, 0.2, 0.1]), torch.tensor([0, 1, 2]), torch.tensor([True, False, False])
    write_weights_csv(tmp_path / "w.csv", weight=w, given_label=label, prediction=None, trusted=trusted)
    rows = list(csv.DictReader((tmp_path / "w.csv").open()))
    assert list(rows[0]) == ["id", "weight", "given_label", "prediction", "trusted"] and rows[2]["prediction"] == ""
    assert [r["id"] for r in rows] == ["0", "1", "2"]
    grey = np.random.default_rng(0).random((3, 8, 8))
    write_suspects(tmp_path / "w.csv", tmp_path / "s.png", lambda i: grey[i], weight=w, given_label=label,
                   prediction=None, trusted=trusted)  # fmt: skip
    assert (tmp_path / "s.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="`prediction` should have one entry per sample"):
        write_weights_csv(tmp_path / "x.csv", weight=w, given_label=label, prediction=label[:2], trusted=trusted)
    with pytest.raises(ValueError, match="no supplementary samples"):
        write_suspects(tmp_path / "w.csv", tmp_path / "s.png", lambda i: grey[i], weight=w, given_label=label,
                       prediction=None, trusted=torch.ones(3, dtype=torch.bool))  # fmt: skip
