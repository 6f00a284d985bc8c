"""Global image descriptors selectable by name: one unit vector per image, compared by inner
product (= cosine). Every descriptor resizes images to its own fixed (height, width) first.

| name           | what                                                      | dim  | weights                        |
|----------------|-----------------------------------------------------------|------|--------------------------------|
| `salad`        | DINOv2 ViT-B/14 + SALAD at 322×322 (the paper's retrieval) | 8448 | `dino_salad.ckpt`, user-given  |
| `effnet_gem`   | EfficientNet-Lite0 (ImageNet) features, GeM-pooled         | 1280 | shipped in a pip package       |
| `effnet_salad` | those features + a SALAD head adapted to the map           | 576  | `reloc-index --adapt` trains it |
| `gist`         | Gabor-energy grid (GIST), weights-free                     | 512  | none                           |
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from PIL import Image
from rich.progress import Progress

DescriptorName = Literal["salad", "effnet_gem", "effnet_salad", "gist"]
DEFAULT_DESCRIPTOR: DescriptorName = "effnet_gem"


class GlobalDescriptor(ABC):
    name: str
    dim: int
    image_size: tuple[int, int]  # (height, width) every image is resized to

    def settings(self) -> dict:
        """What an index records about how its descriptors were made (meta.json)."""
        return {"descriptor": self.name, "dim": self.dim, "image_size": list(self.image_size)}

    @abstractmethod
    def describe_batch(self, images: np.ndarray) -> np.ndarray:
        """uint8 [B, H, W, 3] RGB images at `image_size` → float32 [B, dim], unit L2 norm."""

    def describe(self, paths: Sequence[Path], batch_size: int = 16, progress: Progress | None = None) -> np.ndarray:
        """float32 [N, dim] unit descriptors of the image files `paths`, in order."""
        out = np.zeros((len(paths), self.dim), dtype=np.float32)
        task = progress.add_task(f"{self.name} descriptors", total=len(paths)) if progress else None
        for start in range(0, len(paths), batch_size):
            batch = paths[start : start + batch_size]
            out[start : start + len(batch)] = self.describe_batch(load_images(batch, self.image_size))
            if progress:
                progress.advance(task, len(batch))
        return out


def read_rgb(path: Path, size: tuple[int, int] | None = None, max_side: int = 0) -> np.ndarray:
    """uint8 `[H, W, 3]`: the file read as RGB, resized bilinearly (antialiased when shrinking, as
    torchvision's Resize on PIL images) to `size = (H, W)`, or shrunk to a longest side of
    `max_side` when larger; an unreadable file is named in the error."""
    try:
        with Image.open(path) as img:
            img = img.convert("RGB")
            if size is not None:
                img = img.resize((size[1], size[0]), Image.BILINEAR)
            elif max_side and max(img.size) > max_side:
                scale = max_side / max(img.size)
                img = img.resize((round(img.width * scale), round(img.height * scale)), Image.BILINEAR)
            return np.array(img)
    except (OSError, ValueError) as err:
        raise ValueError(f"image {path} cannot be read ({err})") from err


def load_images(paths: Sequence[Path], size: tuple[int, int]) -> np.ndarray:
    """uint8 [B, H, W, 3]: each file as `read_rgb` gives it at size = (H, W)."""
    return np.stack([read_rgb(path, size) for path in paths])


def to_tensor(images: np.ndarray, mean: Sequence[float], std: Sequence[float], device: str) -> torch.Tensor:
    """uint8 [B, H, W, 3] → float32 [B, 3, H, W], (x/255 − mean) / std per channel."""
    x = torch.from_numpy(images).to(device).permute(0, 3, 1, 2).float() / 255.0
    return (x - torch.tensor(mean, device=device)[:, None, None]) / torch.tensor(std, device=device)[:, None, None]


def _salad(weights: Path | None, device: str) -> GlobalDescriptor:
    from reloc.retrieval.salad_descriptor import SaladDescriptor

    return SaladDescriptor.from_weights(weights, device)


def _effnet_gem(weights: Path | None, device: str) -> GlobalDescriptor:
    from reloc.retrieval.effnet_gem import EffNetGeM

    return EffNetGeM(weights, device)


def _effnet_salad(weights: Path | None, device: str) -> GlobalDescriptor:
    from reloc.retrieval.adapt import EffNetSalad

    return EffNetSalad(weights, device)


def _gist(weights: Path | None, device: str) -> GlobalDescriptor:
    from reloc.retrieval.gist import Gist

    if weights is not None:
        raise ValueError("the gist descriptor is weights-free; do not pass --weights")
    return Gist()


# Each builder takes (weights path or None, torch device); heavy imports happen only when chosen.
DESCRIPTORS: dict[DescriptorName, Callable[[Path | None, str], GlobalDescriptor]] = {
    "salad": _salad,
    "effnet_gem": _effnet_gem,
    "effnet_salad": _effnet_salad,
    "gist": _gist,
}


def make_descriptor(name: str, weights: Path | None = None, device: str = "cpu") -> GlobalDescriptor:
    """The descriptor registered as `name`; `weights` overrides where its weights come from."""
    if name not in DESCRIPTORS:
        raise ValueError(f"unknown descriptor {name!r}; choose one of {sorted(DESCRIPTORS)}")
    return DESCRIPTORS[name](weights, device)
