"""Weights without Lightning: ``fit_weights`` on plain tensors, for a table or a replay buffer.

100 trusted samples and 1000 supplementary ones of which half have flipped labels; one call fits
the label ratio (``"labels"``) and returns every sample's weight, with no Trainer and no module.
Run: ``python examples/weights_only.py``.
"""

import torch

from lightning_iswbc import fit_weights


def make_data(n: int, flip: float, g: torch.Generator) -> tuple[dict, torch.Tensor]:
    x = torch.randn(n, 2, generator=g)
    y = (x[:, 0] * x[:, 1] > 0).long()
    bad = torch.rand(n, generator=g) < flip
    return {"obs": x, "action": torch.where(bad, 1 - y, y)}, bad


if __name__ == "__main__":
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    (trusted, _), (noisy, flipped) = make_data(100, 0.0, g), make_data(1000, 0.5, g)

    # "labels": the label ratio; the default "auto" may keep BC or NBCU instead (on this data: BC)
    result = fit_weights(trusted, noisy, "labels", target_embedding="onehot", is_corrupted=flipped)  # arrays in, weights out
    w = result.supplementary  # one weight per supplementary sample, in its order

    keep = w > 0.5
    print(f"estimator {result.estimator.name}; kept {int(keep.sum())} of {len(w)} supplementary samples, "
          f"{int((keep & flipped).sum())} of them flipped; mean weight on clean {w[~flipped].mean():.2f}, "
          f"on flipped {w[flipped].mean():.2f}")
