"""Noisy-label digits: a little trusted data, a lot of corrupted labels, four learners.

The embedded default job of lightning-iswbc. scikit-learn ships the 8x8 digits (1797
images), so it runs anywhere with no download:

- trusted ("expert") set: ``n_trusted`` clean training samples;
- supplementary set: the rest of the training split with a fraction ``noise`` of labels
  corrupted, symmetric (uniform over the other classes) or pair-flip (class k -> k+1);
- learners, one MLP recipe for all, by the methods of :mod:`recipes.common.methods`: BC
  (trusted only), NBCU (union, weight 1), ISW-BC (``iswbc``: union, ``DiscriminatorCallback``
  weights from the default cross-fitted factorised estimator), ISW-BC with the paper's in-sample
  discriminator (``iswbc_paper``), oracle (trusted + the clean supplementary samples only: the
  ceiling of any data selection; it uses the corruption flags, which no other learner sees);
- metric: accuracy on a clean held-out test split; for ISW-BC also the effective sample
  size and the mean weight on clean vs corrupted supplementary samples.

Run: ``python -m recipes.digits`` (one seed of both settings, about 4.5 minutes; ``--seeds 0-9``
for the README's 10-seed table; ``--help`` for the options).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import lightning as L
import numpy as np
import torch
from sklearn.datasets import load_digits
from torch import nn
from torch.utils.data import DataLoader

from lightning_iswbc import (
    ImportanceWeightedSampler,
    OneHotEmbedding,
    PaperDiscriminator,
    UnionDataset,
    batch_collate,
    weighted_mean,
)
from lightning_iswbc.estimators import FactorisedClassifierRatio
from recipes.common.cli import CLI, GridOptions
from recipes.common.grid import Cell, run_grid
from recipes.common.loggers import describe, finish, make_logger
from recipes.common.methods import check_method, make_weighting, training_set
from recipes.common.progress import quiet_lightning
from recipes.common.results import Stat, summary, write_csv, write_markdown
from recipes.common.suspects import write_suspects

METHODS = ("bc", "nbcu", "iswbc", "iswbc_paper", "oracle")


@dataclass
class Config:
    """Every knob of the job; the defaults are the table in recipes/digits/README.md."""

    settings: list[str] = field(default_factory=lambda: ["symmetric:0.4", "pairflip:0.6"])
    """Noise settings as ``kind:rate``; kind is ``symmetric`` or ``pairflip``."""
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    """Learners, a subset of bc, nbcu, iswbc, iswbc_paper, oracle."""
    seeds: list[int] = field(default_factory=lambda: [0])
    """One run per (setting, method, seed); ``0-9`` is a range. One seed (a few minutes) shows every
    method's ranking; the README's table takes ten (100 runs, about 45 minutes of run time, half with
    ``--jobs 2``): with three, its means moved by more than the differences they are read for."""
    n_trusted: int = 100
    """Clean trusted samples (the rest of the training split is supplementary)."""
    test_fraction: float = 0.3
    """Clean held-out test split."""
    steps: int = 1500
    """Classifier gradient steps, the same for every method."""
    batch_size: int = 64
    lr: float = 1e-3
    """Adam learning rate of the classifier."""
    hidden: int = 256
    """Classifier hidden width (two layers)."""
    estimator_steps: int = 500
    """ISW-BC (default estimator): steps of the cross-fitted p_E/p_U heads before refinement."""
    refine_steps: int = 1000
    """ISW-BC: steps of each refinement round of p_E."""
    rounds: int = 3
    """ISW-BC: at most this many refinement rounds (the one kept: the union's labels most likely held out)."""
    refine: str = "auto"
    """ISW-BC: how a round refits p_E: ``auto`` (round 1 tries both, the held-out union log-loss
    picks), ``weighted`` (the weighted union, low weights dropped) or ``forward`` (the whole union,
    its labels read through the noise channel)."""
    repeats: int = 3
    """ISW-BC: fold splits of the factorised estimator, their log-ratios averaged (repeated
    cross-fitting; each costs one fit; 1: a single split)."""
    delta: float = 0.5
    """ISW-BC (default estimator): weights below this are dropped (the paper's δ)."""
    disc_steps: int = 300
    """``iswbc_paper``: discriminator steps before the classifier trains and per refresh."""
    disc_lr: float = 1e-3
    """``iswbc_paper``: discriminator learning rate, hidden width and weight decay."""
    disc_hidden: int = 256
    disc_weight_decay: float = 1e-4
    clip_max: float = 10.0
    """Cap on the importance weights (variance control)."""
    disc_input: str = "classifier"
    """``iswbc_paper`` only. ``pixels``: the discriminator sees [image, one-hot label] and is fitted once
    (``pretrain``). ``classifier``: it sees the classifier's own penultimate features
    (shared backbone, gradient stopped) and is re-fitted every ``refresh_every`` epochs."""
    refresh_every: int = 10
    """``iswbc_paper`` with ``disc_input="classifier"``: epochs between discriminator refits."""
    resample: bool = False
    """``iswbc``/``iswbc_paper``: apply the weights by drawing each batch ∝ weight
    (``ImportanceWeightedSampler``, one union's worth of draws per epoch) instead of weighting the
    loss, so a batch holds as many kept samples as the oracle's. The other methods have no weights
    and ignore it."""


# ---------------------------------------------------------------------------- data
def corrupt(labels: np.ndarray, kind: str, rate: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Corrupt exactly ``round(rate * n)`` labels; returns (noisy labels, corrupted flags)."""
    if kind not in ("symmetric", "pairflip"):
        raise ValueError(f"noise kind should be 'symmetric' or 'pairflip', got {kind!r}")
    if not 0 <= rate < 1:
        raise ValueError(f"noise rate should be in [0, 1), got {rate}")
    n = len(labels)
    flags = np.zeros(n, dtype=bool)
    flags[rng.choice(n, size=round(rate * n), replace=False)] = True
    noisy = labels.copy()
    if kind == "pairflip":
        noisy[flags] = (labels[flags] + 1) % 10
    else:  # a uniformly drawn *other* class
        noisy[flags] = (labels[flags] + rng.integers(1, 10, size=flags.sum())) % 10
    return noisy, flags


def make_data(kind: str, rate: float, seed: int, cfg: Config) -> dict[str, dict[str, torch.Tensor] | torch.Tensor]:
    digits = load_digits()
    x = (digits.data / 16.0).astype(np.float32)
    y = digits.target.astype(np.int64)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(x))
    n_test = round(cfg.test_fraction * len(x))
    test, train = perm[:n_test], perm[n_test:]
    trusted, supp = train[: cfg.n_trusted], train[cfg.n_trusted :]
    noisy, flags = corrupt(y[supp], kind, rate, rng)
    t = torch.as_tensor
    return {
        "expert": {"obs": t(x[trusted]), "action": t(y[trusted])},
        "supplementary": {"obs": t(x[supp]), "action": t(noisy)},
        "is_corrupted": t(flags),
        "test": {"obs": t(x[test]), "action": t(y[test])},
    }


# ---------------------------------------------------------------------------- learner
class Classifier(L.LightningModule):
    """MLP on the 64 pixels; weighted cross-entropy, so it is BC, NBCU or ISW-BC by its data."""

    def __init__(self, hidden: int, lr: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(64, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 10))
        self.lr = lr

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.net[:4](x)

    def log_prob(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Per-row ``log p(label | pixels)`` (DWBC's discriminator reads it)."""
        return -nn.functional.cross_entropy(self.net(batch["obs"]), batch["action"], reduction="none")

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        per_sample = -self.log_prob(batch)
        loss = weighted_mean(per_sample, batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(per_sample))
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.parameters(), lr=self.lr)

    @torch.no_grad()
    def accuracy(self, data: dict[str, torch.Tensor]) -> float:
        return float((self.net(data["obs"]).argmax(1) == data["action"]).float().mean())


def run_one(method: str, kind: str, rate: float, seed: int, cfg: Config, out: str = "runs/digits", logger: str = "none",
            verbose: bool = False, suspects: bool = False) -> dict[str, object]:  # fmt: skip
    """One (method, setting, seed): its row; with ``suspects`` (ISW-BC) also ``weights_<setting>.csv``
    and ``suspects_<setting>.png`` in ``out``."""
    check_method(method, METHODS)
    # MLP-sized work: one thread is fastest on a small machine. Set in each run, since a --jobs worker
    # is a fresh process and the thread count changes the numbers.
    torch.set_num_threads(1)
    if cfg.disc_input not in ("pixels", "classifier"):
        raise ValueError(f"`disc_input` should be 'pixels' or 'classifier', got {cfg.disc_input!r}")
    data = make_data(kind, rate, seed, cfg)
    expert, supp, flags = data["expert"], data["supplementary"], data["is_corrupted"]
    assert isinstance(expert, dict) and isinstance(supp, dict) and isinstance(flags, torch.Tensor)
    train = training_set(method, expert, supp, is_corrupted=flags)
    sampler = None
    if cfg.resample and method.startswith("iswbc"):
        sampler = ImportanceWeightedSampler(torch.ones(len(train)), num_samples=len(train), seed=seed)
    # The library's default for labels, with this job's rounds; the paper's discriminator on pixels
    # (fitted once) or on the classifier's features (refitted every `refresh_every` epochs).
    est = FactorisedClassifierRatio(steps=cfg.estimator_steps, refine_steps=cfg.refine_steps, rounds=cfg.rounds,
                                    refine=cfg.refine, repeats=cfg.repeats)  # fmt: skip
    paper = PaperDiscriminator(steps=cfg.disc_steps, hidden_sizes=(cfg.disc_hidden, cfg.disc_hidden),
                               batch_size=cfg.batch_size,
                               optimizer_kwargs={"lr": cfg.disc_lr, "weight_decay": cfg.disc_weight_decay})  # fmt: skip
    on_features = cfg.disc_input == "classifier"
    disc = make_weighting(
        method, expert, train, target_embedding=OneHotEmbedding(10), seed=seed, sampler=sampler,
        iswbc={"estimator": est, "postprocess": {"clip_max": cfg.clip_max, "delta": cfg.delta}},
        iswbc_paper={"estimator": paper, "schedule": "refresh" if on_features else "pretrain",
                     "shared_backbone": on_features, "postprocess": {"clip_max": cfg.clip_max},
                     **({"refresh_every_n_epochs": cfg.refresh_every} if on_features else {})},
    )  # fmt: skip
    callbacks: list[L.Callback] = [disc] if disc is not None else []
    L.seed_everything(seed, verbose=False)
    model = Classifier(cfg.hidden, cfg.lr)
    log = make_logger(logger, Path(out) / "logs", name="digits", version=f"{kind}_{rate}-{method}-s{seed}")
    trainer = L.Trainer(
        max_steps=cfg.steps, max_epochs=-1, accelerator="cpu", devices=1, logger=log, log_every_n_steps=50,
        enable_checkpointing=False, enable_model_summary=False, enable_progress_bar=verbose, callbacks=callbacks,
    )
    start = time.time()
    if sampler is not None:
        loader = DataLoader(train, batch_size=cfg.batch_size, sampler=sampler, collate_fn=batch_collate)
    else:
        loader = DataLoader(train, batch_size=cfg.batch_size, shuffle=True, collate_fn=batch_collate,
                            generator=torch.Generator().manual_seed(seed))  # fmt: skip
    trainer.fit(model, loader)
    test = data["test"]
    assert isinstance(test, dict)
    row: dict[str, object] = {"setting": f"{kind}:{rate}", "method": method, "seed": seed,
                              "accuracy": model.accuracy(test), "wall_s": round(time.time() - start, 2)}
    finish(log, {"test/accuracy": float(row["accuracy"])}, step=trainer.global_step,  # type: ignore[arg-type]
           weights=disc.weights if disc is not None else None)  # fmt: skip
    if disc is not None:
        m = disc.weight_metrics()
        row |= {"ess": m["weights/ess"], "mean_w_trusted": m["weights/mean_expert"], "mean_w_clean": m["weights/mean_clean"],
                "mean_w_corrupted": m["weights/mean_corrupted"], "auc_clean_vs_corrupted": m["weights/auc_clean_vs_corrupted"]}
        if method == "iswbc":  # which refinement the union criterion kept, and the round
            diag = est.diagnostics
            row |= {"rounds_kept": diag.get("disc/rounds_kept", ""), "forward_refits": diag.get("disc/forward_refits", "")}
        if suspects and disc.weights is not None:
            union = train
            assert isinstance(union, UnionDataset)
            x = torch.cat([expert["obs"], supp["obs"]])
            with torch.no_grad():
                pred = model.net(x).argmax(1)
            tag, image = f"{kind}_{rate}", x.reshape(-1, 8, 8)
            write_suspects(Path(out) / f"weights_{tag}.csv", Path(out) / f"suspects_{tag}.png", lambda i: image[i].numpy(),
                           given_label=torch.cat([expert["action"], supp["action"]]), prediction=pred,
                           weight=disc.weights.detach().cpu(), trusted=union.is_expert, corrupted=union.is_corrupted,
                           cmap="gray_r", title=f"digits {kind}:{rate}, ISW-BC seed {seed}")  # fmt: skip
    return row


# ---------------------------------------------------------------------------- table
def summarize(rows: list[dict[str, object]], cfg: Config) -> str:
    """Test accuracy and the weights' diagnostics per (setting, method), mean ± sample std over seeds."""
    weights = [("ESS (fraction)", "ess"), ("mean w trusted", "mean_w_trusted"), ("mean w clean", "mean_w_clean"),
               ("mean w corrupted", "mean_w_corrupted"), ("AUC clean vs corrupted", "auc_clean_vs_corrupted")]  # fmt: skip
    columns = [Stat("accuracy (%)", "accuracy", scale=100, ddof=1), *(Stat(h, k, digits=2, ddof=1) for h, k in weights)]
    cells = [(s, m) for s in cfg.settings for m in cfg.methods]
    table = summary([r for r in rows if (r["setting"], r["method"]) in cells], by=("setting", "method"), columns=columns,
                    order=cells.index)  # fmt: skip
    return (f"Noisy-label digits: {cfg.n_trusted} trusted samples, seeds {cfg.seeds}, {cfg.steps} steps; "
            f"test accuracy (%) on a clean split, mean ± std over seeds\n\n{table}")  # fmt: skip


def main(argv: list[str] | None = None) -> list[dict[str, object]]:
    cli = CLI(__doc__)
    cli.add(Config)
    cli.add(GridOptions, defaults={"out": "runs/digits"})
    args = cli.parse(argv)
    cfg, opts = args.make(Config), args.make(GridOptions)
    for m in cfg.methods:
        if m not in METHODS:
            cli.error(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    settings = []
    for s in cfg.settings:
        kind, _, rate = s.partition(":")
        try:
            settings.append((kind, float(rate)))
        except ValueError:
            cli.error(f"a setting should look like symmetric:0.4, got {s!r}")
    out = Path(opts.out)
    cli.save(out / "config.yaml", args)
    same = {k: v for k, v in asdict(cfg).items() if k not in ("settings", "methods", "seeds")}
    cells = [Cell(f"{k}_{r}-{m}-s{seed}", f"{k}:{r} {m} seed {seed}",
                  (m, k, r, seed, cfg, str(out), opts.logger, opts.verbose, m == "iswbc" and seed == cfg.seeds[0]),
                  {**{k_: v for k_, v in same.items() if m == "iswbc" or k_ not in ("refine", "repeats")},
                   "setting": f"{k}:{r}", "method": m, "seed": seed})
             for k, r in settings for seed in cfg.seeds for m in cfg.methods]  # fmt: skip
    with quiet_lightning(opts.verbose):
        # ISW-BC runs finished before `refine` existed refined by weights only, before `repeats` on one split.
        rows, _ = run_grid(cells, run_one, out, jobs=opts.jobs, progress=opts.progress, verbose=opts.verbose,
                           line=lambda r: f"accuracy {100 * float(r['accuracy']):.1f}%",  # type: ignore[arg-type]
                           legacy={"refine": "weighted", "repeats": 1})  # fmt: skip
    write_csv(out / "results.csv", rows)
    table = summarize(rows, cfg)
    write_markdown(out / "results.md", table)
    weights = [p for k, r in settings if (p := out / f"weights_{k}_{r}.csv").exists()]
    pictures = [p for k, r in settings if (p := out / f"suspects_{k}_{r}.png").exists()]
    written = ", ".join(str(f) for f in [out / "results.csv", out / "results.md", out / "config.yaml", *weights])
    logs = describe(opts.logger, out / "logs")
    print("\n" + table + f"\n\nwritten: {written}" + (f"\n{logs}" if logs else ""))
    if pictures:
        print(f"the lowest-weight supplementary images (ISW-BC, seed {cfg.seeds[0]}): " + ", ".join(map(str, pictures)))
    if len(cfg.seeds) == 1:
        print("one seed shows the ranking; the README's 10-seed table: --seeds 0-9 (about 45 minutes here, half with --jobs 2)")
    return rows
