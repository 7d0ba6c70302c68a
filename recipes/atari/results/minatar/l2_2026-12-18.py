"""Is it the weights or the L2 term? SpaceInvaders full replay: NBCU trained with the L2 term 1e-4 on the policy's
weights that every ``iswbc*`` method adds (the published code's), so with uniform weights it is what
``iswbc_xfit`` trains when its weights are flat (recipes/atari/README.md, the SpaceInvaders reading under
"The table"). Not part of the recipe; kept so the numbers can be rerun (the suite's defaults, seeds as given):

    python recipes/atari/results/minatar/l2_2026-12-18.py space_invaders 1,4,0
    python recipes/atari/results/minatar/l2_2026-12-18.py space_invaders 1 plain   # the control: the grid's NBCU

Output of those commands (their score lines; 2026-12-18 03:15–03:25 UTC, one thread beside two other jobs):
``l2_2026-12-18.txt``.
"""

import sys
import time

import torch

from recipes.atari import train
from recipes.atari.benchmark import MINATAR

torch.set_num_threads(1)
game, seeds = sys.argv[1], [int(s) for s in sys.argv[2].split(",")]
l2 = 0.0 if sys.argv[3:] == ["plain"] else train.Config.iswbc_l2


class L2Policy(train.AtariPolicy):
    def __init__(self, *args, **kwargs):
        kwargs["l2"] = l2
        super().__init__(*args, **kwargs)


train.AtariPolicy = L2Policy  # what run() builds
for seed in seeds:
    cfg = train.Config(game=game, suite="minatar", data_dir=f"data/minatar/{game}", setting="full_replay",
                       method="nbcu", seed=seed, expert_ckpt=9, supplementary_ckpts=tuple(range(9)), noisy_ckpt=8,
                       **MINATAR)  # fmt: skip
    t = time.time()
    row = train.run(cfg)
    print(f"{game} full_replay nbcu+l2={l2:g} seed {seed}: score {row['score']:.2f} "
          f"({row['train_s']:.0f} s of training, {time.time() - t:.0f} s in all)", flush=True)
