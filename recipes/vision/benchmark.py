"""The paper's Table 4: each domain in turn trusted, the other five supplementary.

    python -m recipes.vision.benchmark --data-root /data/domainnet --out runs/vision --seeds 0,1,2
    python -m recipes.vision.benchmark --out runs/vision-standin --seeds 0,1,2   # no DomainNet: stand-in

With ``--data-root`` pointing at DomainNet (``<root>/<domain>/<class>/*.jpg``) this is the
paper's protocol: pretrained ResNet-18 features at 224×224, the 10 classes, an 80/20 split
per domain with a fixed seed, 100 epochs for discriminator and classifier. Without it the
same path runs on the **stand-in** (digits in six styles, a randomly initialised ResNet-18,
a CPU-sized budget), and says so. Writes into ``--out``: ``results.csv`` (one row per run;
``runs/*.json`` one per finished run, so a rerun resumes; one made with other settings stops
it), ``results.md``, ``weight_histograms.png`` (ISW-BC's; ``weight_histograms_<method>.png`` for the other weighting
methods), ``weights/<trusted>_seed<k>[_<method>].npz``, ``config.yaml``
(rerun with ``--config``) and ``logs/`` (``--logger``); features are cached in ``--cache-dir``.
``--help`` lists every flag.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from recipes.common.cli import CLI, GridOptions
from recipes.common.grid import Cell, run_grid
from recipes.common.progress import quiet_lightning
from recipes.common.results import write_csv, write_markdown
from recipes.vision.data import DOMAINNET_DOMAINS, PAPER_CLASSES, digits_domains, domainnet, is_domainnet, split_by_group
from recipes.vision.features import BackboneSpec, extract_features
from recipes.vision.report import accuracy_table, mean_weight_table, method_names, paper_table, plot_weight_histograms
from recipes.vision.train import METHODS, TrainConfig, run_method

STANDIN_BANNER = ("*** STAND-IN: no DomainNet under --data-root, running on scikit-learn digits drawn in six styles "
                  "with a randomly initialised ResNet-18. These numbers are NOT DomainNet and NOT Table 4. ***")


@dataclass(frozen=True)
class Config:
    """Every knob of the benchmark.

    Attributes:
        data_root: DomainNet's root, or ``None`` for the stand-in.
        out: output folder.
        seeds: one run per seed (classifier, discriminator, data order); the split is fixed.
        methods: subset of ``bc, nbcu, dwbc, iswbc_paper, iswbc``.
        domains: trusted domains (columns); default: all six.
        split_seed: seed of the 80/20 split (fixed across seeds, as in the paper).
        backbone: the frozen feature extractor.
        train: classifier / discriminator settings.
        cache_dir: feature cache (default: ``<out>/feature_cache``).
        standin_image_size: side of the stand-in's rendered digits.
        standin_per_domain: digits per stand-in domain (default: all, about 300).
        quick: tiny: 2 trusted domains, 40 digits a domain, 2 epochs, 16px (a smoke test).
    """

    data_root: Path | None
    out: Path
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: tuple[str, ...] = ("bc", "nbcu", "dwbc", "iswbc_paper", "iswbc")
    domains: tuple[str, ...] | None = None
    split_seed: int = 0
    backbone: BackboneSpec = BackboneSpec()
    train: TrainConfig = TrainConfig()
    cache_dir: Path | None = None
    standin_image_size: int = 32
    standin_per_domain: int | None = None
    quick: bool = False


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


def run_cell(method: str, part: dict, num_classes: int, train: TrainConfig, seed: int, row: dict, weights: str,
             sources: np.ndarray, logger: str, log_dir: str) -> dict:  # fmt: skip
    """One (trusted domain, method, seed): train, save ISW-BC's weights to ``weights``, return the row."""
    r = run_method(method, part["e"], part["s"], part["t"], num_classes, train, seed, logger=logger, log_dir=log_dir,
                   log_version=f"{row['trusted']}_{method}_s{seed}")  # fmt: skip
    if r.weights is not None and method.startswith("iswbc"):
        np.savez(weights, weights=r.weights.numpy(), sources=sources)
    metric = {k.replace("/", "_"): round(r.metrics.get(k, float("nan")), 4)
              for k in ("weights/ess", "weights/mean_supplementary", "disc/acc_expert")}  # fmt: skip
    return {**row, "accuracy": round(r.accuracy, 4), **metric, "seconds": round(r.seconds, 1)}


def main(cfg: Config, opts: GridOptions | None = None) -> str:
    """Run every missing (trusted domain, method, seed) and write the outputs; returns the Markdown."""
    opts = opts or GridOptions(out=str(cfg.out), logger="none")
    cfg.out.mkdir(parents=True, exist_ok=True)
    name, images, is_test, domains = load(cfg)
    targets = list(cfg.domains or domains)
    unknown = [d for d in targets if d not in domains]
    if unknown:
        raise ValueError(f"unknown domains {unknown}; this data set has {domains}")
    feats = extract_features(images, cfg.backbone, cfg.cache_dir or cfg.out / "feature_cache", progress=True)
    labels = torch.as_tensor(images.labels)
    groups = np.asarray(images.groups)
    (cfg.out / "weights").mkdir(exist_ok=True)
    train = replace(cfg.train, progress=opts.verbose)
    cells = []
    for trusted in targets:
        e, s, t = ((groups == trusted) & ~is_test), ((groups != trusted) & ~is_test), ((groups == trusted) & is_test)
        part = {k: {"features": feats[m], "label": labels[m]} for k, m in (("e", e), ("s", s), ("t", t))}
        sources = np.concatenate([np.full(e.sum(), "trusted"), groups[s]])
        for method in cfg.methods:
            for seed in cfg.seeds:
                row = {"dataset": name, "trusted": trusted, "method": method, "seed": seed,
                       "n_trusted": int(e.sum()), "n_supplementary": int(s.sum()), "n_test": int(t.sum())}  # fmt: skip
                weights = str(weights_file(cfg.out, trusted, seed, method))
                how = {k: v for k, v in asdict(train).items() if k not in ("progress", "accelerator")}
                settings = {**row, "split_seed": cfg.split_seed, "backbone": asdict(cfg.backbone), "train": how}
                cells.append(Cell(f"{name}_{trusted}_{method}_s{seed}", f"{trusted} {method} seed {seed}",
                                  (method, part, len(images.classes), train, seed, row, weights, sources, opts.logger,
                                   str(cfg.out / "logs")), settings))  # fmt: skip
    with quiet_lightning(opts.verbose):
        rows, _ = run_grid(cells, run_cell, cfg.out, jobs=opts.jobs, progress=opts.progress, verbose=opts.verbose,
                           line=lambda r: f"accuracy {100 * r['accuracy']:.2f}% ({r['seconds']:.0f}s)")  # fmt: skip
    write_csv(cfg.out / "results.csv", rows)
    return write_report(cfg, name, targets, domains, rows)


def _suffix(method: str) -> str:
    """Each weighting method's files carry ``_<method>``."""
    return f"_{method}"


def weights_file(out: Path, trusted: str, seed: int, method: str) -> Path:
    """Where a run saves its union weights and their sources, and where the report reads them."""
    return out / "weights" / f"{trusted}_seed{seed}{_suffix(method)}.npz"


def write_report(cfg: Config, name: str, targets: list[str], domains: list[str], rows: list[dict]) -> str:
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    text = [f"# Table 4 grid on `{name}`", ""]
    if name != "domainnet":
        text += [STANDIN_BANNER, ""]
    text += [f"Test accuracy (%) on the trusted domain's test split, mean ± std over seeds "
             f"({cfg.train.epochs} classifier / {cfg.train.disc_epochs} discriminator epochs, backbone "
             f"{cfg.backbone.name} {'pretrained' if cfg.backbone.pretrained else 'random init'} at "
             f"{cfg.backbone.image_size}px).", "", accuracy_table(rows, targets, methods, estimator=cfg.train.estimator), ""]
    text += ["The paper's Table 4 (DomainNet, for comparison):", "", paper_table(), ""]
    names = method_names(cfg.train.estimator)
    for method in methods:  # a weight table per weighting method whose runs saved their weights
        hist: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        per_seed: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        for trusted in targets:
            for seed in cfg.seeds:
                f = weights_file(cfg.out, trusted, seed, method)
                if f.is_file():
                    z = np.load(f)
                    per_seed.setdefault(trusted, []).append((z["weights"], z["sources"]))
                    hist.setdefault(trusted, (z["weights"], z["sources"]))
        if per_seed:
            text += [f"Mean weight per source domain, {names[method]} (rows: trusted domain; which domains does "
                     "it trust?):", "", mean_weight_table(per_seed, ["trusted", *domains]), ""]  # fmt: skip
            plot_weight_histograms(hist, cfg.out / f"weight_histograms{_suffix(method)}.png",
                                   f"{names[method]} weights per source domain ({name}, seed {cfg.seeds[0]})")
    md = "\n".join(text)
    write_markdown(cfg.out / "results.md", md)
    return md


def parse_args(argv: list[str] | None = None) -> tuple[Config, GridOptions]:
    """The command line: the grid (:class:`Config`), the learners (``TrainConfig``) and the backbone
    (``BackboneSpec``) flags, unset ones from DomainNet's defaults or the stand-in's."""
    cli = CLI(__doc__)
    cli.add(Config, skip=("out", "backbone", "train"), defaults={"data_root": None})
    cli.add(TrainConfig, presets=True, skip=("progress",))
    cli.add(BackboneSpec, presets=True, rename={"name": "backbone"})
    cli.add(GridOptions, defaults={"out": "runs/vision"})
    args = cli.parse(argv)
    opts = args.make(GridOptions)
    cfg = args.make(Config, out=Path(opts.out))
    # ``--data-root ""`` (the README's stand-in command) arrives as Path("."): the stand-in too.
    data_root = None if cfg.data_root is None or str(cfg.data_root).strip() in ("", ".") else cfg.data_root
    real = is_domainnet(data_root)
    backbone = BackboneSpec() if real else STANDIN_BACKBONE
    train = TrainConfig() if real else STANDIN_TRAIN
    if cfg.quick:
        backbone, train = replace(backbone, image_size=16), replace(train, epochs=2, disc_epochs=1)
        cfg = replace(cfg, domains=cfg.domains or (("clipart", "real") if real else ("plain", "inverted")),
                      standin_image_size=8, standin_per_domain=40)
    backbone = replace(backbone, **{k: v for k, v in args.given(BackboneSpec).items() if k != "pretrained"},
                       pretrained=backbone.pretrained and args.given(BackboneSpec).get("pretrained", True))  # fmt: skip
    try:
        train = replace(train, **args.given(TrainConfig))
    except (TypeError, ValueError) as err:  # a wrong --estimator name or option
        cli.error(str(err))
    bad = [m for m in cfg.methods if m not in METHODS]
    if bad:
        cli.error(f"unknown methods {bad}; choose from {','.join(METHODS)}")
    cfg = replace(cfg, data_root=None if data_root is None else Path(data_root), backbone=backbone, train=train)
    cli.save(cfg.out / "config.yaml", args, cfg, train, backbone)
    return cfg, opts


if __name__ == "__main__":
    print(main(*parse_args()))
