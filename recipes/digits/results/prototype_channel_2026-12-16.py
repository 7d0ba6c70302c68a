# ruff: noqa
"""The plain-PyTorch experiments behind the label-noise channel (recipes/digits/README.md, "How the
channel got here", 2026-12-16): the factorised estimator with p_U = p_E through an EM-fitted
channel T, 5 folds, 500 + 3 x 1000 steps. Not part of the recipe; kept so the numbers can be rerun:

    python recipes/digits/results/prototype_channel_2026-12-16.py weighted symmetric:0.4,pairflip:0.6
    python recipes/digits/results/prototype_channel_2026-12-16.py forward symmetric:0.4 0
    python recipes/digits/results/prototype_channel_2026-12-16.py rounds symmetric:0.4,pairflip:0.6

``weighted``: refinement on the weighted union, last round kept; ``forward``: p_E trained with the
channel's forward-corrected loss; ``rounds``: every round's weights, the two round criteria
(held-out trusted log-loss, held-out union log-likelihood under the channel) and the learner's
accuracy per round for w >= 0.5, P(clean) >= 0.5 (weighted and as a selection) and soft P(clean).
"""
import importlib.util, pathlib
_here = pathlib.Path(__file__).resolve()
_spec = importlib.util.spec_from_file_location("proto", _here.parent / "prototype_2026-12-16.py")
_proto = importlib.util.module_from_spec(_spec); _spec.loader.exec_module(_proto)
learner = _proto.learner
import sys, time, json, torch, numpy as np
from torch import nn
from recipes.digits.run import make_data, Config
from lightning_iswbc.estimators import EnsembleMLP
torch.set_num_threads(1); F = nn.functional
C = 10

def fit(X, Y, fold, K, w, steps, seed, T=None, is_e=None, bs=64):
    """K out-of-fold heads; if T is given, supplementary samples use the forward-corrected loss."""
    torch.manual_seed(seed); net = EnsembleMLP(K, 64, (256, 256), C)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    probs = torch.stack([w * (fold != k).float() for k in range(K)])
    gen = torch.Generator().manual_seed(seed)
    for s in range(steps):
        idx = torch.multinomial(probs, bs, replacement=True, generator=gen)
        lp = torch.log_softmax(net(X[idx]), -1)  # K,bs,C
        if T is not None:
            lpn = torch.logsumexp(lp.unsqueeze(-1) + T.log().view(1, 1, C, C), dim=2)  # K,bs,C noisy
            lp = torch.where(is_e[idx].unsqueeze(-1), lp, lpn)
        loss = F.nll_loss(lp.reshape(-1, C), Y[idx].reshape(-1)) * K
        opt.zero_grad(); loss.backward(); opt.step()
    with torch.no_grad():
        lp = torch.log_softmax(net(X.unsqueeze(0).expand(K, -1, -1)), -1)
    return lp[fold, torch.arange(len(X))]  # n,C out-of-fold

def em_T(lpe, Y, sup, iters=50):
    pe = lpe[sup].exp(); y = Y[sup]
    T = torch.full((C, C), 0.5 / (C - 1)); T.fill_diagonal_(0.5)
    for _ in range(iters):
        q = pe * T[:, y].T  # n,C  p(y_true|x) T[y_true, ytilde]
        q = q / q.sum(1, keepdim=True)
        N = torch.zeros(C, C).index_add_(1, y, q.T)  # N[ytrue, ytilde]
        T = (N + 1e-3) / (N + 1e-3).sum(1, keepdim=True)
    return T

def channel_w(lpe, Y, T, is_e):
    pe = lpe.exp(); n = len(Y)
    num = pe[torch.arange(n), Y]; den = (pe * T[:, Y].T).sum(1)
    w = num / den.clamp_min(1e-12); w[is_e] = 1.0
    return w

def run(kind, rate, seed, mode, rounds=3, steps=500, rsteps=1000, delta=0.0, clip=10.0):
    cfg = Config(); d = make_data(kind, rate, seed, cfg)
    X = torch.cat([d["expert"]["obs"], d["supplementary"]["obs"]]); Y = torch.cat([d["expert"]["action"], d["supplementary"]["action"]])
    ne = len(d["expert"]["obs"]); n = len(X); is_e = torch.zeros(n, dtype=torch.bool); is_e[:ne] = True; sup = ~is_e
    corr = torch.cat([torch.zeros(ne, dtype=torch.bool), d["is_corrupted"]])
    fold = torch.randperm(n, generator=torch.Generator().manual_seed(seed + 1)) % 5
    t = time.time(); log = []
    lpe = fit(X, Y, fold, 5, is_e.float(), steps, seed)
    T = em_T(lpe, Y, sup); w = channel_w(lpe, Y, T, is_e)
    for r in range(rounds):
        if mode == "forward":
            lpe = fit(X, Y, fold, 5, torch.ones(n), rsteps, seed + 10 + r, T=T, is_e=is_e)
        else:  # weighted refit, as today
            ww = w.clamp(max=clip); ww = torch.where(ww >= 0.5, ww, torch.zeros_like(ww)); ww[is_e] = 1
            lpe = fit(X, Y, fold, 5, ww, rsteps, seed + 10 + r)
        T = em_T(lpe, Y, sup); w = channel_w(lpe, Y, T, is_e)
        hl = float(-lpe[is_e, :].gather(1, Y[is_e].view(-1, 1)).mean())
        from sklearn.metrics import roc_auc_score
        auc = roc_auc_score((~corr[sup]).numpy(), w[sup].numpy())
        log.append(f"r{r+1} auc {auc:.3f} heldout {hl:.3f} Tdiag {float(T.diag().mean()):.2f}")
    ts = time.time() - t
    tx, ty = d["test"]["obs"], d["test"]["action"]
    out = []
    for dl in (0.5, 0.0):
        ww = w.clamp(max=clip); ww = torch.where(ww >= dl, ww, torch.zeros_like(ww))
        net = learner(X, Y, ww, seed)
        with torch.no_grad(): a = float((net(tx).argmax(1) == ty).float().mean())
        kc = float((ww[sup & ~corr] > 0.5).float().mean()); kx = float((ww[sup & corr] > 0.5).float().mean())
        out.append((dl, a, kc, kx))
    # the forward-corrected p_E itself, as a classifier (pick fold 0 head... use mean over heads on test)
    print(f"{mode} {kind}:{rate} s{seed} " + " | ".join(f"d{dl}: {a:.4f} keep {kc:.3f}/{kx:.3f}" for dl, a, kc, kx in out) + f" fit {ts:.0f}s; " + "; ".join(log), flush=True)
    return [o[1] for o in out]


def rounds_report(kind, rate, seed, rounds=3):
    d = make_data(kind, rate, seed, Config())
    X = torch.cat([d["expert"]["obs"], d["supplementary"]["obs"]]); Y = torch.cat([d["expert"]["action"], d["supplementary"]["action"]])
    ne = len(d["expert"]["obs"]); n = len(X); is_e = torch.zeros(n, dtype=torch.bool); is_e[:ne] = True; sup = ~is_e
    corr = torch.cat([torch.zeros(ne, dtype=torch.bool), d["is_corrupted"]])
    fold = torch.randperm(n, generator=torch.Generator().manual_seed(seed + 1)) % 5
    lpe = fit(X, Y, fold, 5, is_e.float(), 500, seed); tx, ty = d["test"]["obs"], d["test"]["action"]
    for r in range(rounds + 1):
        T = em_T(lpe, Y, sup); w = channel_w(lpe, Y, T, is_e)
        ll_u = float(torch.logsumexp(lpe[sup] + T.log()[:, Y[sup]].T, 1).mean())
        ll_e = float(lpe[is_e].gather(1, Y[is_e].view(-1, 1)).mean())
        acc_e = float((lpe[is_e].argmax(1) == Y[is_e]).float().mean()); acc_c = float((lpe[sup & ~corr].argmax(1) == Y[sup & ~corr]).float().mean())
        post = w * T.diag()[Y]
        accs = {}
        for name, ww in {"d0.5": torch.where(w >= 0.5, w.clamp(max=10), 0 * w), "post0.5": torch.where(post >= 0.5, w.clamp(max=10), 0 * w),
                         "post_sel": (post >= 0.5).float(), "post_soft": post}.items():
            net = learner(X, Y, ww, seed)
            with torch.no_grad(): accs[name] = round(float((net(tx).argmax(1) == ty).float().mean()), 4)
        print(f"{kind} s{seed} r{r}: union loglik {ll_u:.4f} trusted loglik {ll_e:.3f} acc p_E trusted {acc_e:.2f} clean {acc_c:.3f} learner {accs}", flush=True)
        if r == rounds: break
        ww = w.clamp(max=10); ww = torch.where(ww >= 0.5, ww, torch.zeros_like(ww)); ww[is_e] = 1
        lpe = fit(X, Y, fold, 5, ww, 1000, seed + 10 + r)

if __name__ == "__main__":
    mode = sys.argv[1]; seeds = [int(s) for s in sys.argv[3].split(",")] if len(sys.argv) > 3 else [0, 1, 2]
    for spec in sys.argv[2].split(","):
        k, r = spec.split(":")
        if mode == "rounds":
            for s in seeds: rounds_report(k, float(r), s)
            continue
        accs = np.array([run(k, float(r), s, mode) for s in seeds])
        print(f"== {mode} {spec} d0.5 {100*accs[:,0].mean():.1f} ± {100*accs[:,0].std():.1f}  d0 {100*accs[:,1].mean():.1f} ± {100*accs[:,1].std():.1f}", flush=True)
