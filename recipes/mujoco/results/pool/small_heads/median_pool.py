"""Episode pooling to the mean against the median, on the default's inner weights (no learner).

Output in ``median_pool.txt`` (2026-12-17, seed 0, the small heads). For each ``recipes.weights``
data set it fits the default once, keeps its inner (unpooled) weights, and prints, for mean
pooling, median pooling (``EpisodePooled(statistic="median")``, λ = 1) and the inner weights, the
mean weight on clean, corrupted and trusted samples (weights normalised to mean 1), the corrupted
over the clean mean and the lowest clean weight. Run from the project root::

    python recipes/mujoco/results/pool/small_heads/median_pool.py \\
        mujoco:Walker2d-v5:noisy_expert:1,mujoco:Walker2d-v5:expert_random
"""

import sys

import torch

import recipes.weights as weights_cmd
from lightning_iswbc.estimators import EPISODIC_DEFAULT, EpisodePooled, make_estimator


def main() -> None:
    torch.set_num_threads(1)
    for spec in sys.argv[1].split(","):
        expert, supp, bad, discrete = weights_cmd.load(spec, 0)
        est = make_estimator(EPISODIC_DEFAULT)
        assert isinstance(est, EpisodePooled)
        caught: dict[str, torch.Tensor] = {}
        inner_fit = est.inner.fit

        def grab(ctx, inner_fit=inner_fit, caught=caught, est=est):  # type: ignore[no-untyped-def]
            caught["log_w"], caught["episode"] = inner_fit(ctx), est.episodes(ctx)
            return caught["log_w"]

        est.inner.fit = grab  # type: ignore[method-assign]
        weights_cmd.make_estimator = lambda name, est=est: est  # type: ignore[assignment]
        cb, _ = weights_cmd.fit(expert, supp, bad, discrete, "the default", 0, 0)
        log_w, ep = caught["log_w"].double(), caught["episode"]
        w = (log_w - log_w.max()).exp()
        n = int(ep.max()) + 1
        mean = torch.zeros(n, dtype=w.dtype).index_add_(0, ep, w) / torch.bincount(ep, minlength=n)
        median = EpisodePooled._episode_medians(w, ep, n)
        is_e, bad_u = cb.union.is_expert, cb.union.is_corrupted
        assert bad_u is not None
        for name, pooled in (("mean", mean[ep]), ("median", median[ep]), ("inner", w)):
            p = pooled / pooled.mean()
            clean, corrupted = p[~is_e & ~bad_u].mean(), p[~is_e & bad_u].mean()
            print(f"{spec} {name}: clean {clean:.3f} corrupted {corrupted:.4f} ratio {corrupted / clean:.4f} "
                  f"trusted {p[is_e].mean():.3f} min-clean-episode {float(p[~is_e & ~bad_u].min()):.3f}", flush=True)


if __name__ == "__main__":
    main()
