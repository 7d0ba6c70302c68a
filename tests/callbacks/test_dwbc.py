"""DWBC: weight formulas by hand, and the callback's combined batch."""

from __future__ import annotations

import pytest
import torch
from helpers import TinyClassifier, label_noise_problem, quiet_trainer
from torch.utils.data import DataLoader

from lightning_iswbc import DWBC, DWBCCallback, RandomProjectionEmbedding, batch_collate, make_union, weighted_mean
from lightning_iswbc.functional import dwbc_discriminator_loss, dwbc_weights


def test_dwbc_weights_by_hand() -> None:
    # d_E = 0.2: 7.5 - 0.5 / 0.16 - 1 = 3.375; d_O = 0.8: 1/0.2 - 1 = 4; d_O = 0.3 < 0.5: 0.
    w_e, w_o = dwbc_weights(torch.tensor([0.2]), torch.tensor([0.8, 0.3]))
    torch.testing.assert_close(w_e, torch.tensor([3.375]))
    torch.testing.assert_close(w_o, torch.tensor([4.0, 0.0]))


def test_dwbc_discriminator_loss_by_hand() -> None:
    # -log 0.8 + log 0.2 - log(1 - 0.4) / 0.5
    expected = -torch.log(torch.tensor(0.8)) + torch.log(torch.tensor(0.2)) - torch.log(torch.tensor(0.6)) / 0.5
    torch.testing.assert_close(dwbc_discriminator_loss(torch.tensor([0.8]), torch.tensor([0.4])), expected)
    with pytest.raises(ValueError, match="`eta` should be in"):
        dwbc_discriminator_loss(torch.tensor([0.8]), torch.tensor([0.4]), eta=1.5)


def test_dwbc_callback_batch_reproduces_the_two_batch_loss() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    # Learning rates 0: recomputing the weights after the step must give what the batch got.
    cb = DWBCCallback(expert, union, DWBC(update_every=1, optimizer_kwargs={"lr": 0.0}), target_embedding="onehot")
    model = TinyClassifier(lr=0.0)
    loader = DataLoader(union, batch_size=32, shuffle=True, collate_fn=batch_collate)
    quiet_trainer(max_epochs=2, callbacks=[cb]).fit(model, loader)
    b = model.last_batch
    n = len(b["weight"]) // 2
    appended = b["index"] == -1
    assert appended.sum() == n and appended[n:].all()
    union_expert = b["is_expert"][:n]
    assert (b["weight"][:n][union_expert] == 0).all()  # D_O excludes the expert data
    # weighted_mean over the combined batch == mean_E(w_E l) + mean_O(w_O l) with DWBC's weights.
    assert cb.discriminator is not None
    with torch.no_grad():
        lp = model.log_prob(b)
        d = cb.discriminator(b["obs"], b["action"], lp)
        w_e, w_o = dwbc_weights(d[n:], d[:n])
    other = ~union_expert
    dwbc = (w_e * -lp[n:]).mean() + (w_o[other] * -lp[:n][other]).mean()
    torch.testing.assert_close(weighted_mean(-lp, b), dwbc, rtol=1e-4, atol=1e-4)


def test_dwbc_needs_log_prob() -> None:
    import lightning as L
    from torch import nn

    class NoLogProb(L.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.net = nn.Linear(4, 2)

        def training_step(self, batch: dict, i: int) -> torch.Tensor:
            return self.net(batch["obs"]).sum()

        def configure_optimizers(self) -> torch.optim.Optimizer:
            return torch.optim.SGD(self.parameters(), lr=0.1)

    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DWBCCallback(expert, union, target_embedding="onehot")
    with pytest.raises(TypeError, match=r"DWBCCallback needs the LightningModule to define `log_prob\(self, batch\)"):
        quiet_trainer(max_epochs=1, callbacks=[cb]).fit(NoLogProb(), DataLoader(union, batch_size=32, collate_fn=batch_collate))


def test_dwbc_random_projection_has_the_requested_dimension() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DWBCCallback(expert, union, target_embedding=RandomProjectionEmbedding(2, dim=16))
    quiet_trainer(max_epochs=1, limit_train_batches=1, callbacks=[cb]).fit(
        TinyClassifier(), DataLoader(union, batch_size=32, collate_fn=batch_collate)
    )
    assert cb.discriminator is not None
    assert cb.discriminator.target_embedding.out_dim == 16
    assert cb.discriminator.target_embedding.num_classes == 2


def test_dwbc_shared_backbone_reads_features_without_training_them() -> None:
    expert, supp, _ = label_noise_problem()
    union = make_union(expert, supp)
    cb = DWBCCallback(expert, union, DWBC(update_every=1), target_embedding="onehot", shared_backbone=True)
    model = TinyClassifier(lr=0.0)  # the learner does not move: only the discriminator could
    before = [p.detach().clone() for p in model.body.parameters()]
    quiet_trainer(max_epochs=1, callbacks=[cb]).fit(model, DataLoader(union, batch_size=32, collate_fn=batch_collate))
    assert cb.discriminator is not None
    assert cb.discriminator.sa[0].in_features == 16 + 2  # TinyClassifier's 16 features + one-hot label
    for a, b in zip(before, model.body.parameters()):
        assert torch.equal(a, b)
