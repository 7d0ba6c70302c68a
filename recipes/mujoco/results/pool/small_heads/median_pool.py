import sys, torch
torch.set_num_threads(1)
from recipes.weights import load, fit
from lightning_iswbc.estimators import make_estimator, EPISODIC_DEFAULT
import recipes.weights as W
for spec in sys.argv[1].split(","):
    e, s, bad, disc = load(spec, 0)
    cap = {}
    est = make_estimator(EPISODIC_DEFAULT)
    orig = est.inner.fit
    def grab(ctx, orig=orig):
        lw = orig(ctx); cap["lw"] = lw; cap["ep"] = est.episodes(ctx); return lw
    est.inner.fit = grab
    W.make_estimator = lambda name: est
    cb, sec = fit(e, s, bad, disc, "x", 0, 0)
    lw, ep = cap["lw"].double(), cap["ep"]
    w = (lw - lw.max()).exp()
    n = int(ep.max()) + 1
    mean = torch.zeros(n, dtype=w.dtype).index_add_(0, ep, w) / torch.bincount(ep, minlength=n)
    med = torch.stack([w[ep == k].median() for k in range(n)])
    isE, c = cb.union.is_expert, cb.union.is_corrupted
    for name, pooled in (("mean", mean[ep]), ("median", med[ep]), ("inner", w)):
        p = pooled / pooled.mean()
        cl, co = p[~isE & ~c].mean(), p[~isE & c].mean()
        print(f"{spec} {name}: clean {cl:.3f} corrupted {co:.4f} ratio {co/cl:.4f} trusted {p[isE].mean():.3f} min-clean-episode {float(p[~isE & ~c].min()):.3f}", flush=True)
