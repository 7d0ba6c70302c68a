"""Weights only, no policy: do the default estimator's per-transition weights find the corrupted checkpoint once
they are pooled over episodes? SpaceInvaders noisy expert (checkpoint 8's actions made uniform), seed 0: the
AUC clean against corrupted of the weights themselves, of each episode's mean weight and of each episode's mean
log weight (the per-step log ratios summed: the evidence of a whole episode), per transition and per episode.
The corruption replaces whole episodes' actions, so an episode's evidence adds up where one step's cannot
(recipes/atari/README.md, "Why the weights do not find the corrupted checkpoint"). Not part of the recipe:

    python recipes/atari/results/minatar/episodes_2026-12-18.py space_invaders

Output of that command (2026-12-18 04:23–04:30 UTC, one thread beside two other jobs): ``episodes_2026-12-18.txt``;
its weight metrics equal the grid's ``iswbc_xfit`` run of seed 0.
"""

import sys
import time

import lightning as L
import torch
from torch.utils.data import DataLoader
from torchmetrics.functional.classification import binary_auroc

from lightning_iswbc import DiscriminatorCallback, batch_collate
from recipes.atari.train import Config, game_actions, load_data
from recipes.weights import NullLearner

torch.set_num_threads(1)
game = sys.argv[1]


def auc(clean: torch.Tensor, corrupted: torch.Tensor) -> float:
    """How well the values rank clean above corrupted (0.5: not at all)."""
    scores = torch.cat([clean, corrupted]).float()
    return float(binary_auroc(scores, torch.cat([torch.ones(len(clean)), torch.zeros(len(corrupted))]).long()))


cfg = Config(game=game, suite="minatar", data_dir=f"data/minatar/{game}", setting="noisy_expert", method="iswbc_xfit",
             first=None, expert_ckpt=9, supplementary_ckpts=tuple(range(9)), noisy_ckpt=8, seed=0)  # fmt: skip
L.seed_everything(0, verbose=False)
data = load_data(cfg)
data.num_actions = game_actions(cfg)
cb = DiscriminatorCallback(data.expert, data.union, input_key="obs", target_key="action", target_embedding="onehot",
                           num_classes=data.num_actions, estimator=cfg.estimator, clip_max=cfg.clip_max, seed=0)  # fmt: skip
tr = L.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
               enable_model_summary=False, enable_progress_bar=False, callbacks=[cb])  # fmt: skip
t = time.time()
tr.fit(NullLearner(), DataLoader(data.union, batch_size=32, collate_fn=batch_collate))  # type: ignore[arg-type]
print(f"{game} noisy_expert seed 0 {cfg.estimator}: fit {time.time() - t:.0f}s "
      + " ".join(f"{k}={v:.3f}" for k, v in cb.weight_metrics().items()), flush=True)  # fmt: skip
# The supplementary part of the union, its episodes (every slice starts one) and which are corrupted.
n_e = len(data.expert)
w = cb.weights.detach().double()[n_e:]
bad = data.union.is_corrupted.bool()[n_e:]
starts = torch.zeros(len(data.union.all), dtype=torch.bool)
starts[data.union.all.initial_indices()] = True
episode = torch.cumsum(starts.long(), 0)[n_e:] - 1
episode -= int(episode[0])
n_ep = int(episode.max()) + 1
length = torch.bincount(episode, minlength=n_ep).double()
ep_bad = torch.zeros(n_ep, dtype=torch.bool).index_put_((episode,), bad, accumulate=False)
mean_w = torch.zeros(n_ep, dtype=torch.double).index_add_(0, episode, w) / length
mean_log = torch.zeros(n_ep, dtype=torch.double).index_add_(0, episode, w.clamp(min=1e-6).log()) / length
print(f"supplementary transitions {len(w)}, episodes {n_ep} ({int(ep_bad.sum())} corrupted), "
      f"length median {length.median():.0f}", flush=True)
print(f"AUC clean vs corrupted, per transition: weight {auc(w[~bad], w[bad]):.3f}", flush=True)
print(f"  each transition given its episode's mean weight {auc(mean_w[episode][~bad], mean_w[episode][bad]):.3f}, "
      f"mean log weight {auc(mean_log[episode][~bad], mean_log[episode][bad]):.3f}", flush=True)
print(f"AUC per episode: mean weight {auc(mean_w[~ep_bad], mean_w[ep_bad]):.3f}, "
      f"mean log weight {auc(mean_log[~ep_bad], mean_log[ep_bad]):.3f}", flush=True)
for name, v in (("mean weight", mean_w), ("mean log weight", mean_log)):
    print(f"  episode {name}: clean mean {v[~ep_bad].mean():.4f} (std {v[~ep_bad].std():.4f}), "
          f"corrupted mean {v[ep_bad].mean():.4f} (std {v[ep_bad].std():.4f})", flush=True)
