"""The paper's Table 4: each domain in turn trusted, the other five supplementary.

    python -m recipes.vision.benchmark --data-root /data/domainnet --out runs/vision --seeds 0,1,2
    python -m recipes.vision.benchmark --out runs/vision-standin --seeds 0,1,2   # no DomainNet: stand-in

With ``--data-root`` pointing at DomainNet (``<root>/<domain>/<class>/*.jpg``) this is the
paper's protocol: pretrained ResNet-18 features at 224×224, the 10 classes, an 80/20 split
per domain with a fixed seed, 100 epochs for discriminator and classifier. Without it the
same path runs on the **stand-in** (digits in six styles, a randomly initialised ResNet-18,
a CPU-sized budget), and says so. Writes into ``--out``: ``results.csv`` (one row per run;
rows already there are skipped, so a rerun resumes), ``results.md``, ``weight_histograms.png``
and ``weights/<trusted>_seed<k>.npz``; features are cached in ``--cache-dir``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from recipes.vision.data import DOMAINNET_DOMAINS, PAPER_CLASSES, digits_domains, domainnet, is_domainnet, split_by_group
from recipes.vision.features import BackboneSpec, extract_features
from recipes.vision.report import accuracy_table, append_row, mean_weight_table, paper_table, plot_weight_histograms, read_rows
from recipes.vision.train import METHODS, TrainConfig, drop_unavailable, run_method

STANDIN_BANNER = ("*** STAND-IN: no DomainNet under --data-root, running on scikit-learn digits drawn in six styles "
                  "with a randomly initialised ResNet-18. These numbers are NOT DomainNet and NOT Table 4. ***")


@dataclass(frozen=True)
class Config:
    """Every knob of the benchmark.

    Attributes:
        data_root: DomainNet's root, or ``None`` for the stand-in.
        out: output folder.
        seeds: one run per seed (classifier, discriminator, data order); the split is fixed.
        methods: subset of ``bc, nbcu, dwbc, iswbc, iswbc_xfit``.
        domains: trusted domains (columns); default: all six.
        split_seed: seed of the 80/20 split (fixed across seeds, as in the paper).
        backbone: the frozen feature extractor.
        train: classifier / discriminator settings.
        cache_dir: feature cache (default: ``<out>/feature_cache``).
        standin_image_size: side of the stand-in's rendered digits.
        standin_per_domain: digits per stand-in domain (default: all, about 300).
    """

    data_root: Path | None
    out: Path
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: tuple[str, ...] = ("bc", "nbcu", "dwbc", "iswbc")
    domains: tuple[str, ...] | None = None
    split_seed: int = 0
    backbone: BackboneSpec = BackboneSpec()
    train: TrainConfig = TrainConfig()
    cache_dir: Path | None = None
    standin_image_size: int = 32
    standin_per_domain: int | None = None


STANDIN_BACKBONE = BackboneSpec(name="resnet18", pretrained=False, image_size=64)
"""Random-init ResNet-18 at 64×64: no download, ~1 min of features on 2 cores, and features
that separate digits (a linear probe gets ~90% within a style) but not across styles."""

STANDIN_TRAIN = TrainConfig(epochs=30, disc_epochs=20, hidden_sizes=(256, 256), disc_hidden_sizes=(256, 256),
                            embedding_dim=128)
"""The stand-in's CPU budget: 30 classifier / 20 discriminator epochs instead of 100, and
networks a quarter of the paper's width (the 1024-wide discriminator is ~90% of the cost)."""


def load(cfg: Config) -> tuple[str, object, np.ndarray, list[str]]:
    """(dataset name, images, is_test, domains)."""
    if is_domainnet(cfg.data_root):
        domains = [d for d in DOMAINNET_DOMAINS if (Path(cfg.data_root) / d).is_dir()]
        if len(domains) < len(DOMAINNET_DOMAINS):
            print(f"DomainNet: only {domains} found under {cfg.data_root}; the grid has those columns", file=sys.stderr)
        images = domainnet(cfg.data_root, domains=domains, classes=PAPER_CLASSES)
        name = "domainnet"
    else:
        if cfg.data_root is not None:
            print(f"--data-root {cfg.data_root} has none of the DomainNet folders {list(DOMAINNET_DOMAINS)}",
                  file=sys.stderr)
        print(STANDIN_BANNER, flush=True)
        images = digits_domains(size=cfg.standin_image_size, per_domain=cfg.standin_per_domain)
        domains = sorted(set(images.groups), key=images.groups.index)
        name = "standin-digits"
    return name, images, split_by_group(images.groups, 0.2, cfg.split_seed), domains


def main(cfg: Config) -> str:
    """Run every missing (trusted domain, method, seed) and write the outputs; returns the Markdown."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    cfg = replace(cfg, methods=drop_unavailable(cfg.methods))
    name, images, is_test, domains = load(cfg)
    targets = list(cfg.domains or domains)
    unknown = [d for d in targets if d not in domains]
    if unknown:
        raise ValueError(f"unknown domains {unknown}; this data set has {domains}")
    feats = extract_features(images, cfg.backbone, cfg.cache_dir or cfg.out / "feature_cache", progress=True)
    labels = torch.as_tensor(images.labels)
    groups = np.asarray(images.groups)
    csv_path = cfg.out / "results.csv"
    done = {(r["dataset"], r["trusted"], r["method"], r["seed"]) for r in read_rows(csv_path)}
    (cfg.out / "weights").mkdir(exist_ok=True)
    for trusted in targets:
        e, s, t = ((groups == trusted) & ~is_test), ((groups != trusted) & ~is_test), ((groups == trusted) & is_test)
        part = {k: {"features": feats[m], "label": labels[m]} for k, m in (("e", e), ("s", s), ("t", t))}
        sources = np.concatenate([np.full(e.sum(), "trusted"), groups[s]])
        for method in cfg.methods:
            for seed in cfg.seeds:
                if (name, trusted, method, str(seed)) in done:
                    continue
                r = run_method(method, part["e"], part["s"], part["t"], len(images.classes), cfg.train, seed)
                if r.weights is not None and method.startswith("iswbc"):
                    suffix = "" if method == "iswbc" else f"_{method}"
                    np.savez(cfg.out / "weights" / f"{trusted}_seed{seed}{suffix}.npz", weights=r.weights.numpy(),
                             sources=sources)
                row = {"dataset": name, "trusted": trusted, "method": method, "seed": seed,
                       "accuracy": f"{r.accuracy:.4f}", "n_trusted": int(e.sum()), "n_supplementary": int(s.sum()),
                       "n_test": int(t.sum()), "weights_ess": f"{r.metrics.get('weights/ess', float('nan')):.4f}",
                       "weights_mean_supplementary": f"{r.metrics.get('weights/mean_supplementary', float('nan')):.4f}",
                       "disc_acc_expert": f"{r.metrics.get('disc/acc_expert', float('nan')):.4f}",
                       "seconds": f"{r.seconds:.1f}"}
                append_row(csv_path, row)
                print(f"{trusted:>10} {method:>6} seed {seed}: accuracy {100 * r.accuracy:.2f}% ({r.seconds:.0f}s)",
                      flush=True)
    return write_report(cfg, name, targets, domains)


def write_report(cfg: Config, name: str, targets: list[str], domains: list[str]) -> str:
    rows = [r for r in read_rows(cfg.out / "results.csv") if r["dataset"] == name]
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    text = [f"# Table 4 grid on `{name}`", ""]
    if name != "domainnet":
        text += [STANDIN_BANNER, ""]
    text += [f"Test accuracy (%) on the trusted domain's test split, mean ± std over seeds "
             f"({cfg.train.epochs} classifier / {cfg.train.disc_epochs} discriminator epochs, backbone "
             f"{cfg.backbone.name} {'pretrained' if cfg.backbone.pretrained else 'random init'} at "
             f"{cfg.backbone.image_size}px).", "", accuracy_table(rows, targets, methods), ""]
    text += ["The paper's Table 4 (DomainNet, for comparison):", "", paper_table(), ""]
    hist: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    per_seed: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for trusted in targets:
        for seed in cfg.seeds:
            f = cfg.out / "weights" / f"{trusted}_seed{seed}.npz"
            if f.is_file():
                z = np.load(f)
                per_seed.setdefault(trusted, []).append((z["weights"], z["sources"]))
                hist.setdefault(trusted, (z["weights"], z["sources"]))
    if per_seed:
        text += ["Mean ISW-BC weight per source domain (rows: trusted domain; which domains does the "
                 "discriminator trust?):", "", mean_weight_table(per_seed, ["trusted", *domains]), ""]
        plot_weight_histograms(hist, cfg.out / "weight_histograms.png",
                               f"ISW-BC weights per source domain ({name}, seed {cfg.seeds[0]})")
    md = "\n".join(text)
    (cfg.out / "results.md").write_text(md)
    return md


def parse_args(argv: list[str] | None = None) -> Config:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-root", default=None, help="DomainNet root; absent or empty: the stand-in")
    p.add_argument("--out", type=Path, default=Path("runs/vision"))
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--methods", default="bc,nbcu,dwbc,iswbc")
    p.add_argument("--domains", default=None, help="comma-separated trusted domains (default: all)")
    p.add_argument("--backbone", default=None, help="torchvision name or timm:<name> (default: resnet18)")
    p.add_argument("--no-pretrained", action="store_true", help="random-init backbone (offline)")
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--epochs", type=int, default=None, help="classifier epochs (DomainNet default 100)")
    p.add_argument("--disc-epochs", type=int, default=None, help="discriminator epochs (DomainNet default 100)")
    p.add_argument("--clip-max", type=float, default=10.0)
    p.add_argument("--disc-input", choices=("features", "classifier"), default="features",
                   help="ISW-BC discriminator input: the frozen features (paper) or the classifier's hidden layer")
    p.add_argument("--clip-min", type=float, default=None, help="0.9 reproduces the published clip slip")
    p.add_argument("--match-steps", action="store_true",
                   help="train BC for as many SGD steps as the union methods (not the paper's protocol)")
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--progress", action="store_true", help="Lightning progress bars")
    p.add_argument("--quick", action="store_true",
                   help="tiny: 2 trusted domains, 40 digits a domain, 2 epochs, 16px (a smoke test)")
    a = p.parse_args(argv)
    data_root = Path(a.data_root) if a.data_root and a.data_root.strip() else None
    real = is_domainnet(data_root)
    backbone = BackboneSpec() if real else STANDIN_BACKBONE
    train = TrainConfig() if real else STANDIN_TRAIN
    cfg = Config(data_root=data_root, out=a.out, seeds=tuple(int(s) for s in a.seeds.split(",")),
                 methods=tuple(a.methods.split(",")), domains=tuple(a.domains.split(",")) if a.domains else None,
                 cache_dir=a.cache_dir)
    if a.quick:
        backbone, train = replace(backbone, image_size=16), replace(train, epochs=2, disc_epochs=1)
        cfg = replace(cfg, domains=cfg.domains or (("clipart", "real") if real else ("plain", "inverted")),
                      standin_image_size=8, standin_per_domain=40)
    backbone = replace(backbone, name=a.backbone or backbone.name, pretrained=backbone.pretrained and not a.no_pretrained,
                       image_size=a.image_size or backbone.image_size)
    train = replace(train, epochs=a.epochs or train.epochs, disc_epochs=a.disc_epochs or train.disc_epochs,
                    clip_max=a.clip_max, clip_min=a.clip_min, progress=a.progress,
                    disc_input=a.disc_input,
                    match_steps=a.match_steps)
    bad = [m for m in cfg.methods if m not in METHODS]
    if bad:
        p.error(f"unknown methods {bad}; choose from {','.join(METHODS)}")
    return replace(cfg, backbone=backbone, train=train)


if __name__ == "__main__":
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    print(main(parse_args()))
