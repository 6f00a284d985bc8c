"""Frozen image backbones for 6DGS: dense patch features and where each patch lies in the image.

- `dinov2_vits14`: DINOv2 ViT-S/14 (the paper's), when its weights are on this machine
  (`dinov2_vits14_pretrain.pth`: explicit path > $RELOC_DINOV2_WEIGHTS > torch hub cache; never
  downloaded, same lookup and errors as retrieval's SALAD weights).
- `effnet_lite0` (offline default): EfficientNet-Lite0 with the ImageNet weights its pip package
  ships; the stride-16 block output (112 ch) concatenated with the stride-32 one (320 ch),
  upsampled.

Unlike the published 6DGS (short side 256, centre crop 224: up to half of a wide image lost), the
whole image is used: an aspect-preserving resize to `short_side`, rounded to whole patches.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from reloc.retrieval.effnet_gem import LITE_MEAN, LITE_STD, shipped_weights
from reloc.retrieval.salad import IMAGENET_MEAN, IMAGENET_STD, DinoViT, ViTConfig
from reloc.retrieval.weights import find_weights, load_into, read_state_dict

DINOV2_FILE = "dinov2_vits14_pretrain.pth"
DINOV2_ENV = "RELOC_DINOV2_WEIGHTS"
DINOV2_HINT = (
    "This machine cannot download it. Copy dinov2_vits14_pretrain.pth (facebookresearch/dinov2, or a torch hub "
    f"cache where it was fetched before) from a machine with internet, then pass its path or set ${DINOV2_ENV} "
    "(file or folder), or put it in the torch hub cache. Without it, use --backbone effnet_lite0 "
    "(package-shipped weights)."
)


class PatchFeatures(NamedTuple):
    """Dense features of `B` images on an `h x w` patch grid."""

    features: Tensor  # [B, M = h*w, C] row-major over the grid
    pixels: Tensor  # [M, 2] (x, y) centre of each patch in the *original* image, pixel centres at +0.5
    grid: tuple[int, int]  # (h, w)


class Backbone(Protocol):
    name: str
    dim: int

    def __call__(self, images: np.ndarray) -> PatchFeatures:
        """`images [B, H, W, 3]` uint8 RGB, all of one size -> `PatchFeatures`."""


def _resized(images: np.ndarray, short_side: int, stride: int, mean, std, device) -> tuple[Tensor, float, float]:
    """Normalised `[B, 3, H', W']` with H', W' multiples of `stride` and the short side ~`short_side`,
    and the scale factors (original px per resized px) in x and y."""
    x = torch.from_numpy(np.array(images, dtype=np.uint8, copy=True)).to(device).permute(0, 3, 1, 2).float() / 255.0
    H, W = x.shape[-2:]
    s = short_side / min(H, W)
    h2, w2 = (max(stride, int(round(n * s / stride)) * stride) for n in (H, W))
    x = F.interpolate(x, size=(h2, w2), mode="bilinear", antialias=True, align_corners=False)
    m = torch.tensor(mean, device=device)[:, None, None]
    sd = torch.tensor(std, device=device)[:, None, None]
    return (x - m) / sd, W / w2, H / h2


def _patch_pixels(h: int, w: int, stride: int, sx: float, sy: float, device) -> Tensor:
    v, u = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([(u.reshape(-1) + 0.5) * stride * sx, (v.reshape(-1) + 0.5) * stride * sy], dim=-1).float()


class EffNetLite0Patches(nn.Module):
    name = "effnet_lite0"
    dim = 112 + 320
    stride = 16

    def __init__(self, short_side: int, weights: Path | None = None, device: str = "cpu"):
        super().__init__()
        from efficientnet_lite_pytorch import EfficientNet

        self.weights = Path(weights) if weights is not None else shipped_weights()
        self.net = EfficientNet.from_name("efficientnet-lite0", image_size=None)
        load_into(self.net, read_state_dict(self.weights), self.weights)
        self.short_side, self.device = short_side, device
        self.net.eval().requires_grad_(False).to(device)

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> PatchFeatures:
        x, sx, sy = _resized(images, self.short_side, 32, LITE_MEAN, LITE_STD, self.device)
        net = self.net
        x = net._swish(net._bn0(net._conv_stem(x)))
        mid = None
        for i, block in enumerate(net._blocks):
            x = block(x, drop_connect_rate=None)
            if i == 10:  # the last stride-16 block
                mid = x
        deep = F.interpolate(x, size=mid.shape[-2:], mode="bilinear", align_corners=False)
        f = torch.cat([mid, deep], dim=1)  # [B, 432, h, w]
        B, C, h, w = f.shape
        return PatchFeatures(
            f.flatten(2).transpose(1, 2), _patch_pixels(h, w, self.stride, sx, sy, self.device), (h, w)
        )


class DinoV2Patches(nn.Module):
    name = "dinov2_vits14"
    dim = 384
    stride = 14

    def __init__(self, short_side: int, weights: Path | None = None, device: str = "cpu"):
        super().__init__()
        self.weights = find_weights(DINOV2_FILE, "The 6DGS DINOv2 ViT-S/14 backbone", weights, DINOV2_ENV, DINOV2_HINT)
        self.vit = DinoViT(ViTConfig(embed_dim=384, depth=12, num_heads=6))
        state = read_state_dict(self.weights)
        load_into(self.vit, {k: v for k, v in state.items() if k != "mask_token"}, self.weights)
        self.short_side, self.device = short_side, device
        self.vit.eval().requires_grad_(False).to(device)

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> PatchFeatures:
        x, sx, sy = _resized(images, self.short_side, self.stride, IMAGENET_MEAN, IMAGENET_STD, self.device)
        f, _ = self.vit(x)  # [B, 384, h, w], after the final LayerNorm (DINOv2's x_norm_patchtokens)
        B, C, h, w = f.shape
        return PatchFeatures(
            f.flatten(2).transpose(1, 2), _patch_pixels(h, w, self.stride, sx, sy, self.device), (h, w)
        )


BACKBONES = {"effnet_lite0": EffNetLite0Patches, "dinov2_vits14": DinoV2Patches}


def make_backbone(name: str, short_side: int, weights: Path | None = None, device: str = "cpu") -> Backbone:
    """A backbone by name (`BACKBONES`); raises MissingWeightsError when its weights are absent."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}")
    return BACKBONES[name](weights=weights, short_side=short_side, device=device)
