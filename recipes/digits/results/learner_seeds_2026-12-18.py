"""How much of the digits job's spread over seeds is the learner's (recipes/digits/README.md, "Ten
seeds"): the default estimator's weights, fitted once per data seed as the job fits them, then the
plain-PyTorch copy of the job's learner trained three times on each set of weights (learner seeds
s, s + 100, s + 200), with the weights as they are, binarised (every kept sample at 1), square-rooted,
and the oracle's selection. Not part of the recipe; kept so the numbers can be rerun:

    python recipes/digits/results/learner_seeds_2026-12-18.py symmetric:0.4 0,1,2,3,4,5,6,7,8,9

Output of that command: ``learner_seeds_2026-12-18.txt``.
"""

import importlib.util
import statistics as st
import sys
from pathlib import Path

import torch

from lightning_iswbc import make_union
from recipes.digits.run import Config, make_data

R = Path(__file__).parent
spec = importlib.util.spec_from_file_location("gap", R / "gap_2026-12-17.py")
assert spec is not None and spec.loader is not None
gap = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gap)
torch.set_num_threads(1)
setting = sys.argv[1]
seeds = [int(s) for s in sys.argv[2].split(",")]
kind, rate = setting.split(":")
cfg = Config()
res = {}
for seed in seeds:
    d = make_data(kind, float(rate), seed, cfg)
    ex, sp, bad = d["expert"], d["supplementary"], d["is_corrupted"]
    w = gap.weights(ex, make_union(ex, sp, is_corrupted=bad), cfg, seed)
    ne = len(ex["obs"])
    x, y = torch.cat([ex["obs"], sp["obs"]]), torch.cat([ex["action"], sp["action"]])
    corr = torch.cat([torch.zeros(ne, dtype=torch.bool), bad])
    variants = {"weights": w, "binary": (w > 0).float(), "sqrt": w.sqrt(), "oracle": (~corr).float()}
    for name, ww in variants.items():
        accs = []
        for ls in (seed, seed + 100, seed + 200):
            net = gap._proto.learner(x, y, ww.float(), ls)
            with torch.no_grad():
                accs.append(100 * float((net(d["test"]["obs"]).argmax(1) == d["test"]["action"]).float().mean()))
        res.setdefault(name, []).append(accs)
        print(f"{setting} s{seed} {name}: {[round(a, 2) for a in accs]} mean {st.mean(accs):.2f} "
              f"sd {st.stdev(accs):.2f}", flush=True)
for name, rows in res.items():
    m, sds = [st.mean(r) for r in rows], [st.stdev(r) for r in rows]
    print(f"{setting} {name}: mean over seeds {st.mean(m):.2f} (first learner seed only "
          f"{st.mean(r[0] for r in rows):.2f}); mean within-seed learner sd {st.mean(sds):.2f}", flush=True)
