"""Weights only, no policy: the library's default estimator for discrete actions on a MinAtar noisy-expert
union (recipes/atari/README.md, "Why the weights do not find the corrupted checkpoint"). Not part of the
recipe; kept so the numbers can be rerun:

    python recipes/atari/results/minatar/weights_2026-12-18.py space_invaders \\
        factorised,factorised@steps=4000@refine_steps=4000@rounds=1

Output of that command: ``weights_2026-12-18.txt``.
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
game = sys.argv[1]
cfg = Config(game=game, suite="minatar", data_dir=f"data/minatar/{game}", setting="noisy_expert", method="iswbc_xfit",
             first=None, expert_ckpt=9, supplementary_ckpts=tuple(range(9)), noisy_ckpt=8, seed=0)  # fmt: skip
t = time.time()
data = load_data(cfg)
data.num_actions = game_actions(cfg)
print(f"data {len(data.union)} in {time.time() - t:.0f}s", flush=True)
for est in sys.argv[2].split(","):
    cb = DiscriminatorCallback(data.expert, data.union, input_key="obs", target_key="action", target_embedding="onehot",
                               num_classes=data.num_actions, estimator=est, clip_max=cfg.clip_max, seed=0)  # fmt: skip
    tr = L.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                   enable_model_summary=False, enable_progress_bar=False, callbacks=[cb])  # fmt: skip
    t = time.time()
    tr.fit(NullLearner(), DataLoader(data.union, batch_size=32, collate_fn=batch_collate))  # type: ignore[arg-type]
    m = cb.weight_metrics()
    diag = getattr(cb.estimator, "diagnostics", {})
    print(f"{game} {est}: fit {time.time() - t:.0f}s " + " ".join(f"{k}={v:.3f}" for k, v in m.items()) + " | "
          + " ".join(f"{k}={v:.3f}" for k, v in diag.items()), flush=True)  # fmt: skip
