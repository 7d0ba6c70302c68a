import sys, time, torch
torch.set_num_threads(1)
from recipes.weights import load, fit
M = "mixture@outlier=auto@pool_episodes=auto"
cands = {"default": M, "c1": M + "@hidden_sizes=64x64@refine_steps=500",
         "c2": M + "@hidden_sizes=64x64@steps=300@refine_steps=300@batch_size=128",
         "c3": M + "@hidden_sizes=64x64@steps=300@refine_steps=300@batch_size=128@rounds=2",
         "c4": M + "@hidden_sizes=64x64@steps=300@refine_steps=500@batch_size=128@rounds=2",
         "c5": M + "@hidden_sizes=64x64@steps=300@refine_steps=500@rounds=2",
         "c6": M + "@hidden_sizes=64x64@steps=300@refine_steps=300@rounds=2"}
only = sys.argv[2].split(",") if len(sys.argv) > 2 else list(cands)
for spec in sys.argv[1].split(","):
    e, s, bad, disc = load(spec, 0)
    ref = torch.load(f'/tmp/an/ref_{spec}.pt') if __import__('os').path.exists(f'/tmp/an/ref_{spec}.pt') else None
    for name in only:
        cb, sec = fit(e, s, bad, disc, cands[name], 0, 0)
        w = cb.weights.double(); c = cb.union.is_corrupted; sup = ~cb.union.is_expert
        d = cb.estimator.diagnostics
        lam = next((v for k, v in d.items() if "pool" in k and "strength" in k or k.endswith("lambda")), float("nan"))
        line = f"{spec} {name}: {sec:.1f}s mean clean {w[sup & ~c].mean():.3f} corr {w[sup & c].mean():.4f} trusted {w[cb.union.is_expert].mean():.3f}"
        if ref is None: ref = w; torch.save(w, f'/tmp/an/ref_{spec}.pt')
        else:
            line += f" corr_w {torch.corrcoef(torch.stack([ref, w]))[0,1]:.4f} mean|dw|/mean {(w-ref).abs().mean()/ref.mean():.4f}"
        print(line, {k: round(v, 4) for k, v in d.items() if "pool" in k or "round" in k or "temperature" in k}, flush=True)
