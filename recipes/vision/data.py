"""Image data for the vision recipe: DomainNet, any image folder, any Hugging Face image
dataset, and the offline stand-in (scikit-learn's digits rendered in six styles).

Every loader returns an :class:`ImageSet`: images (file paths, arrays or lazy rows), integer
labels, a stable id per image, and a *group* per image (the DomainNet domain, the stand-in
style, or the source folder). Which part is trusted is said afterwards, by group
(:func:`recipes.vision.benchmark`) or by id / fraction (:mod:`recipes.vision.noisy_labels`).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

DOMAINNET_DOMAINS = ("clipart", "infograph", "painting", "quickdraw", "real", "sketch")
"""The six DomainNet sub-datasets, in the column order of the paper's Table 4."""

PAPER_CLASSES = ("bird", "feather", "headphones", "ice_cream", "teapot", "tiger", "whale", "windmill",
                 "wine_glass", "zebra")
"""The 10 classes of the paper's DomainNet task (Section 6.3)."""

STANDIN_STYLES = ("plain", "inverted", "blurred", "noisy", "small", "tinted")
"""The stand-in's six "domains": digits drawn six ways (see :func:`digits_domains`)."""

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".gif", ".webp", ".tif", ".tiff")


@dataclass
class ImageSet:
    """Labelled images with ids and groups.

    Attributes:
        images: a sequence whose items are file paths, ``uint8`` arrays ``[H, W, 3]`` or
            PIL images (a lazy sequence is fine: Hugging Face rows are read on access).
        labels: ``int64 [n]``, indices into ``classes``.
        ids: one stable, unique string per image (relative path, HF row, stand-in index):
            the ``id`` column of ``weights.csv``.
        groups: one string per image: domain, style or source.
        classes: class names.
        fingerprint_hint: when set, the data part of the feature-cache key (e.g. a
            Hugging Face dataset fingerprint); otherwise it is computed from the images.
    """

    images: Sequence[Any]
    labels: np.ndarray
    ids: list[str]
    groups: list[str]
    classes: list[str]
    fingerprint_hint: str | None = None
    _fingerprint: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.labels = np.asarray(self.labels, dtype=np.int64)
        n = len(self.images)
        if not (len(self.labels) == len(self.ids) == len(self.groups) == n):
            raise ValueError(f"images, labels, ids and groups should have one entry each, got lengths "
                             f"{n}, {len(self.labels)}, {len(self.ids)}, {len(self.groups)}")
        if n == 0:
            raise ValueError("the image set is empty: check the folder / dataset and the class list")

    def __len__(self) -> int:
        return len(self.images)

    def load(self, i: int) -> Image.Image:
        """Image ``i`` as an RGB PIL image."""
        item = self.images[i]
        if isinstance(item, (str, os.PathLike)):
            with Image.open(item) as im:
                return im.convert("RGB")
        if isinstance(item, np.ndarray):
            return Image.fromarray(item).convert("RGB")
        return item.convert("RGB")

    def fingerprint(self) -> str:
        """A hash of the data: paths with size and mtime, or pixels, plus ids and labels.

        Part of the feature-cache key, so that a changed file or label set is recomputed.
        """
        if self._fingerprint is None:
            h = hashlib.sha256()
            h.update("\n".join(self.ids).encode())
            if self.fingerprint_hint is not None:
                h.update(self.fingerprint_hint.encode())
            else:
                for item in self.images:
                    if isinstance(item, (str, os.PathLike)):
                        st = os.stat(item)
                        h.update(f"{os.fspath(item)}|{st.st_size}|{st.st_mtime_ns}".encode())
                    else:
                        h.update(np.ascontiguousarray(np.asarray(item)).tobytes())
            self._fingerprint = h.hexdigest()[:16]
        return self._fingerprint

    def subset(self, idx: np.ndarray | Sequence[int]) -> ImageSet:
        idx = np.asarray(idx, dtype=np.int64)
        return ImageSet([self.images[int(i)] for i in idx], self.labels[idx], [self.ids[i] for i in idx],
                        [self.groups[i] for i in idx], self.classes)


def split_by_group(groups: Sequence[str], test_fraction: float = 0.2, seed: int = 0) -> np.ndarray:
    """The paper's 80/20 train/test split, drawn per group with a fixed seed.

    Returns:
        ``bool [n]``, True on test images. Each group keeps ``round(test_fraction * size)``
        test images, so every domain has its own test split.
    """
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"`test_fraction` should be in (0, 1), got {test_fraction}")
    groups = np.asarray(groups)
    is_test = np.zeros(len(groups), dtype=bool)
    for k, g in enumerate(sorted(set(groups.tolist()))):
        members = np.flatnonzero(groups == g)
        rng = np.random.default_rng([seed, k])
        n_test = int(round(test_fraction * len(members)))
        is_test[rng.permutation(members)[:n_test]] = True
    return is_test


# ----------------------------------------------------------------------------- folders
def _images_under(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())


def image_folder(root: str | Path, classes: Sequence[str] | None = None, group: str | None = None) -> ImageSet:
    """Any ``root/<class>/<image>`` tree (torchvision's ``ImageFolder`` layout).

    Args:
        root: the folder holding one sub-folder per class.
        classes: classes to keep, in label order (default: every sub-folder, sorted).
        group: the group of every image (default: the folder's name).

    Raises:
        FileNotFoundError: when ``root`` or a requested class folder is missing.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"image folder {root} does not exist")
    found = sorted(p.name for p in root.iterdir() if p.is_dir())
    classes = list(found if classes is None else classes)
    missing = [c for c in classes if c not in found]
    if missing:
        raise FileNotFoundError(f"class folders {missing} not found under {root} (found: {found[:20]})")
    images, labels, ids = [], [], []
    for y, c in enumerate(classes):
        for p in _images_under(root / c):
            images.append(str(p))
            labels.append(y)
            ids.append(p.relative_to(root).as_posix())
    if not images:
        raise ValueError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) under the class folders of {root}")
    return ImageSet(images, np.array(labels), ids, [group or root.name] * len(images), classes)


def is_domainnet(root: str | Path | None) -> bool:
    """True when ``root`` has at least one DomainNet domain folder."""
    return root is not None and any((Path(root) / d).is_dir() for d in DOMAINNET_DOMAINS)


def domainnet(root: str | Path, domains: Sequence[str] = DOMAINNET_DOMAINS,
              classes: Sequence[str] = PAPER_CLASSES) -> ImageSet:
    """DomainNet in its published layout: ``root/<domain>/<class>/<image>.jpg``.

    The ids are the paths of the published split lists (``clipart/bird/clipart_010_000001.jpg``);
    see :func:`domainnet_official_split` for the lists themselves. The paper draws its own
    80/20 split per domain (:func:`split_by_group`), which is what the benchmark uses.

    Raises:
        FileNotFoundError: when a domain or class folder is missing, saying which.
    """
    root = Path(root)
    missing = [d for d in domains if not (root / d).is_dir()]
    if missing:
        raise FileNotFoundError(f"DomainNet domains {missing} not found under {root}; expected "
                                f"{root}/<domain>/<class>/*.jpg for domains {list(DOMAINNET_DOMAINS)}")
    parts = []
    for d in domains:
        part = image_folder(root / d, classes=classes, group=d)
        part.ids = [f"{d}/{i}" for i in part.ids]
        parts.append(part)
    return ImageSet([x for p in parts for x in p.images], np.concatenate([p.labels for p in parts]),
                    [x for p in parts for x in p.ids], [x for p in parts for x in p.groups], list(classes))


def domainnet_official_split(root: str | Path, images: ImageSet) -> np.ndarray:
    """``bool [n]``, True on images listed in ``root/<domain>_test.txt`` (the published lists).

    Raises:
        FileNotFoundError: when a domain's ``_test.txt`` is missing.
    """
    test_ids: set[str] = set()
    for d in sorted(set(images.groups)):
        path = Path(root) / f"{d}_test.txt"
        if not path.is_file():
            raise FileNotFoundError(f"split list {path} not found (DomainNet ships <domain>_train.txt / _test.txt)")
        test_ids.update(line.split()[0] for line in path.read_text().splitlines() if line.strip())
    return np.array([i in test_ids for i in images.ids])


# ----------------------------------------------------------------------------- Hugging Face
class _HFColumn(Sequence):
    """A Hugging Face dataset's image column, read one row at a time."""

    def __init__(self, ds: Any, column: str, rows: np.ndarray) -> None:
        self.ds, self.column, self.rows = ds, column, rows

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]
        return self.ds[int(self.rows[i])][self.column]


def hf_image_dataset(dataset: Any, split: str = "train", image_column: str | None = None,
                     label_column: str | None = None, name: str | None = None) -> ImageSet:
    """Any Hugging Face ``datasets`` image dataset with a label column.

    Args:
        dataset: a ``datasets.Dataset``, or a name / local path for ``load_dataset`` (a
            folder written by ``save_to_disk`` is read with ``load_from_disk``).
        split: the split to read when ``dataset`` is a name or a ``DatasetDict``.
        image_column: default: the first column of feature type ``Image``.
        label_column: default: the first ``ClassLabel`` column, else ``"label"``.
        name: the dataset's name in ids (default: its builder name or path).

    Raises:
        KeyError: when no image or label column can be found, listing the columns.
    """
    import datasets

    tag = name or (str(dataset) if isinstance(dataset, (str, Path)) else getattr(dataset.info, "dataset_name", None)
                   or "hf")
    if isinstance(dataset, (str, Path)):
        path = Path(dataset)
        is_saved = path.is_dir() and any((path / f).exists() for f in ("dataset_info.json", "dataset_dict.json"))
        dataset = datasets.load_from_disk(str(path)) if is_saved else datasets.load_dataset(str(dataset))
    if isinstance(dataset, datasets.DatasetDict):
        if split not in dataset:
            raise KeyError(f"split {split!r} not in the dataset (splits: {list(dataset)})")
        dataset = dataset[split]
    feats = dataset.features
    if image_column is None:
        image_column = next((c for c, f in feats.items() if isinstance(f, datasets.Image)), None)
    if label_column is None:
        label_column = next((c for c, f in feats.items() if isinstance(f, datasets.ClassLabel)),
                            "label" if "label" in feats else None)
    if image_column not in feats or label_column not in feats:
        raise KeyError(f"need an image and a label column; got image_column={image_column!r}, "
                       f"label_column={label_column!r}, columns {list(feats)}")
    labels = np.asarray(dataset[label_column], dtype=np.int64)
    f = feats[label_column]
    classes = list(f.names) if isinstance(f, datasets.ClassLabel) else [str(c) for c in range(labels.max() + 1)]
    rows = np.arange(len(dataset))
    return ImageSet(_HFColumn(dataset, image_column, rows), labels, [f"{tag}:{split}:{r}" for r in rows],
                    [split] * len(rows), classes,
                    fingerprint_hint=f"{getattr(dataset, '_fingerprint', '')}|{image_column}|{label_column}")


# ----------------------------------------------------------------------------- stand-in
def _render(digit: np.ndarray, style: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """One 8×8 digit (values 0..16) drawn as a ``size``×``size`` RGB image in ``style``."""
    from PIL import ImageFilter

    gray = Image.fromarray((digit / 16.0 * 255).astype(np.uint8)).resize((size, size), Image.BILINEAR)
    if style == "small":  # half size at a random place: a shift in scale and position
        half = gray.resize((size // 2, size // 2), Image.BILINEAR)
        gray = Image.new("L", (size, size))
        gray.paste(half, tuple(int(v) for v in rng.integers(0, size - size // 2 + 1, size=2)))
    if style == "blurred":
        gray = gray.filter(ImageFilter.GaussianBlur(radius=size / 10))
    a = np.asarray(gray, dtype=np.float32) / 255.0
    if style == "inverted":
        a = 1.0 - a
    if style == "noisy":
        a = np.clip(a + rng.normal(0.0, 0.35, a.shape), 0.0, 1.0)
    rgb = np.repeat(a[..., None], 3, axis=2)
    if style == "tinted":  # coloured stroke on a coloured ground, both drawn per image
        fg, bg = rng.uniform(0.3, 1.0, 3), rng.uniform(0.0, 0.5, 3)
        rgb = a[..., None] * fg + (1.0 - a[..., None]) * bg
    return (rgb * 255).round().astype(np.uint8)


def digits_domains(size: int = 32, styles: Sequence[str] = STANDIN_STYLES, seed: int = 0,
                   per_domain: int | None = None) -> ImageSet:
    """The offline stand-in for DomainNet: scikit-learn's 1797 digits, split at random into
    ``len(styles)`` disjoint parts, each drawn in one style (its "domain").

    Not DomainNet: 10 digit classes, about 300 small images per domain, shifts made by hand
    (inversion, blur, noise, scale/position, colour). It exercises the same code path.
    ``per_domain`` keeps only the first that many digits of each part (smoke tests).
    """
    from sklearn.datasets import load_digits

    unknown = [s for s in styles if s not in STANDIN_STYLES]
    if unknown:
        raise ValueError(f"unknown stand-in styles {unknown}; choose from {list(STANDIN_STYLES)}")
    digits = load_digits()
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(digits.target))
    part = np.array_split(order, len(styles))
    images, labels, ids, groups = [], [], [], []
    for style, members in zip(styles, part):
        for i in np.sort(members)[:per_domain]:
            images.append(_render(digits.images[i], style, size, rng))
            labels.append(int(digits.target[i]))
            ids.append(f"digits/{style}/{i:04d}")
            groups.append(style)
    return ImageSet(images, np.array(labels), ids, groups, [str(d) for d in range(10)])
