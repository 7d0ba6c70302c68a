"""Weight maths against NumPy references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lightning_iswbc import functional as F


def np_sigmoid(x: np.ndarray) -> np.ndarray:
    return 1 / (1 + np.exp(-x))


def test_density_ratio_is_c_over_one_minus_c() -> None:
    logits = np.linspace(-8, 8, 33)
    c = np_sigmoid(logits)
    got = F.density_ratio_from_logits(torch.tensor(logits)).numpy()
    np.testing.assert_allclose(got, c / (1 - c), rtol=1e-9)


def test_density_ratio_does_not_overflow_in_float32() -> None:
    w = F.density_ratio_from_logits(torch.tensor([200.0, -200.0], dtype=torch.float32))
    assert torch.isfinite(w).all() and w[1] >= 0 and w[0] > 1e30


def test_density_ratio_rejects_non_finite_logits() -> None:
    with pytest.raises(ValueError, match="NaN or inf"):
        F.density_ratio_from_logits(torch.tensor([0.0, float("nan")]))


def test_clip_weights_published_semantics() -> None:
    w = np.array([0.0, 0.1, 0.2, 0.3, 1.0, 7.0])
    ref = np.minimum(w, 5.0)
    ref[ref <= 0.2] = 0.0
    got = F.clip_weights(torch.tensor(w), clip_max=5.0, clip_min=0.2).numpy()
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize(
    ("clip_max", "clip_min", "match"),
    [(1.0, 2.0, "should be > `clip_min`"), (-1.0, None, "`clip_max` should be"), (None, -0.5, "`clip_min` should be")],
)
def test_clip_weights_rejects_bad_bounds(clip_max: float | None, clip_min: float | None, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        F.clip_weights(torch.ones(3), clip_max=clip_max, clip_min=clip_min)


def test_threshold_is_paper_indicator() -> None:
    w = np.array([0.0, 0.49, 0.5, 3.0])
    np.testing.assert_array_equal(F.threshold_weights(torch.tensor(w), 0.5).numpy(), w * (w >= 0.5))
    with pytest.raises(ValueError, match="`delta` should be"):
        F.threshold_weights(torch.tensor(w), -1.0)


def test_self_normalize_mean_one() -> None:
    w = torch.tensor([0.0, 2.0, 6.0, 4.0])
    np.testing.assert_allclose(F.self_normalize(w).mean().item(), 1.0)
    with pytest.raises(ValueError, match="every weight is zero"):
        F.self_normalize(torch.zeros(3))


def test_effective_sample_size_matches_kish() -> None:
    rng = np.random.default_rng(0)
    w = rng.exponential(size=100)
    np.testing.assert_allclose(F.effective_sample_size(torch.tensor(w)).item(), w.sum() ** 2 / (w**2).sum())
    assert F.effective_sample_size(torch.zeros(4)).item() == 0


def test_importance_weights_pipeline_matches_reference() -> None:
    logits = np.array([-3.0, -1.0, 0.0, 1.0, 3.0])
    w = np.exp(logits)
    w = np.minimum(w, 5.0)
    w[w <= 0.1] = 0
    w[w < 0.5] = 0
    w = w / w.mean()
    got = F.importance_weights(torch.tensor(logits), clip_max=5.0, clip_min=0.1, delta=0.5, normalize=True)
    np.testing.assert_allclose(got.numpy(), w, rtol=1e-9)


def test_importance_weights_all_zero_is_an_error_not_silence() -> None:
    with pytest.raises(ValueError, match="every importance weight is zero"):
        F.importance_weights(torch.tensor([-5.0, -6.0]), clip_min=0.5)
    out = F.importance_weights(torch.tensor([-5.0, -6.0]), clip_min=0.5, normalize=True, require_nonzero=False)
    assert torch.equal(out, torch.zeros(2))


@pytest.mark.parametrize("ties", [False, True])
def test_rank_auc_matches_mann_whitney(ties: bool) -> None:
    stats = pytest.importorskip("scipy.stats")
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(400, generator=g) < 0.15
    s = torch.randint(0, 5, (400,), generator=g).double() if ties else torch.randn(400, generator=g, dtype=torch.float64)
    s = s + 0.4 * pos
    auc, z = F.rank_auc(s, pos)
    ref = stats.mannwhitneyu(s[pos].numpy(), s[~pos].numpy(), method="asymptotic", use_continuity=False,
                             alternative="greater")  # fmt: skip
    assert float(auc) == pytest.approx(ref.statistic / (int(pos.sum()) * int((~pos).sum())), abs=1e-12)
    assert float(z) == pytest.approx(stats.norm.isf(ref.pvalue), rel=1e-6)
    flipped, zf = F.rank_auc(-s, pos)
    assert float(flipped) == pytest.approx(1 - float(auc)) and float(zf) == pytest.approx(-float(z))


def test_rank_auc_degenerate_inputs() -> None:
    assert [float(v) for v in F.rank_auc(torch.ones(5), torch.tensor([1, 0, 0, 1, 0]).bool())] == [0.5, 0.0]
    assert [float(v) for v in F.rank_auc(torch.arange(3.0), torch.zeros(3, dtype=torch.bool))] == [0.5, 0.0]
    with pytest.raises(ValueError, match="same length"):
        F.rank_auc(torch.arange(3.0), torch.zeros(2, dtype=torch.bool))
