"""Round-0 pooling of the factorised estimator, tried on the digits job (recipes/digits/README.md,
"Ten seeds"): not adopted. Not part of the recipe; kept so the numbers can be rerun:

    python recipes/digits/results/pooled_round0_2026-12-18.py pooled,base symmetric:0.4 0,1,2,3,4,5,6,7,8,9
    python recipes/digits/results/pooled_round0_2026-12-18.py pooled_all symmetric:0.4 0,1,2,3,4,5

``base``: the job's estimator. ``pooled``: round 0's heads never see a supplementary sample
(they fit the trusted ones), so each supplementary sample is read by the mean of all K heads'
probabilities instead of one head's (a trusted sample still by the one head that never saw it).
``pooled_all``: in every round, a sample that no head drew (weight 0) is read so. The weights
are fitted as the job fits them (``gap_2026-12-17.py``'s ``weights``), then the plain-PyTorch copy
of the job's learner trains on them; prints the test accuracy (%) and how many clean samples are
dropped and corrupted ones kept, per seed.
"""
import importlib.util
import sys
import time
from pathlib import Path

import torch

from lightning_iswbc import make_union
from lightning_iswbc.estimators import FactorisedClassifierRatio, _xy, fit_label_channel, through_channel
from recipes.digits.run import Config, make_data

spec = importlib.util.spec_from_file_location("gap", Path(__file__).with_name("gap_2026-12-17.py"))
assert spec is not None and spec.loader is not None
gap = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gap)

class Pooled(FactorisedClassifierRatio):
    """Round 0: a supplementary sample (never seen by any round-0 head) is read by all K heads' mean."""
    def _unseen(self, ens, is_e):
        return None if ens.tag != self._fits * 16 + 3 else ~is_e

    def _channel_ratio(self, ctx, ens, is_e):
        unseen = self._unseen(ens, is_e)
        if unseen is None or not bool(unseen.any()):
            return super()._channel_ratio(ctx, ens, is_e)
        c, folds = ctx.num_classes, ens.folds
        fold = ens.split.fold.to(ctx.device)
        def logits(b):
            x, y = _xy(ctx, b)
            out = ens.net(x.unsqueeze(0).expand(ens.net.members, *x.shape))
            f, ar = fold[b["index"].to(ctx.device)], torch.arange(len(x), device=ctx.device)
            pooled = torch.logsumexp(torch.log_softmax(out, -1), 0) - torch.log(torch.tensor(float(folds)))
            e = ~unseen.to(ctx.device)[b["index"].to(ctx.device)][:, None]
            oof = torch.where(e, out[f, ar], pooled)
            return torch.cat([oof, out[(f + 1) % folds, ar], y.reshape(-1, 1).float()], -1)
        flat = ctx.over_union(logits, ctx.inference_batch_size, 2 * c + 1)
        oof, inf, y = flat[:, :c], flat[:, c:2 * c], flat[:, -1].long()
        isd = is_e.to(flat.device)
        lp, lp_in = torch.log_softmax(oof, -1), torch.log_softmax(inf, -1)
        log_t = fit_label_channel(lp, y).log()
        self.channel_matrix = log_t.exp().cpu()
        self._label_counts = torch.bincount(y.cpu(), minlength=c)
        def ratio(lpx):
            noisy = through_channel(lpx, log_t, y)
            return lpx.gather(1, y[:, None]).squeeze(1) - noisy, noisy
        (logr, noisy), (in_logr, _) = ratio(lp), ratio(lp_in)
        trusted = float(-lp[isd].gather(1, y[isd, None]).mean())
        return logr, in_logr, float(-noisy.mean()), trusted, 1.0

class PooledAll(Pooled):
    """Every round: samples no member drew (weight 0) are read by all K members' mean."""
    def _fit_heads(self, ctx, ens, weights, steps, log_channel=None):
        ens._unseen = weights[0] <= 0
        return super()._fit_heads(ctx, ens, weights, steps, log_channel)
    def _unseen(self, ens, is_e):
        return ens._unseen

VARIANTS = {"pooled_all": PooledAll, "base": FactorisedClassifierRatio, "pooled": Pooled}

def run(variant, setting="symmetric:0.4", seeds=(0, 1, 2)):
    torch.set_num_threads(1)
    kind, rate = setting.split(":")
    cfg = Config()
    accs = []
    for seed in seeds:
        t0 = time.time()
        orig = gap.FactorisedClassifierRatio
        gap.FactorisedClassifierRatio = VARIANTS[variant]
        d = make_data(kind, float(rate), seed, cfg)
        ex, sp, bad = d["expert"], d["supplementary"], d["is_corrupted"]
        w = gap.weights(ex, make_union(ex, sp, is_corrupted=bad), cfg, seed)
        gap.FactorisedClassifierRatio = orig
        ne, n = len(ex["obs"]), len(w)
        x, y = torch.cat([ex["obs"], sp["obs"]]), torch.cat([ex["action"], sp["action"]])
        corr = torch.cat([torch.zeros(ne, dtype=torch.bool), bad])
        sup, clean, kept = torch.arange(n) >= ne, ~corr, w > 0
        net = gap._proto.learner(x, y, w.float(), seed)
        with torch.no_grad():
            a = 100 * float((net(d["test"]["obs"]).argmax(1) == d["test"]["action"]).float().mean())
        accs.append(a)
        print(f"{variant} {setting} s{seed}: acc {a:.2f} dropped clean {int((sup & clean & ~kept).sum())} "
              f"kept corr {int((corr & kept).sum())} ({time.time() - t0:.0f}s)", flush=True)
    print(f"{variant} {setting} mean {sum(accs)/len(accs):.2f}", flush=True)

if __name__ == "__main__":
    for v in sys.argv[1].split(","):
        run(v, sys.argv[2], tuple(int(t) for t in sys.argv[3].split(",")))
