"""Frozen backbone features, computed once in batches and cached on disk.

The paper's protocol (Appendix H.1.3): torchvision's ResNet-18 pretrained on ImageNet, the
final ``fc`` removed, eval mode, 224×224 inputs with ImageNet normalisation, a 512-d feature
per image. Any torchvision classification model (``"resnet50"``) or ``timm`` model
(``"timm:convnext_tiny"``) can stand in. The cache key hashes the backbone spec, the
preprocessing, the library versions and the data (:meth:`ImageSet.fingerprint`), so a
rerun is instant and a changed image, label set or model is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from recipes.vision.data import ImageSet

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class BackboneSpec:
    """Which frozen feature extractor, and how images reach it.

    Attributes:
        name: a torchvision model name (``"resnet18"``) or ``"timm:<model name>"``.
        pretrained: ImageNet weights (torchvision's ``DEFAULT``, or timm's), fetched the
            usual way and cached by torch hub / HF hub. ``False``: random init (offline).
        image_size: images are resized to ``image_size``×``image_size`` (paper: 224).
        init_seed: seed of the random init when ``pretrained`` is False.
    """

    name: str = "resnet18"
    pretrained: bool = True
    image_size: int = 224
    init_seed: int = 0


def build_backbone(spec: BackboneSpec) -> nn.Module:
    """The backbone in eval mode, classification head removed, gradients off."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec.init_seed)
        if spec.name.startswith("timm:"):
            import timm

            model = timm.create_model(spec.name[5:], pretrained=spec.pretrained, num_classes=0)
        else:
            import torchvision

            model = torchvision.models.get_model(spec.name, weights="DEFAULT" if spec.pretrained else None)
            for head in ("fc", "classifier", "heads", "head"):
                if hasattr(model, head):
                    setattr(model, head, nn.Identity())
                    break
            else:
                raise ValueError(f"don't know how to remove the head of torchvision model {spec.name!r}; "
                                 "use a 'timm:<name>' model (timm removes it with num_classes=0)")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def _transform(spec: BackboneSpec):  # noqa: ANN202 (a torchvision transform)
    from torchvision import transforms

    return transforms.Compose([
        transforms.Resize((spec.image_size, spec.image_size)),
        transforms.ToTensor(),
        transforms.Normalize(IMAGENET_MEAN, IMAGENET_STD),
    ])


class _Images(Dataset):
    def __init__(self, images: ImageSet, spec: BackboneSpec) -> None:
        self.images, self.tf = images, _transform(spec)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> Tensor:
        return self.tf(self.images.load(i))


def cache_key(spec: BackboneSpec, images: ImageSet) -> str:
    """Hash of (backbone spec, preprocessing, torch/torchvision/timm versions, data)."""
    import torchvision

    versions = {"torch": torch.__version__, "torchvision": torchvision.__version__}
    if spec.name.startswith("timm:"):
        import timm

        versions["timm"] = timm.__version__
    payload = json.dumps({"spec": asdict(spec), "mean": IMAGENET_MEAN, "std": IMAGENET_STD, "resize": "square",
                          "versions": versions, "data": images.fingerprint()}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def extract_features(images: ImageSet, spec: BackboneSpec, cache_dir: str | Path | None = None,
                     batch_size: int = 64, num_workers: int = 0, device: str | None = None,
                     progress: bool = False) -> Tensor:
    """``float32 [n, d]`` features of every image, from the cache when its key matches.

    Args:
        images: the images (see :mod:`recipes.vision.data`).
        spec: the backbone.
        cache_dir: where ``<key>.pt`` files live; ``None`` disables the cache.
        batch_size: images per forward pass.
        num_workers: DataLoader workers that decode and resize images.
        device: default: CUDA when available, else CPU.
        progress: print one line per 10 batches.
    """
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{cache_key(spec, images)}.pt"
        if path.is_file():
            return torch.load(path)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model = build_backbone(spec).to(dev)
    loader = DataLoader(_Images(images, spec), batch_size=batch_size, num_workers=num_workers)
    out = []
    with torch.inference_mode():
        for b, x in enumerate(loader):
            out.append(model(x.to(dev)).flatten(1).float().cpu())
            if progress and b % 10 == 0:
                print(f"  features: {min((b + 1) * batch_size, len(images))}/{len(images)} images", flush=True)
    feats = torch.cat(out)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        torch.save(feats, tmp)
        os.replace(tmp, path)  # atomic: an interrupted run never leaves a half-written cache entry
    return feats
