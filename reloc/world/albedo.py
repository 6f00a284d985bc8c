"""Surface albedo from real imagery draped over the terrain at documented (artificial) scales:

- low frequency: a lunar albedo map — Stellarium's `moon_4k.jpg` (USGS/Clementine, public domain)
  when installed, else scikit-image's `moon.png` — stretched over `low_tile` metres;
- mid frequency: scikit-image's `moon.png` (a lunar surface close-up) tiled every `mid_tile` metres;
- high frequency: scikit-image's CC0 `gravel.png`, tiled every `gravel_tile` metres.

Mid and high layers are mip-mapped (2x2 box pyramids, trilinear lookup) so that distant ground is
filtered rather than aliased, the same from every viewpoint. Real patterns at rover scale they
never had: the manifest and docs say so.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

STELLARIUM_MOON = Path("/usr/share/stellarium/textures/moon_4k.jpg")


@dataclass(frozen=True)
class AlbedoConfig:
    low_tile: float = 400.0  # metres covered by the whole lunar albedo map
    mid_tile: float = 25.0  # metres per repetition of the lunar close-up
    gravel_tile: float = 2.0  # metres per repetition of the gravel texture
    mean_albedo: float = 0.15  # lunar-like normal albedo (0.08-0.25 typical)
    albedo_clip: tuple[float, float] = (0.04, 0.45)
    # Log-albedo contrast of each layer (std-dev of the log per unit-std texture value).
    low_contrast: float = 0.2
    mid_contrast: float = 0.25
    gravel_contrast: float = 0.35


def _standardise(img: np.ndarray) -> np.ndarray:
    """Zero mean, unit standard deviation."""
    img = img.astype(np.float64)
    return (img - img.mean()) / max(img.std(), 1e-9)


class _MipTexture:
    """A tileable texture covering `tile` metres, sampled with trilinear mip-mapping."""

    def __init__(self, image: np.ndarray, tile: float):
        self.tile = tile
        self.levels = [_standardise(image)]
        while min(self.levels[-1].shape) >= 8:
            t = self.levels[-1]
            self.levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))

    def __call__(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        texel = self.tile / self.levels[0].shape[0]
        level = np.clip(np.log2(np.maximum(footprint / texel, 1.0)), 0.0, len(self.levels) - 1.0)
        lo = np.floor(level).astype(int)
        frac = level - lo
        out = np.zeros(np.shape(x))
        for lv in np.unique(lo):
            sel = lo == lv
            a = self._sample(lv, x[sel], y[sel])
            b = self._sample(min(lv + 1, len(self.levels) - 1), x[sel], y[sel])
            out[sel] = (1.0 - frac[sel]) * a + frac[sel] * b
        return out

    def _sample(self, level: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        tex = self.levels[level]
        s = tex.shape[0] / self.tile
        # Texel centres sit at (k + 0.5) / s metres.
        return ndimage.map_coordinates(tex, [y * s - 0.5, x * s - 0.5], order=1, mode="grid-wrap")


class Albedo:
    """`albedo(x, y, footprint)`: albedo at world points, filtered to `footprint` metres per sample."""

    def __init__(self, cfg: AlbedoConfig):
        import skimage.data

        self.cfg = cfg
        close_up = skimage.data.moon()
        if STELLARIUM_MOON.is_file():
            from PIL import Image

            low = np.asarray(Image.open(STELLARIUM_MOON).convert("L"))
            self.low_source = f"{STELLARIUM_MOON} (Stellarium; USGS Astrogeology / Clementine, public domain)"
        else:
            low = close_up
            self.low_source = "scikit-image data.moon() (lunar surface close-up, 512x512)"
        self.low = _standardise(low)
        self.mid = _MipTexture(close_up, cfg.mid_tile)
        self.high = _MipTexture(skimage.data.gravel(), cfg.gravel_tile)

    def __call__(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        n = self.low.shape
        low = ndimage.map_coordinates(
            self.low, [(y / cfg.low_tile) * n[0] % n[0], (x / cfg.low_tile) * n[1] % n[1]], order=1, mode="grid-wrap"
        )
        log_a = cfg.low_contrast * low + cfg.mid_contrast * self.mid(x, y, footprint)
        log_a = log_a + cfg.gravel_contrast * self.high(x, y, footprint)
        return np.clip(cfg.mean_albedo * np.exp(log_a), *cfg.albedo_clip)

    def sources(self) -> dict:
        return {
            "low_frequency": self.low_source,
            "low_tile_m": self.cfg.low_tile,
            "mid_frequency": "scikit-image data.moon() (lunar surface close-up, 512x512)",
            "mid_tile_m": self.cfg.mid_tile,
            "high_frequency": "scikit-image data.gravel() (CC0 Textures Gravel04, 512x512)",
            "gravel_tile_m": self.cfg.gravel_tile,
            "mean_albedo": self.cfg.mean_albedo,
            "log_contrast": {
                "low": self.cfg.low_contrast,
                "mid": self.cfg.mid_contrast,
                "high": self.cfg.gravel_contrast,
            },
        }
