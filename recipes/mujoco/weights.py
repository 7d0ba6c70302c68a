"""Weight quality on the MuJoCo recipe's data: every ratio estimator, no learner, no environment.

Run::

    python -m recipes.mujoco.weights --data Hopper-v5:noisy_expert --estimators paper,crossfit,conditional
    python -m recipes.mujoco.weights --data Hopper-v5:noisy_expert:1,Walker2d-v5:expert_random --seeds 0,1

``--data`` takes ``ENV:SETTING[:SUBSAMPLE]``, built from the committed experts (the ``mujoco``
extra); ``SUBSAMPLE`` keeps every n-th step of the trusted trajectory, the recipe's
``--subsample``: 20 unless given, 1 is the paper's protocol. The columns are those of
:mod:`recipes.common.weights`.
"""

from __future__ import annotations

from typing import Any

import torch

from recipes.common import weights
from recipes.mujoco.train import Config, load_data


def load(spec: str, seed: int) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], torch.Tensor, bool]:
    """(trusted, supplementary, is_corrupted, discrete) of ``ENV:SETTING[:SUBSAMPLE]`` for ``seed``."""
    env, _, setting = spec.partition(":")
    setting, _, every = setting.partition(":")
    if not (env and setting):
        raise ValueError(f"--data entries look like Hopper-v5:noisy_expert or Hopper-v5:noisy_expert:1, got {spec!r}")
    if every and not (every.isdigit() and int(every) > 0):
        raise ValueError(f"ENV:SETTING:SUBSAMPLE takes a positive whole SUBSAMPLE, got {every!r} in {spec!r}")
    data = load_data(Config(env=env, setting=setting, seed=seed, subsample=int(every or 20)))
    return data.expert, data.supplementary, data.is_corrupted, False


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    return weights.main(argv, load=load, description=__doc__, default_data="Hopper-v5:noisy_expert",
                        data_help="ENV:SETTING[:SUBSAMPLE]", out="runs/weights_mujoco")  # fmt: skip


if __name__ == "__main__":
    main()
