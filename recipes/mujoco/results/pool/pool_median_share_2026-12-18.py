"""Does an episode's median weight stand for the episode? Weights only, seed 0, the default estimator
(recipes/mujoco/README.md, "Full replay at 5 seeds"): per data set, the correlation of the episodes'
mean and median weights and, over the upper half of the episodes by mean weight, the median of each
episode's median over its mean (what ``pool_stat=auto`` reads). Not part of the recipe; kept so the
numbers can be rerun (its output on the twelve data sets it ran on: ``pool_median_share_2026-12-18.txt``)::

    python recipes/mujoco/results/pool/pool_median_share_2026-12-18.py \
        mujoco:HalfCheetah-v5:full_replay,mujoco:HalfCheetah-v5:expert_random,mujoco:Walker2d-v5:noisy_expert:1
"""

import sys
import time

import numpy as np
import torch

import lightning_iswbc.estimators as E
from recipes.weights import fit, load

torch.set_num_threads(1)
rec = {}
orig = E.EpisodePooled._episode_medians
def spy(w, ep, n_ep):
    med = orig(w, ep, n_ep)
    rec["w"], rec["ep"], rec["med"] = w.detach().cpu(), ep.cpu(), med.detach().cpu()
    return med
E.EpisodePooled._episode_medians = staticmethod(spy)
for spec in sys.argv[1].split(","):
    t = time.time()
    ex, sp, bad, disc = load(spec, 0)
    cb, secs = fit(ex, sp, bad, disc, E.EPISODIC_DEFAULT, 0, 0)
    w, ep, med = rec["w"].double(), rec["ep"], rec["med"].double()
    n = int(ep.max()) + 1
    mean = torch.zeros(n, dtype=w.dtype).index_add_(0, ep, w) / torch.bincount(ep, minlength=n)
    m, d = mean.numpy(), med.numpy()
    pear = np.corrcoef(m, d)[0, 1]
    rm, rd = np.argsort(np.argsort(m)), np.argsort(np.argsort(d))
    spear = np.corrcoef(rm, rd)[0, 1]
    lm, ld = np.log(np.maximum(m, 1e-12)), np.log(np.maximum(d, 1e-12))
    plog = np.corrcoef(lm, ld)[0, 1]
    diag = cb.estimator.diagnostics  # the share and the choice as the default's `pool_stat=auto` computes them
    share, noise = diag["disc/pool_median_share"], diag.get("disc/mixture_noise_fraction", float("nan"))
    print(f"{spec}: episodes {n} pearson {pear:.3f} spearman {spear:.3f} log-pearson {plog:.3f} "
          f"median/mean in the upper half of episodes {share:.3f} (median used: {diag['disc/pool_median']:.0f}) "
          f"noise {noise:.2f} "
          f"({time.time() - t:.0f}s)", flush=True)
