"""Weight quality on the digits job's data: every ratio estimator, no learner (seconds a run).

Run::

    python -m recipes.digits.weights --data symmetric:0.4,pairflip:0.6 --seeds 0,1,2
    python -m recipes.digits.weights --data pairflip:0.6 --estimators paper,crossfit,factorised@rounds=0

``--data`` takes the job's settings, ``KIND:RATE``; the columns are those of
:mod:`recipes.common.weights`.
"""

from __future__ import annotations

from typing import Any

import torch

from recipes.common import weights
from recipes.digits.run import Config, make_data


def load(spec: str, seed: int) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], torch.Tensor, bool]:
    """(trusted, supplementary, is_corrupted, discrete) of the setting ``KIND:RATE``, split by ``seed``."""
    kind, _, rate = spec.partition(":")
    try:
        noise = float(rate)
    except ValueError:
        raise ValueError(f"--data entries look like symmetric:0.4 or pairflip:0.6, got {spec!r}") from None
    d = make_data(kind, noise, seed, Config())
    return d["expert"], d["supplementary"], d["is_corrupted"], True  # type: ignore[return-value]


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    return weights.main(argv, load=load, description=__doc__, default_data="symmetric:0.4,pairflip:0.6",
                        data_help="KIND:RATE, KIND symmetric or pairflip", out="runs/weights_digits")  # fmt: skip


if __name__ == "__main__":
    main()
