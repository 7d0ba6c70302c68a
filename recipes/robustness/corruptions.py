"""Corrupted digits: the classification cells of the robustness suite, each a pure function of its seed.

Every generator starts from the digits recipe's split (``recipes.digits.run.make_data``, draw for
draw, so ``symmetric`` and ``pairflip`` cells hold its data: 30% of
scikit-learn's 1797 digits held out as a clean test split, the first ``n_trusted`` of the rest
trusted, the others supplementary) and corrupts the supplementary part in one way:

- ``symmetric:RATE``: a fraction of the labels replaced by a uniformly drawn *other* class;
- ``pairflip:RATE``: class k -> k + 1 (mod 10);
- ``concentrated:RATE``: noise on two classes only (drawn from the seed): a fraction ``RATE`` of
  each one's labels is swapped to the other, so above 0.5 the union's majority label is wrong there;
- ``instance``: every label replaced by a weak classifier's prediction (logistic regression fitted
  on ``weak_n`` clean training rows), so the flips sit exactly where that classifier errs, on the
  images that look like another class (the noise rate is the weak classifier's error, 23-27% over seeds 0-4);
- ``ood:RATE``: a fraction of the supplementary rows replaced by rows that are not digits (half
  uniform noise images, half a digit's own pixels randomly permuted) with random labels;
- ``covariate``: labels clean, inputs shifted (below).

Covariate shift, with the true ratio known: the training split is a finite population with
uniform density ``p``. A score ``s(x)`` (the standardised first principal component of the
population's pixels) defines the trusted density ``d_E(x) = p(x) q(x) / E_p[q]`` with
``q = sigmoid(sharpness * s)``; trusted rows are drawn from ``d_E``, supplementary rows from the
wider mixture ``d_S = (1 - fresh) p + fresh d_E`` (``fresh``: fresh draws of the trusted
distribution), all with replacement, so each density is exact on the population. The union's
density is ``d_U = (n_E d_E + n_S d_S) / (n_E + n_S)``; ``true_ratio`` is ``d_E / d_U`` on every
union sample (trusted first). Nothing is flagged corrupted; the test split is reweighted to
``d_E`` (its ``weight`` field, ``q`` of each test row), so accuracy is measured where the trusted
data come from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from sklearn.datasets import load_digits
from sklearn.linear_model import LogisticRegression
from torch import Tensor

from recipes.digits.run import corrupt

KINDS = ("symmetric", "pairflip", "concentrated", "instance", "ood", "covariate")
#: The rate of each kind where a cell names none.
DEFAULT_RATES = {"symmetric": 0.4, "pairflip": 0.45, "concentrated": 0.6, "ood": 0.3}
TEST_FRACTION = 0.3  # the digits recipe's
N_ROWS = 1797


@dataclass(frozen=True)
class Corrupted:
    """One cell's data.

    Attributes:
        trusted: ``obs`` float32 ``[n, 64]`` (pixels / 16), ``action`` int64 ``[n]``, all clean.
        supplementary: the same keys; some labels (or rows) corrupted.
        is_corrupted: bool ``[n_supplementary]``: which supplementary rows are corrupted.
        test: clean held-out rows; covariate shift adds ``weight`` (float32, the test row's
            density under the trusted distribution up to a constant).
        clean_action: each supplementary row's true label (-1 for rows that are not digits).
        true_ratio: covariate shift only: ``d_E / d_U`` on every union sample, trusted first.
    """

    trusted: dict[str, Tensor]
    supplementary: dict[str, Tensor]
    is_corrupted: Tensor
    test: dict[str, Tensor]
    clean_action: Tensor
    true_ratio: Tensor | None = None

    @property
    def noise_rate(self) -> float:
        """The fraction of supplementary rows corrupted."""
        return float(self.is_corrupted.float().mean()) if len(self.is_corrupted) else 0.0


def parse(spec: str) -> tuple[str, float | None, int]:
    """``"symmetric:0.4@100"`` -> ``("symmetric", 0.4, 100)``; the rate may be left out
    (:data:`DEFAULT_RATES`), ``@N`` too (100 trusted rows).

    Raises:
        ValueError: an unknown kind, a rate outside [0, 1), or a trusted size that does not fit.
    """
    body, _, n = spec.partition("@")
    kind, _, rate = body.partition(":")
    if kind not in KINDS:
        raise ValueError(f"a digits cell's kind should be one of {', '.join(KINDS)}, got {kind!r} in {spec!r}")
    try:
        r = float(rate) if rate else DEFAULT_RATES.get(kind)
        size = int(n) if n else 100
    except ValueError:
        raise ValueError(f"a digits cell looks like symmetric:0.4@100 (kind:rate@trusted), got {spec!r}") from None
    if kind in ("instance", "covariate") and rate:
        raise ValueError(f"{kind!r} takes no rate (its noise is set by the data), got {spec!r}")
    if r is not None and not 0 <= r < 1:
        raise ValueError(f"a noise rate should be in [0, 1), got {r} in {spec!r}")
    n_train = N_ROWS - round(TEST_FRACTION * N_ROWS)
    if not 1 <= size < n_train:
        raise ValueError(f"digits has {n_train} training rows: the trusted size should be in [1, {n_train}), got {size}")
    return kind, r, size


def make(spec: str, seed: int, *, weak_n: int = 40, fresh: float = 0.2, sharpness: float = 2.0) -> Corrupted:
    """The data of one cell (see the module docstring), deterministic in ``(spec, seed)``.

    Args:
        spec: ``kind[:rate][@n_trusted]``, e.g. ``"pairflip:0.45@100"``, ``"instance@10"``.
        seed: the split's seed (the digits recipe's: same trusted and test rows for every kind
            but ``covariate``) and the corruption's.
        weak_n: ``instance``: clean training rows the weak classifier is fitted on.
        fresh: ``covariate``: the share of supplementary rows drawn from the trusted distribution.
        sharpness: ``covariate``: how far the trusted distribution leans to one end of ``s(x)``.

    Example:
        >>> d = make("pairflip:0.45@100", seed=0)
        >>> len(d.trusted["action"]), len(d.supplementary["action"]), round(d.noise_rate, 2)
        (100, 1158, 0.45)
    """
    kind, rate, n_trusted = parse(spec)
    x, y = _pixels_labels()
    test, train, rng = _split(seed)
    if kind == "covariate":
        return _covariate(x, y, test, train, n_trusted, rng, fresh, sharpness)
    trusted, supp = train[:n_trusted], train[n_trusted:]
    xs, ys = x[supp].copy(), y[supp].copy()
    noisy = ys.copy()
    clean = ys.copy()
    if kind in ("symmetric", "pairflip"):
        noisy, flags = corrupt(ys, kind, float(rate or 0.0), rng)  # the digits recipe's, draw for draw
    elif kind == "concentrated":
        pair = rng.choice(10, size=2, replace=False)
        flags = np.zeros(len(ys), dtype=bool)
        for a, b in (pair, pair[::-1]):
            rows = np.flatnonzero(ys == a)
            hit = rng.choice(rows, size=round(float(rate or 0.0) * len(rows)), replace=False)
            flags[hit], noisy[hit] = True, b
    elif kind == "instance":
        fit = rng.choice(len(train), size=weak_n, replace=False)
        weak = LogisticRegression(max_iter=2000).fit(x[train[fit]], y[train[fit]])
        noisy = weak.predict(xs).astype(np.int64)
        flags = noisy != ys
    else:  # ood
        flags = np.zeros(len(ys), dtype=bool)
        hit = rng.choice(len(ys), size=round(float(rate or 0.0) * len(ys)), replace=False)
        flags[hit] = True
        half = len(hit) // 2
        xs[hit[:half]] = rng.uniform(0, 1, size=(half, x.shape[1])).astype(np.float32)
        for i in hit[half:]:
            xs[i] = xs[i, rng.permutation(x.shape[1])]
        noisy[hit] = rng.integers(0, 10, size=len(hit))
        clean[hit] = -1
    t = torch.as_tensor
    return Corrupted(
        trusted={"obs": t(x[trusted]), "action": t(y[trusted])},
        supplementary={"obs": t(xs), "action": t(noisy)},
        is_corrupted=t(flags),
        test={"obs": t(x[test]), "action": t(y[test])},
        clean_action=t(clean),
    )


def _pixels_labels() -> tuple[np.ndarray, np.ndarray]:
    digits = load_digits()
    return (digits.data / 16.0).astype(np.float32), digits.target.astype(np.int64)


def _split(seed: int) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    """The digits recipe's split (test rows, training rows) and the generator after it."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(N_ROWS)
    n_test = round(TEST_FRACTION * N_ROWS)
    return perm[:n_test], perm[n_test:], rng


def shift_score(x: np.ndarray, population: np.ndarray) -> np.ndarray:
    """``s(x)``: the standardised projection on the population's first principal component
    (its sign fixed so that more ink scores higher)."""
    mean = population.mean(0)
    _, _, vt = np.linalg.svd(population - mean, full_matrices=False)
    v = vt[0] * np.sign(vt[0].sum() or 1.0)
    proj = (population - mean) @ v
    return ((x - mean) @ v - proj.mean()) / proj.std()


def _covariate(x: np.ndarray, y: np.ndarray, test: np.ndarray, train: np.ndarray, n_trusted: int,
               rng: np.random.Generator, fresh: float, sharpness: float) -> Corrupted:  # fmt: skip
    if not 0 <= fresh <= 1:
        raise ValueError(f"`fresh` should be in [0, 1], got {fresh}")
    pop = x[train]
    q = 1 / (1 + np.exp(-sharpness * shift_score(pop, pop)))
    d_e = q / q.sum()  # the trusted density on the population's rows
    p = np.full(len(train), 1 / len(train))
    d_s = (1 - fresh) * p + fresh * d_e
    n_s = len(train) - n_trusted
    trusted = rng.choice(len(train), size=n_trusted, p=d_e)
    supp = rng.choice(len(train), size=n_s, p=d_s / d_s.sum())
    d_u = (n_trusted * d_e + n_s * d_s) / (n_trusted + n_s)
    rows = np.concatenate([trusted, supp])
    q_test = 1 / (1 + np.exp(-sharpness * shift_score(x[test], pop)))
    t = torch.as_tensor
    return Corrupted(
        trusted={"obs": t(pop[trusted]), "action": t(y[train][trusted])},
        supplementary={"obs": t(pop[supp]), "action": t(y[train][supp])},
        is_corrupted=torch.zeros(n_s, dtype=torch.bool),
        test={"obs": t(x[test]), "action": t(y[test]), "weight": t(q_test.astype(np.float32))},
        clean_action=t(y[train][supp]),
        true_ratio=t((d_e / d_u)[rows].astype(np.float32)),
    )
