# ruff: noqa
"""The plain-PyTorch experiments behind ``refine="auto"`` (recipes/digits/README.md, "Forward-corrected
refinement", 2026-12-16, evening): the channel estimator of ``prototype_channel_2026-12-16.py`` with a
schedule of refinement rounds, each ``w`` (the weighted union, weights < 0.5 dropped, as before) or ``f``
(the whole union, supplementary labels scored through the previous round's channel: the
forward-corrected loss). Per round: the held-out log-likelihood of the union's labels under the channel
(the round criterion), the learner's accuracy on the round's weights (w >= 0.5 kept) and the fractions
of clean / corrupted supplementary samples kept. Not part of the recipe; kept so the numbers can be rerun:

    python recipes/digits/results/prototype_forward_2026-12-16.py symmetric:0.4,pairflip:0.6 0,1,2 w
    python recipes/digits/results/prototype_forward_2026-12-16.py symmetric:0.4,pairflip:0.6 0,1,2 f
    python recipes/digits/results/prototype_forward_2026-12-16.py symmetric:0.4,pairflip:0.6 0,1,2 fww
    python recipes/digits/results/prototype_forward_2026-12-16.py symmetric:0.4 0,1,2 www
    python recipes/digits/results/prototype_forward_2026-12-16.py pairflip:0.6 0,1,2 www diag
"""
import importlib.util, pathlib, sys, torch, numpy as np
_here = pathlib.Path(__file__).resolve()
_spec = importlib.util.spec_from_file_location("pc", _here.parent / "prototype_channel_2026-12-16.py")
pc = importlib.util.module_from_spec(_spec); _spec.loader.exec_module(pc)
from recipes.digits.run import make_data, Config
torch.set_num_threads(1)


def acc(net, tx, ty):
    with torch.no_grad(): return float((net(tx).argmax(1) == ty).float().mean())


def main(kind, rate, seed, schedule, diag=False):
    d = make_data(kind, rate, seed, Config())
    X = torch.cat([d["expert"]["obs"], d["supplementary"]["obs"]]); Y = torch.cat([d["expert"]["action"], d["supplementary"]["action"]])
    ne = len(d["expert"]["obs"]); n = len(X); is_e = torch.zeros(n, dtype=torch.bool); is_e[:ne] = True; sup = ~is_e
    corr = torch.cat([torch.zeros(ne, dtype=torch.bool), d["is_corrupted"]])
    fold = torch.randperm(n, generator=torch.Generator().manual_seed(seed + 1)) % 5
    tx, ty = d["test"]["obs"], d["test"]["action"]
    lpe = pc.fit(X, Y, fold, 5, is_e.float(), 500, seed)
    T = pc.em_T(lpe, Y, sup); w = pc.channel_w(lpe, Y, T, is_e)
    out = []
    for r, kind_r in enumerate(schedule):
        if kind_r == "f":
            lpe = pc.fit(X, Y, fold, 5, torch.ones(n), 1000, seed + 10 + r, T=T, is_e=is_e)
        else:
            ww = w.clamp(max=10); ww = torch.where(ww >= 0.5, ww, torch.zeros_like(ww)); ww[is_e] = 1
            lpe = pc.fit(X, Y, fold, 5, ww, 1000, seed + 10 + r)
        T = pc.em_T(lpe, Y, sup); w = pc.channel_w(lpe, Y, T, is_e)
        ll = float(torch.logsumexp(lpe + T.log()[:, Y].T, 1).mean())
        wc = w.clamp(max=10); keep = wc >= 0.5
        a = acc(pc.learner(X, Y, torch.where(keep, wc, 0 * wc), seed), tx, ty)
        out.append((ll, a, float(keep[sup & ~corr].float().mean()), float(keep[sup & corr].float().mean())))
    pick = int(np.argmax([o[0] for o in out]))
    line = (f"{kind}:{rate} s{seed} {schedule}: " + " | ".join(f"r{i+1}{schedule[i]} ll {o[0]:.4f} acc {o[1]:.4f} keep {o[2]:.3f}/{o[3]:.3f}"
                                                             for i, o in enumerate(out)) + f" || picked r{pick+1}: {out[pick][1]:.4f}")
    if diag:  # what the last round's mistakes cost: the oracle with its kept corrupted samples, without its dropped clean ones
        keep = (w.clamp(max=10) >= 0.5) | is_e
        line += (f" || oracle {acc(pc.learner(X, Y, (~corr).float(), seed), tx, ty):.4f}"
                 f" +kept corrupted {acc(pc.learner(X, Y, ((~corr) | (corr & keep)).float(), seed), tx, ty):.4f}"
                 f" -dropped clean {acc(pc.learner(X, Y, ((~corr) & keep).float(), seed), tx, ty):.4f}")
    print(line, flush=True)
    return out[pick][1], out[-1][1]


if __name__ == "__main__":
    schedule, diag = sys.argv[3], "diag" in sys.argv[4:]
    for spec in sys.argv[1].split(","):
        k, r = spec.split(":")
        res = np.array([main(k, float(r), int(s), schedule, diag) for s in sys.argv[2].split(",")]) * 100
        print(f"== {spec} {schedule} picked {res[:,0].mean():.1f} ± {res[:,0].std():.1f} last {res[:,1].mean():.1f} ± {res[:,1].std():.1f}", flush=True)
