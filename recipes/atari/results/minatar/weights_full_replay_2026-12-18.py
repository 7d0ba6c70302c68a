"""Weights only, no policy: the library's default estimator for discrete actions (``iswbc_xfit``'s ``factorised``)
on a MinAtar full-replay union, its mean weight per source checkpoint (recipes/atari/README.md, the SpaceInvaders
reading). Not part of the recipe; kept so the numbers can be rerun:

    python recipes/atari/results/minatar/weights_full_replay_2026-12-18.py space_invaders 0,1
    python recipes/atari/results/minatar/weights_full_replay_2026-12-18.py asterix 0 factorised@marginal_power=1

(an optional third argument names another estimator, as ``--estimator`` does).

Output of the first command (2026-12-18 03:27–03:40 UTC, one thread beside two other jobs):
``weights_full_replay_2026-12-18.txt``; its weight metrics equal those of the grid's ``iswbc_xfit`` runs of the same
seeds. Output of the Asterix command with ``factorised@marginal_power=1`` then the default, seed 0
(2026-12-18 06:27–06:39 UTC, beside two grid processes), then with the state ratio pooled over episodes,
``...@pool_episodes=1@pool_stat=median`` and ``...@pool_episodes=1`` (06:57–07:07 UTC):
``weights_full_replay_asterix_2026-12-18.txt``.
"""

import sys
import time

import lightning as L
import torch
from torch.utils.data import DataLoader

from lightning_iswbc import DiscriminatorCallback, batch_collate
from recipes.atari.train import Config, game_actions, load_data
from recipes.weights import NullLearner

torch.set_num_threads(1)
game, seeds = sys.argv[1], [int(s) for s in sys.argv[2].split(",")]
estimator = sys.argv[3] if len(sys.argv) > 3 else Config.estimator
for seed in seeds:
    cfg = Config(game=game, suite="minatar", data_dir=f"data/minatar/{game}", setting="full_replay", method="iswbc_xfit",
                 first=None, expert_ckpt=9, supplementary_ckpts=tuple(range(9)), noisy_ckpt=8, seed=seed,
                 estimator=estimator)  # fmt: skip
    L.seed_everything(seed, verbose=False)
    data = load_data(cfg)
    data.num_actions = game_actions(cfg)
    cb = DiscriminatorCallback(data.expert, data.union, input_key="obs", target_key="action",
                               target_embedding="onehot", num_classes=data.num_actions, estimator=cfg.estimator,
                               clip_max=cfg.clip_max, seed=seed)  # fmt: skip
    tr = L.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                   enable_model_summary=False, enable_progress_bar=False, callbacks=[cb])  # fmt: skip
    t = time.time()
    tr.fit(NullLearner(), DataLoader(data.union, batch_size=32, collate_fn=batch_collate))  # type: ignore[arg-type]
    w = cb.weights.detach().double()
    diag = getattr(cb.estimator, "diagnostics", {})
    print(f"{game} full_replay seed {seed} {cfg.estimator}: fit {time.time() - t:.0f}s "
          + " ".join(f"{k}={v:.3f}" for k, v in cb.weight_metrics().items()) + " | "
          + " ".join(f"{k}={v:.3f}" for k, v in diag.items()), flush=True)  # fmt: skip
    # The union's buffers in order: the expert checkpoint first, then the supplementary ones.
    names = ["ckpt 9 (expert)", *(f"ckpt {k}" for k in cfg.supplementary_ckpts)]
    for name, (lo, hi) in zip(names, data.union.buffer_ranges):
        part = w[lo:hi]
        print(f"  {name}: mean {part.mean():.4f} std {part.std():.4f} "
              f"q10 {part.quantile(0.1):.3f} q90 {part.quantile(0.9):.3f}", flush=True)
