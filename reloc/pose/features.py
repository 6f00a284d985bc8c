"""Local features and matchers for the PnP baseline (issue #7), behind a small by-name interface.

Pixel convention: keypoints are continuous image coordinates with pixel centres at +0.5 (the centre
of pixel column i is x = i + 0.5), the convention of our intrinsics `K`. OpenCV puts pixel centres
at integer coordinates, so every OpenCV keypoint gets +0.5 here, once, at extraction.

The offline default is `"sift"`: OpenCV SIFT (opencv-python-headless >= 4.8) with RootSIFT
descriptors, mutual nearest neighbours and Lowe's ratio test, an honest classical baseline. Learned
extractors/matchers (SuperPoint + SuperGlue, ALIKED/DISK + LightGlue) can be registered later in
`MATCHERS` under their own names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import cv2
import numpy as np

# OpenCV keypoint (centre of pixel i at i) -> our convention (centre of pixel i at i + 0.5).
CV_TO_PIXEL_CENTRE = 0.5


@dataclass(frozen=True)
class Features:
    """Keypoints `[N, 2]` (x, y) float64 pixels, centres at +0.5; descriptors `[N, D]` float32."""

    keypoints: np.ndarray
    descriptors: np.ndarray


class Matcher(Protocol):
    """Extracts features from one image and matches two feature sets."""

    def extract(self, image: np.ndarray) -> Features:
        """Features of an image `[H, W, 3]` or `[H, W]`, float in [0, 1] or uint8."""
        ...

    def match(self, a: Features, b: Features) -> np.ndarray:
        """Index pairs `[M, 2]` int64: row (i, j) matches `a.keypoints[i]` with `b.keypoints[j]`."""
        ...


def to_gray_uint8(image: np.ndarray) -> np.ndarray:
    """`[H, W]` uint8 grey image from `[H, W, 3]` / `[H, W]`, float in [0, 1] or uint8."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise ValueError(f"expected an image [H, W, 3] or [H, W], got shape {np.shape(image)}")
    return img


@dataclass(frozen=True)
class SiftMatcher:
    """OpenCV SIFT + RootSIFT + mutual nearest neighbour + Lowe ratio test.

    `upscale` enlarges the image before detection (small renders have too few SIFT octaves);
    keypoints are mapped back to the original image's pixels.
    """

    max_keypoints: int = 4000
    ratio: float = 0.8
    upscale: float = 1.0
    contrast_threshold: float = 0.02

    def extract(self, image: np.ndarray) -> Features:
        gray = to_gray_uint8(image)
        if self.upscale != 1.0:
            h, w = gray.shape
            gray = cv2.resize(gray, (round(w * self.upscale), round(h * self.upscale)),
                              interpolation=cv2.INTER_CUBIC)  # fmt: skip
        # Without precise upscale, OpenCV's doubled base octave shifts keypoints by +0.25 px
        # (tests/test_pnp.py measures it); the flag exists since OpenCV 4.8.
        sift = cv2.SIFT_create(nfeatures=self.max_keypoints, contrastThreshold=self.contrast_threshold,
                               enable_precise_upscale=True)  # fmt: skip
        kps, desc = sift.detectAndCompute(gray, None)
        if desc is None or len(kps) == 0:
            return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
        # Resizing by s maps continuous coordinate x (centres at +0.5) to s * x, so convert to the
        # +0.5 convention in the resized image first, then divide by the scale.
        pts = (np.array([kp.pt for kp in kps], np.float64) + CV_TO_PIXEL_CENTRE) / self.upscale
        # RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, sqrt -> Hellinger kernel as L2.
        desc = desc.astype(np.float32)
        desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
        return Features(pts, desc)

    def match(self, a: Features, b: Features) -> np.ndarray:
        if len(a.descriptors) < 2 or len(b.descriptors) < 2:
            return np.zeros((0, 2), np.int64)
        # RootSIFT vectors are unit-L2, so squared distance = 2 - 2 * dot.
        d2 = np.maximum(2.0 - 2.0 * (a.descriptors @ b.descriptors.T), 0.0)
        nn_ab = np.argmin(d2, 1)
        nn_ba = np.argmin(d2, 0)
        i = np.arange(len(nn_ab))
        mutual = nn_ba[nn_ab] == i
        best2 = np.partition(d2, 1, axis=1)[:, :2]  # two smallest per row
        ratio_ok = np.sqrt(best2[:, 0]) < self.ratio * np.sqrt(best2[:, 1])
        keep = mutual & ratio_ok
        return np.stack([i[keep], nn_ab[keep]], 1).astype(np.int64)


MATCHERS: dict[str, Callable[..., Matcher]] = {"sift": SiftMatcher}


def make_matcher(name: str, **kwargs) -> Matcher:
    """The matcher registered as `name` (see `MATCHERS`), built with `kwargs`."""
    try:
        factory = MATCHERS[name]
    except KeyError:
        raise ValueError(f"unknown matcher {name!r}; available: {sorted(MATCHERS)} (learned matchers such as "
                         f"SuperPoint+SuperGlue or LightGlue are not bundled yet)") from None  # fmt: skip
    return factory(**kwargs)
