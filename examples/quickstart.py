"""Quickstart: add ISW-BC to an existing Lightning training run.

A classifier is trained on 100 trusted samples plus 1000 samples of which half have
flipped labels. Its ``training_step`` reduces the per-sample loss with ``weighted_mean``;
``DiscriminatorCallback`` supplies the weights. Run: ``python examples/quickstart.py``.
"""

import lightning as L
import torch
from torch import nn
from torch.utils.data import DataLoader

from lightning_iswbc import DiscriminatorCallback, batch_collate, make_union, weighted_mean


class Classifier(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2, 64), nn.ReLU(), nn.Linear(64, 2))

    def training_step(self, batch, batch_idx):
        loss = nn.functional.cross_entropy(self.net(batch["obs"]), batch["action"], reduction="none")
        return weighted_mean(loss, batch)  # the one line a module needs

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=1e-2)


def make_data(n: int, flip: float, g: torch.Generator) -> dict:
    x = torch.randn(n, 2, generator=g)
    y = (x[:, 0] * x[:, 1] > 0).long()
    bad = torch.rand(n, generator=g) < flip
    return {"obs": x, "action": torch.where(bad, 1 - y, y)}, bad


if __name__ == "__main__":
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    (trusted, _), (noisy, flipped), (test, _) = make_data(100, 0.0, g), make_data(1000, 0.5, g), make_data(2000, 0.0, g)

    # The five lines: the union, the callback, the Trainer, fit.
    union = make_union(trusted, noisy, is_corrupted=flipped)  # is_corrupted: diagnostics only
    # "labels": the label ratio; the default "auto" may keep BC or NBCU instead (on this data: BC)
    isw = DiscriminatorCallback(trusted, union, "labels", target_embedding="onehot")
    trainer = L.Trainer(max_epochs=30, callbacks=[isw], logger=False, enable_checkpointing=False)
    model = Classifier()
    trainer.fit(model, DataLoader(union, batch_size=128, shuffle=True, collate_fn=batch_collate))

    acc = (model.net(test["obs"]).argmax(1) == test["action"]).float().mean()
    m = isw.weight_metrics()
    print(f"test accuracy {acc:.3f}; mean weight on clean {m['weights/mean_clean']:.2f}, "
          f"on flipped {m['weights/mean_corrupted']:.2f}")
