"""Classifier on frozen features, and one run of BC / NBCU / DWBC / ISW-BC.

Classification is imitation with horizon 1: the input is a feature vector, the "action" a
label, the trusted (expert) data a domain or a clean subset, the supplementary data the rest.
The classifier reduces its per-sample cross-entropy with :func:`lightning_iswbc.weighted_mean`,
so it is BC on trusted data, NBCU on the union, ISW-BC with the
:class:`~lightning_iswbc.DiscriminatorCallback` (``iswbc``: the library's default estimator;
``iswbc_paper``: the paper's protocol, ``schedule="pretrain"``, fitted first, frozen, every union
weight computed once), and DWBC with ``DWBCCallback``; the names of :mod:`recipes.common.methods`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import lightning.pytorch as pl
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from lightning_iswbc import (
    DWBC,
    OneHotEmbedding,
    PaperDiscriminator,
    RandomProjectionEmbedding,
    WeightingCallback,
    batch_collate,
    make_estimator,
    weighted_mean,
)
from recipes.common.loggers import finish, make_logger
from recipes.common.methods import check_method, make_weighting, training_set

METHODS = ("bc", "nbcu", "dwbc", "iswbc_paper", "iswbc")
"""Methods of the tables, in the paper's row order (DemoDICE has no classification form)."""


@dataclass(frozen=True)
class TrainConfig:
    """Classifier and discriminator settings (defaults: the paper's Appendix H.1.3).

    Attributes:
        epochs: classifier epochs (paper: 100).
        batch_size: classifier and discriminator batch size (paper: 100).
        lr: SGD learning rate of both networks (paper: 0.01), momentum 0.9.
        momentum: SGD momentum.
        weight_decay: SGD weight decay (paper: 5e-4).
        hidden_sizes: classifier hidden layers (paper: two of 512).
        disc_epochs: ``iswbc_paper``: discriminator pre-training epochs over the union (paper: 100),
            then frozen.
        disc_hidden_sizes: ``iswbc_paper``: discriminator hidden layers (paper: 1024, 1024).
        embedding_dim: width of the frozen random projection of the label (paper: 512).
        clip_max: cap on the ISW-BC weights (the published code: 10).
        clip_min: weights ``<= clip_min`` become 0. The published code's clip line zeroed
            every weight below 0.9 by an operator-precedence slip; that is *not* the
            default here, set ``clip_min=0.9`` to study it.
        gradient_penalty: ``iswbc_paper``'s discriminator's gradient penalty, ``"interpolates"``,
            ``"points"`` or ``None`` (the paper's DomainNet protocol has none).
        gp_coef: its coefficient.
        standardize: z-score the features with the union's mean and std before both
            networks (helps the random-init stand-in backbone; harmless on ResNet features).
        dwbc_alpha: DWBC's alpha (Xu et al.: 7.5).
        dwbc_eta: DWBC's eta, the positive-unlabelled class prior (0.5).
        dwbc_update_every: DWBC discriminator update period in steps. Xu et al. update every
            100 steps over 5e5; a classifier here takes ~1e3 steps in all, so every step.
        disc_input: what the ``iswbc_paper`` discriminator reads: ``"features"`` (the frozen
            backbone features, the paper's protocol: fitted once, then frozen) or
            ``"classifier"`` (the classifier's own last hidden layer, gradient stopped, re-fitted
            every ``refresh_every`` epochs: the digits job's setting, for label noise, where
            the frozen features say little about whether a label fits its image).
        refresh_every: epochs between discriminator refits with ``disc_input="classifier"``.
        match_steps: train BC for as many SGD steps as NBCU / ISW-BC take (its epochs scaled
            by union batches / trusted batches). The paper counts epochs, so BC on a small
            trusted set takes several times fewer steps; this isolates that effect.
        estimator: ``iswbc`` only: the ratio estimator, as ``make_estimator`` reads it
            (``"auto"``: the callback's default, for labels the held-out selection among the
            label ratio, BC and the label ratio's mixture with NBCU; ``"crossfit"`` or
            ``"factorised@marginal_power=1"`` also weigh the inputs' distribution, for a trusted set
            whose images differ in style).
        accelerator: Lightning accelerator (``"auto"``: a GPU when there is one).
        progress: Lightning's progress bar.
    """

    epochs: int = 100
    batch_size: int = 100
    lr: float = 0.01
    momentum: float = 0.9
    weight_decay: float = 5e-4
    hidden_sizes: tuple[int, ...] = (512, 512)
    disc_epochs: int = 100
    disc_hidden_sizes: tuple[int, ...] = (1024, 1024)
    embedding_dim: int = 512
    clip_max: float | None = 10.0
    clip_min: float | None = None
    gradient_penalty: str | None = None
    gp_coef: float = 1.0
    standardize: bool = True
    dwbc_alpha: float = 7.5
    dwbc_eta: float = 0.5
    dwbc_update_every: int = 1
    disc_input: str = "features"
    refresh_every: int = 10
    match_steps: bool = False
    estimator: str = "auto"
    accelerator: str = "auto"
    progress: bool = False

    def __post_init__(self) -> None:
        if self.estimator == "paper":
            raise ValueError("`estimator='paper'` is the paper's discriminator: run `--methods iswbc_paper` for it; "
                             "`estimator` picks the cross-fitted estimator of `iswbc`")  # fmt: skip
        if self.estimator != "auto":
            make_estimator(self.estimator)  # a wrong name or option stops here, before any features are made


class FeatureClassifier(pl.LightningModule):
    """MLP on frozen features; per-sample cross-entropy reduced with the batch's ``weight``."""

    def __init__(self, in_dim: int, num_classes: int, cfg: TrainConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for h in cfg.hidden_sizes:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.net = nn.Sequential(*layers, nn.Linear(d, num_classes))
        self.cfg = cfg

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)

    def features(self, x: Tensor) -> Tensor:
        """The last hidden layer: what a shared-backbone discriminator reads."""
        return self.net[:-1](x)

    def log_prob(self, batch: dict[str, Tensor]) -> Tensor:
        """Per-sample ``log p(label | features)``: what DWBC's discriminator reads."""
        return -F.cross_entropy(self(batch["features"]), batch["label"], reduction="none")

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        loss = weighted_mean(-self.log_prob(batch), batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["label"]))
        return loss

    def configure_optimizers(self):  # noqa: ANN201 (Lightning's optimiser config)
        opt = torch.optim.SGD(self.parameters(), lr=self.cfg.lr, momentum=self.cfg.momentum,
                              weight_decay=self.cfg.weight_decay)
        # The published scripts anneal the learning rate with a cosine over the epochs.
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, self.cfg.epochs))
        return [opt], [sched]


@dataclass
class RunResult:
    """What one run returns.

    Attributes:
        accuracy: test accuracy in [0, 1].
        weights: ISW-BC / DWBC weight of every union sample (trusted first), or ``None``.
        metrics: weight and discriminator metrics (``weights/...``, ``disc/...``).
        seconds: wall time of the run.
        predictions: the trained classifier's label for every union sample (trusted first, the
            order of ``weights``) when there are weights, else ``None``: the suspects' picture.
    """

    accuracy: float
    weights: Tensor | None
    metrics: dict[str, float]
    seconds: float
    predictions: Tensor | None = None


def _sgd_kwargs(cfg: TrainConfig) -> dict[str, float]:
    return {"lr": cfg.lr, "momentum": cfg.momentum, "weight_decay": cfg.weight_decay}


def _weighting_callback(method: str, expert: dict[str, Tensor], union: Dataset, num_classes: int, cfg: TrainConfig,
                        seed: int) -> WeightingCallback | None:  # fmt: skip
    if method == "iswbc_paper" and cfg.disc_input not in ("features", "classifier"):
        raise ValueError(f"`disc_input` should be 'features' or 'classifier', got {cfg.disc_input!r}")
    shared = cfg.disc_input == "classifier"
    paper = PaperDiscriminator(steps=cfg.disc_epochs * math.ceil(len(union) / cfg.batch_size),  # type: ignore[arg-type]
                               batch_size=cfg.batch_size, hidden_sizes=cfg.disc_hidden_sizes,
                               gradient_penalty=cfg.gradient_penalty, gp_coef=cfg.gp_coef,  # type: ignore[arg-type]
                               optimizer_class=torch.optim.SGD, optimizer_kwargs=_sgd_kwargs(cfg))  # fmt: skip
    # The label as a frozen random projection of its one-hot code (the paper's 512-d), for the
    # paper's discriminator and DWBC's.
    projection = RandomProjectionEmbedding(num_classes, dim=cfg.embedding_dim, seed=seed)
    return make_weighting(
        method, expert, union, input_key="features", target_key="label", seed=seed,
        iswbc={"estimator": cfg.estimator, "target_embedding": OneHotEmbedding(num_classes),
               "postprocess": {"clip_max": cfg.clip_max}},
        iswbc_paper={"estimator": paper, "target_embedding": projection, "schedule": "refresh" if shared else "pretrain",
                     "shared_backbone": shared, "postprocess": {"clip_max": cfg.clip_max, "clip_min": cfg.clip_min},
                     **({"refresh_every_n_epochs": cfg.refresh_every} if shared else {})},
        dwbc={"rule": DWBC(alpha=cfg.dwbc_alpha, eta=cfg.dwbc_eta, update_every=cfg.dwbc_update_every),
              "target_embedding": projection},
    )  # fmt: skip


def run_method(method: str, expert: dict[str, Tensor], supplementary: dict[str, Tensor],
               test: dict[str, Tensor], num_classes: int, cfg: TrainConfig, seed: int,
               is_corrupted: Tensor | None = None, logger: str = "none", log_dir: str | Path = "",
               log_name: str = "vision", log_version: str = "") -> RunResult:
    """Train one classifier and return its test accuracy (and the weights, if any).

    Args:
        method: ``"bc"`` (trusted only), ``"nbcu"`` (union, weight 1), ``"iswbc_paper"`` (the paper's
            discriminator), ``"iswbc"`` (the callback's default, cross-fitted factorised estimator
            on the features, or ``cfg.estimator``), ``"dwbc"``.
        expert, supplementary, test: dicts with ``features [n, d]`` and ``label [n]``.
        num_classes: number of labels.
        cfg: settings.
        seed: seeds the classifier, the data order and the discriminator.
        is_corrupted: optional flags over the supplementary samples (weight diagnostics only).
        logger: ``csv``, ``tensorboard``, ``wandb`` or ``none``: the callback's metrics, ``train/loss``,
            ``test/accuracy`` and the weight histogram, under ``log_dir/log_name/log_version``.
    """
    check_method(method, METHODS)
    start = time.perf_counter()
    if cfg.standardize:  # union statistics: the test split is never looked at
        allx = torch.cat([expert["features"], supplementary["features"]])
        mu, sd = allx.mean(0), allx.std(0).clamp_min(1e-6)
        expert, supplementary, test = ({"features": (d["features"] - mu) / sd, "label": d["label"]}
                                       for d in (expert, supplementary, test))
    if cfg.match_steps and method == "bc":
        n_union = len(expert["label"]) + len(supplementary["label"])
        scale = math.ceil(n_union / cfg.batch_size) / math.ceil(len(expert["label"]) / cfg.batch_size)
        cfg = replace(cfg, epochs=max(1, round(cfg.epochs * scale)))
    pl.seed_everything(seed, verbose=False)
    data = training_set(method, expert, supplementary, is_corrupted=is_corrupted)
    cb = _weighting_callback(method, expert, data, num_classes, cfg, seed)
    callbacks = [cb] if cb is not None else []
    loader = DataLoader(data, batch_size=cfg.batch_size, shuffle=True, collate_fn=batch_collate,
                        generator=torch.Generator().manual_seed(seed))
    model = FeatureClassifier(expert["features"].shape[1], num_classes, cfg)
    log = make_logger(logger, log_dir, name=log_name, version=log_version or f"{method}_s{seed}")
    trainer = pl.Trainer(max_epochs=cfg.epochs, accelerator=cfg.accelerator, devices=1, logger=log,
                         enable_checkpointing=False, enable_model_summary=False,
                         enable_progress_bar=cfg.progress, callbacks=callbacks)
    trainer.fit(model, loader)
    model.eval()
    with torch.no_grad():
        pred = model.to("cpu")(test["features"]).argmax(1)
    acc = float((pred == test["label"]).float().mean())
    weights, metrics, union_pred = None, {}, None
    if callbacks:
        cb = callbacks[0]
        weights = cb.weights
        disc = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("disc/")}
        metrics = {**cb.weight_metrics(), **disc}
        with torch.no_grad():
            union_pred = model(torch.cat([expert["features"], supplementary["features"]])).argmax(1)
    finish(log, {"test/accuracy": acc}, step=trainer.global_step, weights=weights)
    return RunResult(acc, weights, metrics, time.perf_counter() - start, union_pred)
