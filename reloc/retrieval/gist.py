"""`gist`: a weights-free global descriptor after Oliva & Torralba's GIST — the energy of a bank of
log-Gabor filters (4 scales × 8 orientations), averaged over a 4×4 grid of image cells, on a
locally contrast-normalised grey image. Captures the coarse layout of texture and edges."""

from __future__ import annotations

import numpy as np

from reloc.retrieval.descriptors import GlobalDescriptor


def _frequency_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Radial frequency (cycles per pixel) and angle of every FFT bin of an h×w image, [h, w] each."""
    fy, fx = np.meshgrid(np.fft.fftfreq(h), np.fft.fftfreq(w), indexing="ij")
    return np.hypot(fx, fy), np.arctan2(fy, fx)


def log_gabor_bank(h: int, w: int, scales: int, orientations: int) -> np.ndarray:
    """[scales·orientations, h, w] one-sided log-Gabor transfer functions: centre frequencies
    0.25, 0.125, … cycles/pixel (octave spacing), orientations evenly over π. One-sided in angle,
    so a filter's response is complex and its magnitude is the local energy (phase-invariant)."""
    radius, angle = _frequency_grid(h, w)
    radius[0, 0] = 1.0  # the DC bin: any value, its response is zeroed below
    bank = []
    for s in range(scales):
        f0 = 0.25 / 2**s
        radial = np.exp(-(np.log(radius / f0) ** 2) / (2 * np.log(0.55) ** 2))  # σ/f0 = 0.55: ~2 octaves
        for o in range(orientations):
            delta = np.angle(np.exp(1j * (angle - np.pi * o / orientations)))  # wrapped to (−π, π]
            bank.append(radial * np.exp(-(delta**2) / (2 * (np.pi / orientations / 1.2) ** 2)))
    bank = np.stack(bank)
    bank[:, 0, 0] = 0.0
    return bank


class Gist(GlobalDescriptor):
    name = "gist"

    def __init__(
        self,
        image_size: tuple[int, int] = (96, 128),
        scales: int = 4,
        orientations: int = 8,
        grid: int = 4,
        pad: int = 16,
    ):
        if image_size[0] % grid or image_size[1] % grid:
            raise ValueError(f"image size {image_size} is not divisible by the {grid}x{grid} grid")
        self.image_size, self.grid, self.pad = image_size, grid, pad
        self.scales, self.orientations = scales, orientations
        self.dim = scales * orientations * grid * grid
        h, w = image_size[0] + 2 * pad, image_size[1] + 2 * pad
        self.bank = log_gabor_bank(h, w, scales, orientations)
        radius, _ = _frequency_grid(h, w)
        self.lowpass = np.exp(-((radius / 0.04) ** 2))  # Gaussian, σ ≈ 4 px: the local mean and contrast

    def settings(self) -> dict:
        return {**super().settings(), "scales": self.scales, "orientations": self.orientations, "grid": self.grid}

    def _normalise_contrast(self, grey: np.ndarray) -> np.ndarray:
        """[B, h, w] padded log-intensity → zero local mean, unit local contrast (lighting-robust)."""
        smooth = lambda x: np.real(np.fft.ifft2(np.fft.fft2(x) * self.lowpass))
        high = grey - smooth(grey)
        return high / (0.2 + np.sqrt(np.abs(smooth(high**2))))

    def describe_batch(self, images: np.ndarray) -> np.ndarray:
        p, g = self.pad, self.grid
        grey = np.log1p(images.astype(np.float64).mean(axis=-1))  # [B, H, W]
        grey = np.pad(grey, ((0, 0), (p, p), (p, p)), mode="symmetric")  # no wrap-around edges in the FFT
        spectrum = np.fft.fft2(self._normalise_contrast(grey))[:, None]  # [B, 1, h, w]
        energy = np.abs(np.fft.ifft2(spectrum * self.bank))[:, :, p:-p, p:-p]  # [B, F, H, W]
        B, F, H, W = energy.shape
        cells = energy.reshape(B, F, g, H // g, g, W // g).mean(axis=(3, 5)).reshape(B, -1)
        return (cells / np.linalg.norm(cells, axis=1, keepdims=True)).astype(np.float32)
