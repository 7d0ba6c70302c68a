"""Property tests of the weight functions over random and extreme logits (Hypothesis)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lightning_iswbc.functional import (
    clip_weights,
    density_ratio_from_logits,
    effective_sample_size,
    importance_weights,
    self_normalize,
    threshold_weights,
)

# Any finite float32 logits, extremes included (±3.4e38), in arrays of 1 to 300.
LOGIT = st.floats(allow_nan=False, allow_infinity=False, width=32)
LOGITS = st.lists(LOGIT, min_size=1, max_size=300).map(lambda v: torch.tensor(v, dtype=torch.float32))
CLIP_MAX = st.one_of(st.none(), st.floats(min_value=1e-3, max_value=1e6))
CLIP_MIN = st.one_of(st.none(), st.floats(min_value=0.0, max_value=1e-4))
DELTA = st.floats(min_value=0.0, max_value=10.0)
FAST = settings(max_examples=150, deadline=None)


@FAST
@given(LOGITS)
def test_the_ratio_is_finite_non_negative_and_monotone(logits: torch.Tensor) -> None:
    w = density_ratio_from_logits(logits)
    assert torch.isfinite(w).all() and (w >= 0).all()
    order = torch.argsort(logits)
    assert (w[order].diff() >= 0).all()


@FAST
@given(LOGITS, CLIP_MAX, CLIP_MIN, DELTA, st.booleans())
def test_importance_weights_never_nan_or_inf_and_normalise_to_mean_one(
    logits: torch.Tensor, clip_max: float | None, clip_min: float | None, delta: float, normalize: bool
) -> None:
    try:
        w = importance_weights(logits, clip_max=clip_max, clip_min=clip_min, delta=delta, normalize=normalize)
    except ValueError as err:  # only when every weight is zero, and then it says so
        assert "every importance weight is zero" in str(err)
        return
    assert torch.isfinite(w).all() and (w >= 0).all() and (w > 0).any()
    if normalize:
        assert float(w.double().mean()) == pytest.approx(1.0, rel=1e-4)
    else:  # without normalisation the weights stay monotone in the logits
        order = torch.argsort(logits)
        monotone = w[order].diff() >= 0
        assert monotone.all()
        if clip_max is not None:
            assert float(w.max()) <= clip_max * (1 + 1e-6)


@FAST
@given(LOGITS)
def test_ess_lies_between_one_and_n(logits: torch.Tensor) -> None:
    w = importance_weights(logits, require_nonzero=False)
    ess = float(effective_sample_size(w))
    n = len(w)
    assert 1.0 - 1e-6 <= ess <= n * (1 + 1e-6)


@FAST
@given(st.lists(st.floats(min_value=0.0, allow_infinity=False, width=32), min_size=1, max_size=300))
def test_self_normalise_gives_mean_one_whenever_a_weight_is_positive(values: list[float]) -> None:
    w = torch.tensor(values, dtype=torch.float32)
    if not (w > 0).any():
        with pytest.raises(ValueError, match="every weight is zero"):
            self_normalize(w)
        return
    out = self_normalize(w)
    assert torch.isfinite(out).all()
    assert float(out.double().mean()) == pytest.approx(1.0, rel=1e-4)


@FAST
@given(LOGITS, CLIP_MAX, CLIP_MIN, DELTA)
def test_clipping_and_thresholding_only_lower_weights(
    logits: torch.Tensor, clip_max: float | None, clip_min: float | None, delta: float
) -> None:
    w = density_ratio_from_logits(logits)
    c = threshold_weights(clip_weights(w, clip_max=clip_max, clip_min=clip_min), delta)
    assert (c <= w).all() and (c >= 0).all()
    assert ((c == 0) | (c >= delta)).all()
