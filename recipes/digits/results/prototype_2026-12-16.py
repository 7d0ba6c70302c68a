# ruff: noqa
"""The plain-PyTorch copy of the digits protocol used for the 2026-12-16 measurements in
recipes/digits/README.md ("What limits it"): the factorised estimator (5 folds, 500 + 3 x 1000
steps, select >= 0.5) re-implemented in a few lines, so that variants can be tried without the
callback. Not part of the recipe; kept so the numbers can be rerun:

    python recipes/digits/results/prototype_2026-12-16.py base '{}'
    python recipes/digits/results/prototype_2026-12-16.py decomp '{}' symmetric:0.4
    python recipes/digits/results/prototype_2026-12-16.py deltas '{}'
    python recipes/digits/results/prototype_2026-12-16.py E3 '{"E": 3}'
    python recipes/digits/results/prototype_2026-12-16.py rs300 '{"rsteps": 300}'
    python recipes/digits/results/prototype_2026-12-16.py veto01 '{"veto": 0.1}'
"""
import sys, time, torch, numpy as np
from torch import nn
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3]))
from recipes.digits.run import make_data, Config
from lightning_iswbc.estimators import EnsembleMLP
torch.set_num_threads(1)
F = nn.functional

def fit_heads(X, Y, fold, K, weights, steps, E, seed, bs=64, wd=0.0):
    G = len(weights); M = G * K * E
    torch.manual_seed(seed)
    net = EnsembleMLP(M, 64, (256, 256), 10)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=wd)
    # member m -> (g, k, e)
    g_of = torch.arange(M) // (K * E); k_of = (torch.arange(M) // E) % K
    probs = torch.stack([weights[g_of[m]] * (fold != k_of[m]).float() for m in range(M)])
    gen = torch.Generator().manual_seed(seed)
    for s in range(steps):
        idx = torch.multinomial(probs, bs, replacement=True, generator=gen)
        out = net(X[idx])
        loss = F.cross_entropy(out.reshape(-1, 10), Y[idx].reshape(-1)) * M
        opt.zero_grad(); loss.backward(); opt.step()
    with torch.no_grad():
        lp = torch.log_softmax(net(X.unsqueeze(0).expand(M, -1, -1)), -1)  # M,n,10
        lpy = lp.gather(-1, Y.view(1, -1, 1).expand(M, -1, 1)).squeeze(-1)  # M,n
    # out-of-fold, averaged over E members in prob space, per group
    n = len(X); res = []
    for g in range(G):
        rows = g * K * E + fold * E  # first member of the sample's fold
        p = torch.stack([lpy[rows + e, torch.arange(n)].exp() for e in range(E)]).mean(0)
        res.append(p.clamp_min(1e-12).log())
    return res

def weights_of(X, Y, is_e, K=5, E=1, rounds=3, seed=0, steps=500, rsteps=1000, sel=0.5, clip=10.0, wd=0.0, veto=0.0):
    n = len(X)
    fold = torch.randperm(n, generator=torch.Generator().manual_seed(seed + 1)) % K
    lpe, lpu = fit_heads(X, Y, fold, K, [is_e.float(), torch.ones(n)], steps, E, seed, wd=wd)
    best, bestloss = lpe - lpu, float(-lpe[is_e].mean()); logr = best; kept = 0; r0 = best.clone()
    for r in range(rounds):
        w = logr.exp().clamp(max=clip); w = torch.where(w >= sel, w, torch.zeros_like(w)); w[is_e] = 1
        (lpe,) = fit_heads(X, Y, fold, K, [w], rsteps, E, seed + 10 + r, wd=wd)
        logr = lpe - lpu; loss = float(-lpe[is_e].mean())
        if loss < bestloss: best, bestloss, kept = logr, loss, r + 1
    if veto > 0:
        best = torch.where(r0.exp() >= veto, best, torch.full_like(best, -30.0))
    return best, kept

def learner(X, Y, w, seed, steps=1500, bs=64):
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(64, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 10))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed); n = len(X)
    for s in range(steps):
        idx = torch.randint(n, (bs,), generator=gen)
        l = F.cross_entropy(net(X[idx]), Y[idx], reduction="none")
        ww = w[idx]; loss = (l * ww).sum() / ww.sum().clamp_min(1e-12)
        opt.zero_grad(); loss.backward(); opt.step()
    return net

def run(variant, kind, rate, seed, **kw):
    cfg = Config(); d = make_data(kind, rate, seed, cfg)
    X = torch.cat([d["expert"]["obs"], d["supplementary"]["obs"]]); Y = torch.cat([d["expert"]["action"], d["supplementary"]["action"]])
    ne = len(d["expert"]["obs"]); is_e = torch.zeros(len(X), dtype=torch.bool); is_e[:ne] = True
    corr = torch.cat([torch.zeros(ne, dtype=torch.bool), d["is_corrupted"]])
    t = time.time()
    if variant == "oracle":
        w = (~corr).float(); kept = -1
    else:
        logr, kept = weights_of(X, Y, is_e, seed=seed, **kw)
        w = logr.exp().clamp(max=10.0); w = torch.where(w >= 0.5, w, torch.zeros_like(w))
    ts = time.time() - t
    s = ~is_e
    net = learner(X, Y, w, seed)
    if variant.startswith("deltas"):
        tx, ty = d["test"]["obs"], d["test"]["action"]
        raw = logr.exp().clamp(max=10.0)
        res = []
        for dl in (0.5, 0.3, 0.2, 0.1, 0.05, 0.0):
            ww = torch.where(raw >= dl, raw, torch.zeros_like(raw))
            m = learner(X, Y, ww, seed)
            with torch.no_grad():
                a = float((m(tx).argmax(1) == ty).float().mean())
            kc = float((ww[s & ~corr] > 0).float().mean()); kx = float((ww[s & corr] > 0).float().mean())
            res.append(f"d{dl}: {a:.4f} ({kc:.2f}/{kx:.3f})")
        print("   deltas " + "  ".join(res), flush=True)
    if variant.startswith("shapes"):
        tx, ty = d["test"]["obs"], d["test"]["action"]
        res = []
        for dl, cl, ga in ((0.5, 10, 1), (0, 10, 1), (0, 1, 1), (0, 0.5, 1), (0, 10, 0.5), (0.05, 1, 1), (0, 2, 1)):
            raw = (ga * logr).exp().clamp(max=cl)
            ww = torch.where(logr.exp() >= dl, raw, torch.zeros_like(raw))
            m = learner(X, Y, ww, seed)
            with torch.no_grad():
                a = float((m(tx).argmax(1) == ty).float().mean())
            res.append(f"d{dl}c{cl}g{ga}: {a:.4f}")
        print("   shapes " + "  ".join(res), flush=True)
    if variant.startswith("decomp"):
        if True:
            tx, ty = d["test"]["obs"], d["test"]["action"]
            def acc_of(ww):
                m = learner(X, Y, ww, seed)
                with torch.no_grad():
                    return float((m(tx).argmax(1) == ty).float().mean())
            kept = w > 0
            orc = (~corr).float()
            a1 = acc_of(orc + (kept & corr).float())          # oracle + our surviving corrupted
            a2 = acc_of((~corr & (kept | is_e)).float())       # oracle minus the clean we drop
            a3 = acc_of(kept.float() | is_e.float() if False else (kept | is_e).float())  # our selection, unweighted
            print(f"   decomp: oracle {acc_of(orc):.4f} +survivors {a1:.4f} -dropped {a2:.4f} selection {a3:.4f}", flush=True)
    with torch.no_grad():
        acc = float((net(d["test"]["obs"]).argmax(1) == d["test"]["action"]).float().mean())
    s = ~is_e
    kc = float((w[s & ~corr] > 0).float().mean()); kx = float((w[s & corr] > 0).float().mean())
    mass = float(w[s & corr].sum() / w.sum())
    print(f"{variant} {kind}:{rate} s{seed} acc {acc:.4f} keep_clean {kc:.3f} keep_corr {kx:.3f} corr_mass {mass:.4f} round {kept} fit {ts:.0f}s", flush=True)
    return acc

if __name__ == "__main__":
    import json
    variant = sys.argv[1]; kw = json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
    seeds = [0, 1, 2]
    for kind, rate in [tuple((k, float(r))) for k, r in (s.split(":") for s in (sys.argv[3] if len(sys.argv) > 3 else "symmetric:0.4,pairflip:0.6").split(","))]:
        accs = [run(variant, kind, rate, s, **kw) for s in seeds]
        print(f"== {variant} {kind}:{rate} mean {100*np.mean(accs):.1f} ± {100*np.std(accs):.1f}", flush=True)
