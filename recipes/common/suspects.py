"""The suspect labels of a noisy-label run: ``weights.csv`` and ``suspects.png``.

A weighting callback's lowest weights are the training samples it trusts least; with label
noise those are the labels to check first. Both noisy-label commands (``recipes.digits`` and
``recipes.vision.noisy_labels``) write the same two files from the same arrays, all in the
union's order (trusted samples first, as :func:`lightning_iswbc.make_union` lays them out):

- ``weights.csv``: one row per training sample, ``id, weight, given_label, prediction,
  trusted``, plus ``corrupted`` (and ``true_label``) where the corruption is known;
- ``suspects.png``: the ``count`` lowest-weight *supplementary* images, lowest first, each
  with its given label, the classifier's prediction and its weight, framed red where the
  label really was corrupted and green where it was right (no frame when that is unknown).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = ["lowest_weight_supplementary", "plot_suspects", "write_suspects", "write_weights_csv"]


def lowest_weight_supplementary(weight: Tensor, trusted: Tensor, count: int = 32, given_label: Tensor | None = None,
                                prediction: Tensor | None = None) -> Tensor:  # fmt: skip
    """Positions of the ``count`` lowest-weight supplementary samples, lowest first. Among equal
    weights (a threshold such as δ sets many to 0) those whose prediction differs from their
    given label come first, then by position."""
    supp = (~trusted.bool()).nonzero().squeeze(1)
    agrees = np.zeros(len(supp))
    if given_label is not None and prediction is not None:
        agrees = (prediction[supp] == given_label[supp]).numpy().astype(float)
    order = np.lexsort((np.arange(len(supp)), agrees, weight[supp].double().numpy()))  # last key sorts first
    return supp[torch.as_tensor(order[:count], dtype=torch.long)]


def write_weights_csv(path: Path, *, weight: Tensor, given_label: Tensor, prediction: Tensor | None, trusted: Tensor,
                      corrupted: Tensor | None = None, true_label: Tensor | None = None,
                      ids: Sequence[str] | None = None) -> Path:  # fmt: skip
    """Write one row per training sample (see the module docstring); ``ids`` default to the position.

    ``prediction=None`` (no classifier prediction kept, e.g. a resumed older run) leaves that
    column empty.
    """
    n = len(weight)
    for name, t in (("given_label", given_label), ("prediction", prediction), ("trusted", trusted),
                    ("corrupted", corrupted), ("true_label", true_label), ("ids", ids)):  # fmt: skip
        if t is not None and len(t) != n:
            raise ValueError(f"`{name}` should have one entry per sample ({n}), got {len(t)}")
    header = ["id", "weight", "given_label", "prediction", "trusted"]
    header += ["corrupted"] if corrupted is not None else []
    header += ["true_label"] if true_label is not None else []
    with open(path, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(header)
        for i in range(n):
            row = [ids[i] if ids is not None else i, f"{float(weight[i]):.6g}", int(given_label[i]),
                   "" if prediction is None else int(prediction[i]), int(trusted[i])]  # fmt: skip
            row += [int(corrupted[i])] if corrupted is not None else []
            row += [int(true_label[i])] if true_label is not None else []
            wr.writerow(row)
    return path


def _shown(img: np.ndarray) -> np.ndarray:
    """An image as matplotlib draws it: ``[H, W]`` or ``[H, W, 3]``, floats in [0, 1] or uint8."""
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):  # [C, H, W]
        img = np.moveaxis(img, 0, -1)
    if img.ndim == 3 and img.shape[-1] == 1:
        img = img[..., 0]
    return img


def plot_suspects(path: Path, image: Callable[[int], np.ndarray], *, weight: Tensor, given_label: Tensor,
                  prediction: Tensor | None, trusted: Tensor, corrupted: Tensor | None = None,
                  class_names: Sequence[str] | None = None, count: int = 32, cmap: str = "gray",
                  title: str = "") -> Path:  # fmt: skip
    """Draw the ``count`` lowest-weight supplementary images (see the module docstring).

    Args:
        path: the PNG to write.
        image: ``image(i)`` is sample ``i``'s picture (``[H, W]`` grey, drawn with ``cmap``,
            or ``[H, W, 3]`` colour; floats in [0, 1] or uint8). Only the drawn ones are read.
        weight, given_label, prediction, trusted, corrupted: per-sample, the union's order.
        class_names: label names for the captions (default: the label numbers).
        count: how many images.
        cmap: colour map of grey images (``"gray_r"``: dark ink on white).
        title: first part of the figure's title (the data set, the setting).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = lowest_weight_supplementary(weight, trusted, count, given_label, prediction)
    if len(order) == 0:
        raise ValueError("there are no supplementary samples to draw")

    def name(k: int) -> str:
        s = class_names[k] if class_names is not None else str(k)
        return s if len(s) <= 12 else s[:11] + "…"

    cols = min(8, len(order))
    rows = -(-len(order) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.45, rows * 1.95 + 0.5), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for rank, (ax, i) in enumerate(zip(axes.flat, order.tolist()), start=1):
        img = _shown(image(i))
        ax.imshow(img, cmap=cmap if img.ndim == 2 else None, interpolation="nearest",
                  **({"vmin": 0, "vmax": 1} if img.ndim == 2 and img.dtype.kind == "f" else {}))  # fmt: skip
        given = name(int(given_label[i]))
        lines = [f"#{rank}  w {float(weight[i]):.2g}", f"given: {given}"]
        if prediction is not None:
            pred = int(prediction[i])
            lines.append(f"pred: {name(pred)}" + (" ≠" if pred != int(given_label[i]) else ""))
        ax.set_title("\n".join(lines), fontsize=7.5, loc="left", linespacing=1.15)
        ax.axis("on")
        ax.set_xticks([])
        ax.set_yticks([])
        bad = None if corrupted is None else bool(corrupted[i])
        for spine in ax.spines.values():
            spine.set_color({True: "tab:red", False: "tab:green", None: "0.75"}[bad])
            spine.set_linewidth(3 if bad is not None else 1)
    head = f"{title}: the " if title else "The "
    head += f"{len(order)} lowest-weight supplementary images, lowest first"
    supp_w = weight[~trusted.bool()]
    last = float(weight[order[-1]])
    tied = int((supp_w <= last).sum())
    if tied > len(order):  # the cut falls inside a run of equal weights: say how many were left out
        what = "weight 0" if last == 0 else f"weight ≤ {last:.2g}"
        head += f"\n{tied} supplementary images have {what}" + (
            "; among equal weights, those whose prediction differs from the given label first" if prediction is not None else "")
    if corrupted is not None:
        hit = int(corrupted[order].sum())
        head += f"\n{hit} of {len(order)} really mislabelled (red frame); green: the given label was right"
    else:
        head += "\nlabels to check first (whether a label is wrong is not known here)"
    fig.suptitle(head, fontsize=9.5)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_suspects(csv_path: Path, png_path: Path, image: Callable[[int], np.ndarray], *, weight: Tensor,
                   given_label: Tensor, prediction: Tensor | None, trusted: Tensor, corrupted: Tensor | None = None,
                   true_label: Tensor | None = None, ids: Sequence[str] | None = None,
                   class_names: Sequence[str] | None = None, count: int = 32, cmap: str = "gray",
                   title: str = "") -> tuple[Path, Path]:  # fmt: skip
    """Both files: :func:`write_weights_csv` to ``csv_path``, :func:`plot_suspects` to ``png_path``."""
    write_weights_csv(csv_path, weight=weight, given_label=given_label, prediction=prediction, trusted=trusted,
                      corrupted=corrupted, true_label=true_label, ids=ids)  # fmt: skip
    plot_suspects(png_path, image, weight=weight, given_label=given_label, prediction=prediction, trusted=trusted,
                  corrupted=corrupted, class_names=class_names, count=count, cmap=cmap, title=title)  # fmt: skip
    return csv_path, png_path
