"""Tests of the vision recipe (recipes/vision): loaders on generated images, the feature
cache, the learners, and both commands run tiny. No download: random-init backbones only."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("torchvision")
pytest.importorskip("PIL")
pytest.importorskip("sklearn")
from PIL import Image  # noqa: E402
from recipe_checks import LOGGERS, assert_logged, assert_round_trip, needs  # noqa: E402

from lightning_iswbc import make_union  # noqa: E402
from recipes.vision import features as features_mod  # noqa: E402
from recipes.vision.data import (  # noqa: E402
    PAPER_CLASSES,
    STANDIN_STYLES,
    ImageSet,
    digits_domains,
    domainnet,
    domainnet_official_split,
    image_folder,
    is_domainnet,
    split_by_group,
)
from recipes.vision.features import BackboneSpec, cache_key, extract_features  # noqa: E402
from recipes.vision.train import TrainConfig, run_method  # noqa: E402

TINY_ESTIMATOR = "factorised@steps=30@refine_steps=30@rounds=1@folds=2@hidden_sizes=16"

ROOT = Path(__file__).resolve().parents[2]
TINY = BackboneSpec(name="resnet18", pretrained=False, image_size=16)


def _write_tree(root: Path, classes: list[str], per_class: int, seed: int = 0, prefix: str = "img") -> None:
    rng = np.random.default_rng(seed)
    for y, c in enumerate(classes):
        (root / c).mkdir(parents=True, exist_ok=True)
        for i in range(per_class):
            a = rng.integers(0, 60, (12, 12, 3), dtype=np.uint8) + np.uint8(18 * y)  # class-dependent brightness
            Image.fromarray(a).save(root / c / f"{prefix}_{i:03d}.png")


# ----------------------------------------------------------------------------- loaders
def test_image_folder_reads_classes_labels_and_ids(tmp_path: Path) -> None:
    _write_tree(tmp_path / "pets", ["cat", "dog"], per_class=3)
    (tmp_path / "pets" / "dog" / "notes.txt").write_text("not an image")
    s = image_folder(tmp_path / "pets")
    assert s.classes == ["cat", "dog"]
    assert s.labels.tolist() == [0, 0, 0, 1, 1, 1]
    assert s.ids[0] == "cat/img_000.png" and set(s.groups) == {"pets"}
    assert s.load(4).mode == "RGB" and s.load(4).size == (12, 12)
    only_dog = image_folder(tmp_path / "pets", classes=["dog"])
    assert len(only_dog) == 3 and only_dog.labels.tolist() == [0, 0, 0]


def test_image_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        image_folder(tmp_path / "nowhere")
    _write_tree(tmp_path / "x", ["a"], per_class=1)
    with pytest.raises(FileNotFoundError, match=r"class folders \['b'\] not found"):
        image_folder(tmp_path / "x", classes=["a", "b"])


def test_domainnet_layout_ten_classes_and_split_lists(tmp_path: Path) -> None:
    for d in ("clipart", "real"):
        _write_tree(tmp_path / d, [*PAPER_CLASSES, "aircraft_carrier"], per_class=2, prefix=d)
    test_line = "clipart/bird/clipart_001.png 0\n"
    (tmp_path / "clipart_test.txt").write_text(test_line)
    (tmp_path / "real_test.txt").write_text("real/zebra/real_000.png 9\n")
    assert is_domainnet(tmp_path) and not is_domainnet(tmp_path / "clipart") and not is_domainnet(None)
    s = domainnet(tmp_path, domains=("clipart", "real"))
    assert len(s) == 2 * 10 * 2  # the 11th class is not one of the paper's 10
    assert s.classes == list(PAPER_CLASSES) and set(s.groups) == {"clipart", "real"}
    assert s.ids[1] == "clipart/bird/clipart_001.png"
    official = domainnet_official_split(tmp_path, s)
    assert official.sum() == 2 and official[s.ids.index("real/zebra/real_000.png")]
    with pytest.raises(FileNotFoundError, match=r"domains \['sketch'\] not found"):
        domainnet(tmp_path, domains=("clipart", "sketch"))


def test_split_by_group_is_80_20_per_group_and_fixed() -> None:
    groups = ["a"] * 50 + ["b"] * 30
    t = split_by_group(groups, 0.2, seed=3)
    assert t[:50].sum() == 10 and t[50:].sum() == 6
    assert np.array_equal(t, split_by_group(groups, 0.2, seed=3))
    assert not np.array_equal(t, split_by_group(groups, 0.2, seed=4))
    with pytest.raises(ValueError, match="test_fraction"):
        split_by_group(groups, 1.0)


def test_hf_image_dataset_columns_and_saved_folder(tmp_path: Path) -> None:
    datasets = pytest.importorskip("datasets")
    from recipes.vision.data import hf_image_dataset

    imgs = [Image.fromarray(np.full((8, 8, 3), 40 * i, dtype=np.uint8)) for i in range(6)]
    feats = datasets.Features({"img": datasets.Image(), "fine": datasets.ClassLabel(names=["x", "y", "z"])})
    ds = datasets.Dataset.from_dict({"img": imgs, "fine": [0, 1, 2, 0, 1, 2]}, features=feats)
    s = hf_image_dataset(ds, name="toy")
    assert s.classes == ["x", "y", "z"] and s.labels.tolist() == [0, 1, 2, 0, 1, 2]
    assert s.ids[5] == "toy:train:5" and np.asarray(s.load(5))[0, 0, 0] == 200
    ds.save_to_disk(str(tmp_path / "saved"))
    again = hf_image_dataset(tmp_path / "saved")
    assert again.labels.tolist() == s.labels.tolist() and again.fingerprint() == again.fingerprint()
    plain = datasets.Dataset.from_dict({"picture": imgs, "label": [0, 1, 0, 1, 0, 1]},
                                       features=datasets.Features({"picture": datasets.Image(),
                                                                   "label": datasets.Value("int64")}))
    assert hf_image_dataset(plain).classes == ["0", "1"]
    with pytest.raises(KeyError, match="need an image and a label column"):
        hf_image_dataset(plain, label_column="missing")


def test_digits_standin_has_six_disjoint_styled_domains() -> None:
    s = digits_domains(size=8)
    assert len(s) == 1797 and set(s.groups) == set(STANDIN_STYLES)
    assert len(set(i.split("/")[-1] for i in s.ids)) == 1797  # each digit in exactly one domain
    inv = np.array([np.asarray(s.images[i]).mean() for i in range(len(s)) if s.groups[i] == "inverted"]).mean()
    plain = np.array([np.asarray(s.images[i]).mean() for i in range(len(s)) if s.groups[i] == "plain"]).mean()
    assert inv > 2 * plain  # inverted digits are dark on light
    with pytest.raises(ValueError, match="unknown stand-in styles"):
        digits_domains(styles=("plain", "sepia"))


# ----------------------------------------------------------------------------- feature cache
def _arrays(n: int = 6, seed: int = 0) -> ImageSet:
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 255, (10, 10, 3), dtype=np.uint8) for _ in range(n)]
    return ImageSet(images, np.arange(n) % 2, [f"s{i}" for i in range(n)], ["g"] * n, ["a", "b"])


def test_feature_cache_hit_and_invalidation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real_build = features_mod.build_backbone
    monkeypatch.setattr(features_mod, "build_backbone", lambda spec: calls.append(spec) or real_build(spec))
    s = _arrays()
    f1 = extract_features(s, TINY, tmp_path, batch_size=4)
    assert f1.shape == (6, 512) and len(calls) == 1 and len(list(tmp_path.glob("*.pt"))) == 1
    f2 = extract_features(_arrays(), TINY, tmp_path)  # same data, same model: a hit
    assert len(calls) == 1 and torch.equal(f1, f2)
    changed = _arrays()
    changed.images[3] = changed.images[3].copy()
    changed.images[3][0, 0, 0] ^= 1  # one pixel
    assert cache_key(TINY, changed) != cache_key(TINY, s)
    f3 = extract_features(changed, TINY, tmp_path)
    assert len(calls) == 2 and torch.equal(f3[:3], f1[:3]) and not torch.equal(f3[3], f1[3])
    extract_features(s, BackboneSpec(name="resnet18", pretrained=False, image_size=24), tmp_path)
    assert len(calls) == 3 and len(list(tmp_path.glob("*.pt"))) == 3
    relabelled = _arrays()
    relabelled.ids[0] = "renamed"
    assert cache_key(TINY, relabelled) != cache_key(TINY, s)


def test_feature_cache_sees_file_changes(tmp_path: Path) -> None:
    _write_tree(tmp_path / "t", ["a", "b"], per_class=2)
    key = cache_key(TINY, image_folder(tmp_path / "t"))
    Image.fromarray(np.zeros((12, 12, 3), np.uint8)).save(tmp_path / "t" / "a" / "img_000.png")
    os.utime(tmp_path / "t" / "a" / "img_000.png", ns=(1, 1))
    assert cache_key(TINY, image_folder(tmp_path / "t")) != key


def test_backbones_by_name_are_frozen() -> None:
    m = features_mod.build_backbone(TINY)
    assert not m.training and not any(p.requires_grad for p in m.parameters())
    pytest.importorskip("timm")
    t = features_mod.build_backbone(BackboneSpec(name="timm:resnet10t", pretrained=False, image_size=16))
    assert t(torch.zeros(1, 3, 16, 16)).shape == (1, 512)


# ----------------------------------------------------------------------------- learners
def _blobs(n: int, shift: float, seed: int, flip: float = 0.0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    y = torch.randint(0, 3, (n,), generator=g)
    x = torch.randn(n, 8, generator=g) * 0.5
    x[torch.arange(n), y] += 2.0
    x[:, 3:] += shift
    if flip:
        bad = torch.rand(n, generator=g) < flip
        y = torch.where(bad, (y + 1) % 3, y)
    return {"features": x, "label": y}


@pytest.mark.parametrize("method", ["bc", "nbcu", "iswbc", "iswbc_paper", "dwbc"])
def test_run_method_learns_and_weights_the_union(method: str) -> None:
    cfg = TrainConfig(epochs=15, disc_epochs=15, batch_size=32, hidden_sizes=(32,), disc_hidden_sizes=(64,),
                      embedding_dim=8, accelerator="cpu", dwbc_update_every=1, estimator=TINY_ESTIMATOR)
    expert, supp, test = _blobs(60, 0.0, 0), _blobs(200, 3.0, 1, flip=0.5), _blobs(200, 0.0, 2)
    r = run_method(method, expert, supp, test, 3, cfg, seed=0)
    assert r.accuracy > 0.6
    if method.startswith("iswbc"):
        assert r.weights is not None and r.weights.shape == (260,)
    if method == "iswbc_paper":
        assert r.weights[:60].mean() > r.weights[60:].mean()  # the shifted, noisy source is distrusted
        assert r.metrics["weights/auc_expert_vs_supplementary"] > 0.7
    elif not method.startswith("iswbc"):
        assert r.weights is None
    again = run_method(method, expert, supp, test, 3, cfg, seed=0)
    assert again.accuracy == r.accuracy  # deterministic in the seed
    with pytest.raises(ValueError, match="unknown method 'demodice'"):
        run_method("demodice", expert, supp, test, 3, cfg, seed=0)


def test_iswbc_takes_the_named_estimator_and_its_row_says_so() -> None:
    from recipes.vision.report import accuracy_table
    from recipes.vision.train import _weighting_callback

    expert, supp = _blobs(40, 0.0, 0), _blobs(80, 3.0, 1)
    union = make_union(expert, supp)
    from lightning_iswbc.estimators import DISCRETE_DEFAULT, FitContext

    default = _weighting_callback("iswbc", expert, union, 3, TrainConfig(), seed=0)
    ctx = FitContext(union, expert=expert, input_key="features", target_key="label", target_embedding="onehot")
    assert default.estimator.choose(ctx) == DISCRETE_DEFAULT == "select"  # the callback's default for labels
    named = _weighting_callback("iswbc", expert, union, 3, TrainConfig(estimator="crossfit"), seed=0)
    assert named.estimator.name == "crossfit"
    paper = _weighting_callback("iswbc_paper", expert, union, 3, TrainConfig(batch_size=10, disc_epochs=2), seed=0)
    assert (paper.estimator.name, paper.schedule, paper.estimator.steps) == ("paper", "pretrain", 2 * 12)
    rows = [{"method": "iswbc", "trusted": "a", "accuracy": 0.5}]
    assert "ISW-BC, estimator `crossfit`" in accuracy_table(rows, ["a"], ["iswbc"], estimator="crossfit")
    assert "ISW-BC, default estimator" in accuracy_table(rows, ["a"], ["iswbc"])
    with pytest.raises(ValueError, match="run `--methods iswbc_paper` for it"):
        TrainConfig(estimator="paper")
    with pytest.raises(ValueError, match="unknown estimator 'bogus'"):
        TrainConfig(estimator="bogus")


def test_classifier_input_discriminator_finds_flipped_labels() -> None:
    from torchmetrics.functional.classification import binary_auroc

    expert, test = _blobs(60, 0.0, 0), _blobs(200, 0.0, 2)
    supp = _blobs(300, 0.0, 1)
    bad = torch.rand(300, generator=torch.Generator().manual_seed(5)) < 0.4
    supp["label"] = torch.where(bad, (supp["label"] + 1) % 3, supp["label"])
    cfg = TrainConfig(epochs=20, disc_epochs=10, batch_size=32, hidden_sizes=(32,), disc_hidden_sizes=(64,),
                      embedding_dim=8, accelerator="cpu", disc_input="classifier", refresh_every=5)
    r = run_method("iswbc_paper", expert, supp, test, 3, cfg, seed=0)
    assert r.weights is not None
    auc = float(binary_auroc(r.weights[60:], (~bad).long()))
    assert auc > 0.8, auc  # the weights rank correctly labelled images above flipped ones
    assert r.accuracy > 0.8
    with pytest.raises(ValueError, match="`disc_input` should be"):
        run_method("iswbc_paper", expert, supp, test, 3, TrainConfig(disc_input="pixels", accelerator="cpu"), seed=0)


# ----------------------------------------------------------------------------- commands
def _run(args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "2"}
    proc = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_benchmark_quick_on_the_standin_and_resume(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "bench"
    proc = _run(["recipes.vision.benchmark", "--quick", "--out", str(out), "--seeds", "0",
                 "--methods", "bc,nbcu,iswbc_paper", "--data-root", ""])
    assert "STAND-IN" in proc.stdout
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {(r["trusted"], r["method"]) for r in rows} == {(d, m) for d in ("plain", "inverted")
                                                            for m in ("bc", "nbcu", "iswbc_paper")}
    assert all(0.0 <= float(r["accuracy"]) <= 1.0 for r in rows)
    md = (out / "results.md").read_text()
    assert "NOT DomainNet" in md and "ISW-BC" in md and "90.86" in md  # ours beside the paper's Table 4
    assert "Mean weight per source domain, ISW-BC, paper's discriminator (rows" in md
    assert (out / "weight_histograms_iswbc_paper.png").stat().st_size > 1000
    assert len(list((out / "feature_cache").glob("*.pt"))) == 1
    from recipes.vision.benchmark import main, parse_args

    main(*parse_args(["--quick", "--out", str(out), "--seeds", "0", "--methods", "bc,nbcu,iswbc_paper"]))
    assert "0 runs to do, 6 done already" in capsys.readouterr().out  # every run was skipped
    assert_logged(out / "logs", "csv", "vision", ["plain_bc_s0"], ["test/accuracy"])
    assert_logged(out / "logs", "csv", "vision", ["inverted_iswbc_paper_s0"], ["test/accuracy", "weights/ess"])
    assert len(list(csv.DictReader((out / "results.csv").open()))) == len(rows)


def test_benchmark_report_has_a_weight_table_per_weighting_method(tmp_path: Path) -> None:
    from recipes.vision.benchmark import Config, write_report

    cfg = Config(data_root=None, out=tmp_path, seeds=(0,), train=TrainConfig(estimator="crossfit"))
    (tmp_path / "weights").mkdir()
    sources = np.array(["trusted"] * 4 + ["inverted"] * 4)
    for suffix, w in (("_iswbc_paper", [6.0] * 4 + [0.01] * 4), ("_iswbc", [1.5] * 4 + [0.5] * 4)):
        np.savez(tmp_path / "weights" / f"plain_seed0{suffix}.npz", weights=np.array(w), sources=sources)
    rows = [{"trusted": "plain", "method": m, "seed": 0, "accuracy": 0.5} for m in ("iswbc_paper", "iswbc")]
    md = write_report(cfg, "standin-digits", ["plain"], ["plain", "inverted"], rows)
    named = md.split("ISW-BC, estimator `crossfit` (rows")[1]
    assert "Mean weight per source domain, ISW-BC, paper's discriminator (rows" in md and "| plain | 6 | – | 0.01 |" in md
    assert "| plain | 1.5 | – | 0.5 |" in named  # the second method's weights, under its own name
    assert (tmp_path / "weight_histograms_iswbc_paper.png").is_file()
    assert (tmp_path / "weight_histograms_iswbc.png").is_file()


def test_benchmark_reads_a_domainnet_tree(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from recipes.vision.benchmark import main, parse_args

    for d in ("clipart", "real"):
        _write_tree(tmp_path / "dn" / d, list(PAPER_CLASSES), per_class=3, prefix=d)
    out = tmp_path / "out"
    main(*parse_args(["--data-root", str(tmp_path / "dn"), "--quick", "--no-pretrained", "--seeds", "0",
                     "--methods", "nbcu,iswbc_paper", "--out", str(out)]))
    assert "STAND-IN" not in capsys.readouterr().out
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {(r["dataset"], r["trusted"]) for r in rows} == {("domainnet", "clipart"), ("domainnet", "real")}
    assert {(r["n_trusted"], r["n_supplementary"], r["n_test"]) for r in rows} == {("24", "24", "6")}
    md = (out / "results.md").read_text()
    assert "NOT DomainNet" not in md and "| clipart | real | Avg |" in md


def test_noisy_labels_on_an_image_folder_writes_weights_csv(tmp_path: Path) -> None:
    _write_tree(tmp_path / "imgs", ["a", "b", "c"], per_class=30)
    out = tmp_path / "noisy"
    from recipes.vision.noisy_labels import main, parse_args

    # In-process (the benchmark test covers `python -m`): a second interpreter costs ~15 s of imports.
    main(*parse_args(["--image-folder", str(tmp_path / "imgs"), "--no-pretrained",
          "--image-size", "16", "--trusted-fraction", "0.2", "--noise-rate", "0.4", "--epochs", "3",
          "--disc-epochs", "2", "--seeds", "0", "--estimator", TINY_ESTIMATOR, "--out", str(out)]))
    rows = list(csv.DictReader((out / "weights.csv").open()))
    assert len(rows) == 72  # one row per training image: 90 less the 18 test images
    assert list(rows[0]) == ["id", "weight", "given_label", "prediction", "trusted", "corrupted", "true_label"]
    assert len({r["id"] for r in rows}) == 72 and all(r["id"].endswith(".png") for r in rows)
    assert sum(int(r["trusted"]) for r in rows) == 14
    assert {r["prediction"] for r in rows} <= {"0", "1", "2"}
    noisy = [r for r in rows if r["corrupted"] == "1"]
    assert noisy and all(r["given_label"] != r["true_label"] for r in noisy)
    assert all(r["given_label"] == r["true_label"] for r in rows if r["corrupted"] == "0")
    assert all(r["corrupted"] == "0" for r in rows if r["trusted"] == "1")
    assert "AUC clean vs noisy" in (out / "results.md").read_text()
    assert (out / "weight_histograms.png").is_file()
    with Image.open(out / "suspects.png") as im:  # the 32 lowest-weight supplementary images, 8 a row
        assert im.format == "PNG" and im.size[0] > 1000 and im.size[1] > 700


@pytest.mark.parametrize("logger", LOGGERS)
def test_noisy_labels_logs_every_run_and_its_config_round_trips(tmp_path: Path, monkeypatch, logger: str) -> None:
    needs(logger)
    monkeypatch.setenv("WANDB_MODE", "offline")
    _write_tree(tmp_path / "imgs", ["a", "b"], per_class=12)
    from recipes.vision.noisy_labels import main, parse_args

    def command(argv: list[str]) -> str:
        return main(*parse_args(argv))

    out = tmp_path / "noisy"
    command(["--image-folder", str(tmp_path / "imgs"), "--no-pretrained", "--image-size", "16", "--trusted-fraction",
             "0.3", "--noise-rate", "0.4", "--epochs", "2", "--disc-epochs", "1", "--seeds", "0", "--methods", "bc,iswbc",
             "--estimator", TINY_ESTIMATOR, "--no-progress", "--logger", logger, "--out", str(out)])  # fmt: skip
    assert_logged(out / "logs", logger, "noisy_labels", ["bc_s0", "iswbc_s0"], ["test/accuracy"])
    if logger == "csv":
        assert_logged(out / "logs", logger, "noisy_labels", ["iswbc_s0"], ["weights/ess"])
    if logger == "csv":
        assert_round_trip(command, out, tmp_path / "again")


def test_noisy_labels_trusted_list_and_errors(tmp_path: Path) -> None:
    from recipes.vision.noisy_labels import Config, load_images, make_split

    _write_tree(tmp_path / "imgs", ["a", "b"], per_class=10)
    listed = tmp_path / "trusted.txt"
    listed.write_text("\n".join(f"a/img_{i:03d}.png" for i in range(5)) + "\n")
    cfg = Config(out=tmp_path / "o", image_folder=tmp_path / "imgs", trusted_list=listed, test_fraction=0.2)
    _, images = load_images(cfg)
    is_test, is_trusted, labels, noisy = make_split(cfg, images)
    assert is_test.sum() == 1 and is_trusted.sum() == 4 and not (is_test & ~np.isin(np.arange(20), range(5))).any()
    assert not noisy.any() and np.array_equal(labels, images.labels)
    listed.write_text("nothing/here.png\n")
    with pytest.raises(ValueError, match="no id of .* matches an image id"):
        make_split(cfg, images)
    with pytest.raises(ValueError, match="noise_rate"):
        make_split(Config(out=tmp_path, noise_rate=1.5), images)
