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

import argparse
import logging
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from recipes.common.suspects import write_suspects
from recipes.vision.benchmark import STANDIN_BACKBONE, STANDIN_TRAIN
from recipes.vision.data import ImageSet, digits_domains, hf_image_dataset, image_folder
from recipes.vision.features import BackboneSpec, extract_features
from recipes.vision.report import METHOD_NAMES, append_row, markdown, plot_weight_histograms, read_rows
from recipes.vision.train import METHODS, TrainConfig, drop_unavailable, run_method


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
    methods: tuple[str, ...] = ("bc", "nbcu", "iswbc")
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


def main(cfg: Config) -> str:
    """Run every missing (method, seed), then write the table, plots and ``weights.csv``."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    cfg = replace(cfg, methods=drop_unavailable(cfg.methods))
    name, images = load_images(cfg)
    is_test, is_trusted, labels, is_noisy = make_split(cfg, images)
    feats = extract_features(images, cfg.backbone, cfg.cache_dir or cfg.out / "feature_cache", progress=True)
    y = torch.as_tensor(labels)
    supp = ~is_test & ~is_trusted
    part = {k: {"features": feats[m], "label": y[m]} for k, m in (("e", is_trusted), ("s", supp), ("t", is_test))}
    known = cfg.noise_rate > 0
    corrupted = torch.as_tensor(is_noisy[supp]) if known else None
    csv_path = cfg.out / "results.csv"
    done = {(r["dataset"], r["method"], r["seed"]) for r in read_rows(csv_path)}
    (cfg.out / "weights").mkdir(exist_ok=True)
    for method in cfg.methods:
        for seed in cfg.seeds:
            if (name, method, str(seed)) in done:
                continue
            r = run_method(method, part["e"], part["s"], part["t"], len(images.classes), cfg.train, seed, corrupted)
            if r.weights is not None:
                np.save(cfg.out / "weights" / f"{method}_seed{seed}.npy", r.weights.numpy())
            if r.predictions is not None:
                np.save(cfg.out / "weights" / f"{method}_seed{seed}_prediction.npy", r.predictions.numpy())
            row = {"dataset": name, "method": method, "seed": seed, "accuracy": f"{r.accuracy:.4f}",
                   "n_trusted": int(is_trusted.sum()), "n_supplementary": int(supp.sum()), "n_test": int(is_test.sum()),
                   "noise_rate": cfg.noise_rate, "seconds": f"{r.seconds:.1f}",
                   **{k.replace("/", "_"): f"{r.metrics.get(k, float('nan')):.4f}"
                      for k in ("weights/ess", "weights/mean_clean", "weights/mean_corrupted",
                                "weights/auc_clean_vs_corrupted")}}
            append_row(csv_path, row)
            print(f"{method:>6} seed {seed}: accuracy {100 * r.accuracy:.2f}% ({r.seconds:.0f}s)", flush=True)
    return write_report(cfg, name, images, is_trusted, supp, labels, is_noisy, known)


def write_report(cfg: Config, name: str, images: ImageSet, is_trusted: np.ndarray, supp: np.ndarray,
                 labels: np.ndarray, is_noisy: np.ndarray, known: bool) -> str:
    rows = [r for r in read_rows(cfg.out / "results.csv") if r["dataset"] == name]
    body = []
    for m in [m for m in METHODS if any(r["method"] == m for r in rows)]:
        mine = [r for r in rows if r["method"] == m]
        acc = [100 * float(r["accuracy"]) for r in mine]
        cells = [METHOD_NAMES[m], f"{np.mean(acc):.2f} ± {np.std(acc):.2f} (n={len(acc)})"]
        for key in ("weights_mean_clean", "weights_mean_corrupted", "weights_auc_clean_vs_corrupted"):
            v = [float(r[key]) for r in mine if r.get(key) not in (None, "", "nan")]
            cells.append(f"{np.mean(v):.3g}" if v else "–")
        body.append(cells)
    text = [f"# Noisy labels on `{name}`", "",
            f"{int(is_trusted.sum())} trusted, {int(supp.sum())} supplementary (noise rate {cfg.noise_rate}), "
            f"test accuracy (%) mean ± std over seeds; weight columns: mean weight on clean / noisy supplementary "
            f"samples and the AUC of weight for clean vs noisy (known noise only).", "",
            markdown(["method", "test accuracy", "w clean", "w noisy", "AUC clean vs noisy"], body), ""]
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


def parse_args(argv: list[str] | None = None) -> Config:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--image-folder", type=Path, default=None)
    src.add_argument("--hf-dataset", default=None, help="a datasets name, or a save_to_disk folder")
    p.add_argument("--hf-split", default="train")
    p.add_argument("--image-column", default=None)
    p.add_argument("--label-column", default=None)
    p.add_argument("--trusted-list", type=Path, default=None, help="file of trusted image ids, one per line")
    p.add_argument("--trusted-fraction", type=float, default=0.1)
    p.add_argument("--noise-rate", type=float, default=None, help="injected label noise (default: 0.4 on the "
                   "stand-in, 0 on your data)")
    p.add_argument("--test-fraction", type=float, default=0.2)
    p.add_argument("--out", type=Path, default=Path("runs/noisy_labels"))
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--methods", default="bc,nbcu,iswbc")
    p.add_argument("--backbone", default=None, help="torchvision name or timm:<name> (default: resnet18)")
    p.add_argument("--no-pretrained", action="store_true")
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--disc-epochs", type=int, default=None)
    p.add_argument("--clip-max", type=float, default=10.0)
    p.add_argument("--disc-input", choices=("features", "classifier"), default="classifier",
                   help="ISW-BC discriminator input: the classifier's hidden layer, re-fitted every 10 epochs "
                        "(default: it can tell whether a label fits its image) or the frozen features")
    p.add_argument("--clip-min", type=float, default=None)
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--progress", action="store_true")
    a = p.parse_args(argv)
    standin = a.image_folder is None and a.hf_dataset is None
    backbone = STANDIN_BACKBONE if standin else BackboneSpec()
    backbone = replace(backbone, name=a.backbone or backbone.name, pretrained=backbone.pretrained and not a.no_pretrained,
                       image_size=a.image_size or backbone.image_size)
    train = STANDIN_TRAIN if standin else TrainConfig()
    train = replace(train, epochs=a.epochs or train.epochs, disc_epochs=a.disc_epochs or train.disc_epochs,
                    clip_max=a.clip_max, clip_min=a.clip_min, progress=a.progress,
                    disc_input=a.disc_input)
    methods = tuple(a.methods.split(","))
    bad = [m for m in methods if m not in METHODS]
    if bad:
        p.error(f"unknown methods {bad}; choose from {','.join(METHODS)}")
    noise = a.noise_rate if a.noise_rate is not None else (0.4 if standin else 0.0)
    return Config(out=a.out, image_folder=a.image_folder, hf_dataset=a.hf_dataset, hf_split=a.hf_split,
                  image_column=a.image_column, label_column=a.label_column, trusted_list=a.trusted_list,
                  trusted_fraction=a.trusted_fraction, noise_rate=noise, test_fraction=a.test_fraction,
                  seeds=tuple(int(s) for s in a.seeds.split(",")), methods=methods, backbone=backbone, train=train,
                  cache_dir=a.cache_dir)


if __name__ == "__main__":
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    print(main(parse_args()))
