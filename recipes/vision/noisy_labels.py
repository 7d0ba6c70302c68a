"""Noisy labels on image data: a trusted clean subset, the rest with noisy labels.

    python -m recipes.vision.noisy_labels --image-folder DIR --trusted-list trusted.txt --out runs/noisy
    python -m recipes.vision.noisy_labels --hf-dataset NAME --trusted-fraction 0.1 --noise-rate 0.4 --out runs/noisy
    python -m recipes.vision.noisy_labels --out runs/noisy-standin     # no data given: the digits stand-in

Which part is trusted: ``--trusted-list`` (a file of image ids, one per line: paths relative
to the image folder, or ``name:split:row`` for Hugging Face rows), else a random
``--trusted-fraction`` of the training images. ``--noise-rate`` flips that fraction of the
untrusted labels to another class at random, to study a data set whose labels are clean;
leave it at 0 on data whose labels are already noisy. The test split (``--test-fraction``)
is drawn from the trusted images when ``--trusted-list`` is given (only their labels can
be believed), else from all images before any noise is injected.

Writes into ``--out``: ``results.csv`` (resumable), ``results.md`` (test accuracy, mean ±
std over seeds, and how the weights separate clean from noisy samples when the noise is
known), ``weight_histograms.png``, ``weights.csv`` (``id, weight, given_label, prediction,
trusted``, plus ``corrupted, true_label`` when the noise was injected): sort it by weight to
see, and relabel, what the discriminator distrusts; and ``suspects.png``, the 32 lowest-weight
supplementary images with their given label and the prediction
(:mod:`recipes.common.suspects`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from recipes.common.cli import CLI, GridOptions
from recipes.common.grid import Cell, run_grid
from recipes.common.progress import quiet_lightning
from recipes.common.results import Stat, summary, write_csv
from recipes.common.suspects import write_suspects
from recipes.vision.benchmark import STANDIN_BACKBONE, STANDIN_TRAIN
from recipes.vision.data import ImageSet, digits_domains, hf_image_dataset, image_folder
from recipes.vision.features import BackboneSpec, extract_features
from recipes.vision.report import method_names, plot_weight_histograms
from recipes.vision.train import METHODS, TrainConfig, run_method


@dataclass(frozen=True)
class Config:
    """Every knob of the noisy-label command.

    Attributes:
        out: output folder.
        image_folder: a ``<class>/<image>`` tree, or ``None``.
        hf_dataset: a Hugging Face dataset name or ``save_to_disk`` folder, or ``None``.
        hf_split, image_column, label_column: how to read the Hugging Face dataset.
        trusted_list: file of trusted ids; overrides ``trusted_fraction``.
        trusted_fraction: fraction of the training images taken as trusted at random.
        noise_rate: fraction of untrusted labels flipped to another class (simulation).
        test_fraction: held-out test fraction.
        seeds, methods: runs.
        data_seed: seed of the split, the trusted draw and the noise (fixed across seeds).
        backbone, train: the feature extractor and the learners.
        cache_dir: feature cache (default ``<out>/feature_cache``).
    """

    out: Path
    image_folder: Path | None = None
    hf_dataset: str | None = None
    hf_split: str = "train"
    image_column: str | None = None
    label_column: str | None = None
    trusted_list: Path | None = None
    trusted_fraction: float = 0.1
    noise_rate: float = 0.0
    test_fraction: float = 0.2
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: tuple[str, ...] = ("bc", "nbcu", "iswbc_paper", "iswbc")
    data_seed: int = 0
    backbone: BackboneSpec = BackboneSpec()
    train: TrainConfig = TrainConfig(disc_input="classifier")
    cache_dir: Path | None = None


def load_images(cfg: Config) -> tuple[str, ImageSet]:
    if cfg.image_folder is not None and cfg.hf_dataset is not None:
        raise ValueError("give --image-folder or --hf-dataset, not both")
    if cfg.image_folder is not None:
        return Path(cfg.image_folder).name, image_folder(cfg.image_folder)
    if cfg.hf_dataset is not None:
        return Path(cfg.hf_dataset).name, hf_image_dataset(cfg.hf_dataset, cfg.hf_split, cfg.image_column,
                                                            cfg.label_column)
    print("*** STAND-IN: no --image-folder / --hf-dataset given: scikit-learn digits (one style), "
          "randomly initialised ResNet-18. Not a real noisy-label data set. ***", flush=True)
    return "standin-digits", digits_domains(size=32, styles=("plain",))


def make_split(cfg: Config, images: ImageSet) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(is_test, is_trusted, observed labels, is_noisy) over all images."""
    n, k = len(images), len(images.classes)
    rng = np.random.default_rng(cfg.data_seed)
    if not 0.0 <= cfg.noise_rate <= 1.0:
        raise ValueError(f"`noise_rate` should be in [0, 1], got {cfg.noise_rate}")
    if cfg.trusted_list is not None:
        wanted = {line.strip() for line in Path(cfg.trusted_list).read_text().splitlines() if line.strip()}
        listed = np.array([i in wanted for i in images.ids])
        if not listed.any():
            raise ValueError(f"no id of {cfg.trusted_list} matches an image id (ids look like {images.ids[0]!r})")
        pool = np.flatnonzero(listed)
        is_test = np.zeros(n, dtype=bool)
        is_test[rng.permutation(pool)[: int(round(cfg.test_fraction * len(pool)))]] = True
        is_trusted = listed & ~is_test
    else:
        if not 0.0 < cfg.trusted_fraction < 1.0:
            raise ValueError(f"`trusted_fraction` should be in (0, 1), got {cfg.trusted_fraction}")
        perm = rng.permutation(n)
        is_test = np.zeros(n, dtype=bool)
        is_test[perm[: int(round(cfg.test_fraction * n))]] = True
        train = perm[int(round(cfg.test_fraction * n)):]
        is_trusted = np.zeros(n, dtype=bool)
        is_trusted[train[: max(1, int(round(cfg.trusted_fraction * len(train))))]] = True
    labels = images.labels.copy()
    flip = ~is_test & ~is_trusted & (rng.random(n) < cfg.noise_rate)
    # Symmetric noise to a *different* class, so noise_rate is the fraction of wrong labels.
    labels[flip] = (labels[flip] + rng.integers(1, k, size=int(flip.sum()))) % k
    return is_test, is_trusted, labels, flip


def run_cell(method: str, part: dict, num_classes: int, train: TrainConfig, seed: int, corrupted: torch.Tensor | None,
             row: dict, out: str, logger: str) -> dict:  # fmt: skip
    """One (method, seed): train, keep the weights and predictions under ``out/weights``, return the row."""
    r = run_method(method, part["e"], part["s"], part["t"], num_classes, train, seed, corrupted, logger=logger,
                   log_dir=Path(out) / "logs", log_name="noisy_labels")  # fmt: skip
    if r.weights is not None:
        np.save(Path(out) / "weights" / f"{method}_seed{seed}.npy", r.weights.numpy())
    if r.predictions is not None:
        np.save(Path(out) / "weights" / f"{method}_seed{seed}_prediction.npy", r.predictions.numpy())
    metrics = {k.replace("/", "_"): round(r.metrics.get(k, float("nan")), 4)
               for k in ("weights/ess", "weights/mean_clean", "weights/mean_corrupted", "weights/auc_clean_vs_corrupted")}
    return {**row, "accuracy": round(r.accuracy, 4), "seconds": round(r.seconds, 1), **metrics}


def main(cfg: Config, opts: GridOptions | None = None) -> str:
    """Run every missing (method, seed), then write the table, plots and ``weights.csv``."""
    opts = opts or GridOptions(out=str(cfg.out), logger="none")
    cfg.out.mkdir(parents=True, exist_ok=True)
    name, images = load_images(cfg)
    is_test, is_trusted, labels, is_noisy = make_split(cfg, images)
    feats = extract_features(images, cfg.backbone, cfg.cache_dir or cfg.out / "feature_cache", progress=True)
    y = torch.as_tensor(labels)
    supp = ~is_test & ~is_trusted
    part = {k: {"features": feats[m], "label": y[m]} for k, m in (("e", is_trusted), ("s", supp), ("t", is_test))}
    known = cfg.noise_rate > 0
    corrupted = torch.as_tensor(is_noisy[supp]) if known else None
    (cfg.out / "weights").mkdir(exist_ok=True)
    train = replace(cfg.train, progress=opts.verbose)
    row = {"dataset": name, "n_trusted": int(is_trusted.sum()), "n_supplementary": int(supp.sum()),
           "n_test": int(is_test.sum()), "noise_rate": cfg.noise_rate}  # fmt: skip
    how = {"data_seed": cfg.data_seed, "backbone": asdict(cfg.backbone),
           "train": {k: v for k, v in asdict(train).items() if k not in ("progress", "accelerator")}}  # fmt: skip
    cells = [Cell(f"{name}_{m}_s{seed}", f"{m} seed {seed}", (m, part, len(images.classes), train, seed, corrupted,
                  {**row, "method": m, "seed": seed}, str(cfg.out), opts.logger), {**row, "method": m, "seed": seed, **how})
             for m in cfg.methods for seed in cfg.seeds]  # fmt: skip
    with quiet_lightning(opts.verbose):
        rows, _ = run_grid(cells, run_cell, cfg.out, jobs=opts.jobs, progress=opts.progress, verbose=opts.verbose,
                           line=lambda r: f"accuracy {100 * r['accuracy']:.2f}% ({r['seconds']:.0f}s)")  # fmt: skip
    write_csv(cfg.out / "results.csv", rows)
    return write_report(cfg, name, images, is_trusted, supp, labels, is_noisy, known, rows)


def write_report(cfg: Config, name: str, images: ImageSet, is_trusted: np.ndarray, supp: np.ndarray,
                 labels: np.ndarray, is_noisy: np.ndarray, known: bool, rows: list[dict]) -> str:
    columns = [Stat("test accuracy", "accuracy", digits=2, scale=100, count=True),
               Stat("w clean", "weights_mean_clean", mean=".3g"), Stat("w noisy", "weights_mean_corrupted", mean=".3g"),
               Stat("AUC clean vs noisy", "weights_auc_clean_vs_corrupted", mean=".3g")]  # fmt: skip
    names = method_names(cfg.train.estimator)
    table = summary([{**r, "method": names[r["method"]]} for r in rows], by=("method",), columns=columns,
                    order=lambda k: [names[m] for m in METHODS].index(k[0]))  # fmt: skip
    text = [f"# Noisy labels on `{name}`", "",
            f"{int(is_trusted.sum())} trusted, {int(supp.sum())} supplementary (noise rate {cfg.noise_rate}), "
            f"test accuracy (%) mean ± std over seeds; weight columns: mean weight on clean / noisy supplementary "
            f"samples and the AUC of weight for clean vs noisy (known noise only).", "",
            table, ""]
    union_idx = np.concatenate([np.flatnonzero(is_trusted), np.flatnonzero(supp)])
    runs = [np.load(f) for s in cfg.seeds if (f := cfg.out / "weights" / f"iswbc_seed{s}.npy").is_file()]
    if runs:
        w = np.mean(runs, axis=0)  # averaged over seeds: a steadier ranking to relabel from
        write_suspects(cfg.out / "weights.csv", cfg.out / "suspects.png", lambda j: _thumbnail(images, union_idx[j]),
                       weight=torch.as_tensor(w), given_label=torch.as_tensor(labels[union_idx]),
                       prediction=_vote(cfg), trusted=torch.as_tensor(is_trusted[union_idx]),
                       corrupted=torch.as_tensor(is_noisy[union_idx]) if known else None,
                       true_label=torch.as_tensor(images.labels[union_idx]) if known else None,
                       ids=[images.ids[i] for i in union_idx], class_names=images.classes,
                       title=f"{name}, ISW-BC weight (mean over {len(runs)} seed{'s' * (len(runs) > 1)})")  # fmt: skip
        src = np.where(is_trusted[union_idx], "trusted",
                       np.where(is_noisy[union_idx], "noisy", "clean" if known else "supplementary"))
        plot_weight_histograms({name: (runs[0], src)}, cfg.out / "weight_histograms.png",
                               f"ISW-BC weights ({name}, seed {cfg.seeds[0]})")
        text += [f"`weights.csv`: ISW-BC weight of each of the {len(union_idx)} training images (mean over "
                 f"{len(runs)} seeds) with the classifiers' prediction; `suspects.png`: the 32 lowest-weight "
                 "supplementary images."]
    md = "\n".join(text)
    (cfg.out / "results.md").write_text(md)
    return md


def _vote(cfg: Config) -> torch.Tensor | None:
    """The ISW-BC classifiers' prediction of every training image, by majority over the seeds
    (ties: the lower class); ``None`` when no run kept its predictions (an older output folder)."""
    runs = [np.load(f) for s in cfg.seeds if (f := cfg.out / "weights" / f"iswbc_seed{s}_prediction.npy").is_file()]
    if not runs:
        return None
    votes = np.stack(runs)  # [seeds, n]
    counts = np.stack([(votes == k).sum(0) for k in range(int(votes.max()) + 1)])
    return torch.as_tensor(counts.argmax(0))


def _thumbnail(images: ImageSet, i: int, size: int = 128) -> np.ndarray:
    """Image ``i`` at most ``size`` pixels a side: the suspects' grid needs no more."""
    im = images.load(int(i))
    im.thumbnail((size, size))
    return np.asarray(im)


def parse_args(argv: list[str] | None = None) -> tuple[Config, GridOptions]:
    """The command line: the data and runs (:class:`Config`), the learners (``TrainConfig``) and
    the backbone (``BackboneSpec``), unset ones from the defaults for your data or the stand-in's."""
    cli = CLI(__doc__)
    cli.add(Config, skip=("out", "backbone", "train"), defaults={"noise_rate": None},
            helps={"noise_rate": "Default: 0.4 on the stand-in, 0 on your data."})  # fmt: skip
    cli.add(TrainConfig, presets=True, skip=("progress",), helps={"disc_input": "Default here: classifier."})
    cli.add(BackboneSpec, presets=True, rename={"name": "backbone"})
    cli.add(GridOptions, defaults={"out": "runs/noisy_labels"})
    args = cli.parse(argv)
    opts = args.make(GridOptions)
    cfg = args.make(Config, out=Path(opts.out))
    if cfg.image_folder is not None and cfg.hf_dataset is not None:
        cli.error("give --image-folder or --hf-dataset, not both")
    standin = cfg.image_folder is None and cfg.hf_dataset is None
    given = args.given(BackboneSpec)
    backbone = STANDIN_BACKBONE if standin else BackboneSpec()
    backbone = replace(backbone, **{k: v for k, v in given.items() if k != "pretrained"},
                       pretrained=backbone.pretrained and given.get("pretrained", True))  # fmt: skip
    try:
        train = replace(STANDIN_TRAIN if standin else TrainConfig(), **{"disc_input": "classifier", **args.given(TrainConfig)})
    except (TypeError, ValueError) as err:  # a wrong --estimator name or option
        cli.error(str(err))
    bad = [m for m in cfg.methods if m not in METHODS]
    if bad:
        cli.error(f"unknown methods {bad}; choose from {','.join(METHODS)}")
    noise = cfg.noise_rate if cfg.noise_rate is not None else (0.4 if standin else 0.0)
    cfg = replace(cfg, noise_rate=noise, backbone=backbone, train=train)
    cli.save(cfg.out / "config.yaml", args, cfg, train, backbone)
    return cfg, opts


if __name__ == "__main__":
    print(main(*parse_args()))
