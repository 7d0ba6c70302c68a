"""Weights of smaller, quicker mixture fits against the large one (no learner, no environment).

How the default's small heads were chosen (2026-12-17; output in ``run1.txt``–``run4.txt``). For
each ``recipes.weights`` data set it fits the candidates named in the second argument (all by
default), seed 0, and prints each one's seconds, mean weight on clean, corrupted and trusted
samples and, for every candidate after the first fitted on that data set, the correlation with the
first one's weights and their mean absolute change over the mean weight. The first fit's weights
are kept in the temporary folder, so a later call compares against it too. Run from the project
root::

    python recipes/mujoco/results/pool/small_heads/compare_fits.py \\
        mujoco:HalfCheetah-v5:expert_random default,c3,c4,c5,c6
"""

import sys
import tempfile
from pathlib import Path

import torch

from recipes.weights import fit, load

M = "mixture@outlier=auto@pool_episodes=auto"
CANDIDATES = {
    "default": M,  # the large fit (the default before the small heads)
    "c1": M + "@hidden_sizes=64x64@refine_steps=500",
    "c2": M + "@hidden_sizes=64x64@steps=300@refine_steps=300@batch_size=128",
    "c3": M + "@hidden_sizes=64x64@steps=300@refine_steps=300@batch_size=128@rounds=2",
    "c4": M + "@hidden_sizes=64x64@steps=300@refine_steps=500@batch_size=128@rounds=2",  # the default now
    "c5": M + "@hidden_sizes=64x64@steps=300@refine_steps=500@rounds=2",
    "c6": M + "@hidden_sizes=64x64@steps=300@refine_steps=300@rounds=2",
}


def main() -> None:
    torch.set_num_threads(1)
    only = sys.argv[2].split(",") if len(sys.argv) > 2 else list(CANDIDATES)
    for spec in sys.argv[1].split(","):
        expert, supp, bad, discrete = load(spec, 0)
        saved = Path(tempfile.gettempdir()) / f"compare_fits_ref_{spec.replace(':', '_')}.pt"
        ref = torch.load(saved) if saved.exists() else None
        for name in only:
            cb, seconds = fit(expert, supp, bad, discrete, CANDIDATES[name], 0, 0)
            assert cb.weights is not None and cb.union.is_corrupted is not None
            w, bad_u, supp_u = cb.weights.double(), cb.union.is_corrupted, ~cb.union.is_expert
            line = (f"{spec} {name}: {seconds:.1f}s mean clean {w[supp_u & ~bad_u].mean():.3f} "
                    f"corr {w[supp_u & bad_u].mean():.4f} trusted {w[cb.union.is_expert].mean():.3f}")
            if ref is None:
                ref = w
                torch.save(w, saved)
            else:
                line += (f" corr_w {torch.corrcoef(torch.stack([ref, w]))[0, 1]:.4f}"
                         f" mean|dw|/mean {(w - ref).abs().mean() / ref.mean():.4f}")
            diag = cb.estimator.diagnostics  # type: ignore[union-attr]
            shown = {k: round(v, 4) for k, v in diag.items() if "pool" in k or "round" in k or "temperature" in k}
            print(line, shown, flush=True)


if __name__ == "__main__":
    main()
