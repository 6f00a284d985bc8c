"""Hole filling of filtered MVS depth by local planes.

A plane seen by a pinhole camera has an inverse depth that is affine in the pixel coordinates,
`1/z = a + b (u - u0) + c (v - v0)`. A missing pixel gets the inverse depth of that fit to the
depths around it (a square window) when the window holds enough of them, spread over at least
three of its four quarters (a pass then reaches at most the window's half-size past the data),
and when they lie on a plane: the fit's RMS residual, relative to the fitted inverse depth, must be
small. Depth edges (a boulder in front of the ground) leave residuals far above that and stay
unfilled. Why: the plane sweep leaves the near ground, which the sources behind a forward-moving
camera see at twice the distance, sparse; it is smooth terrain that a plane describes well.

All window sums come from integral images, so the cost is a few passes over the image whatever
the window size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FillConfig:
    radius: float = 0.06
    """Half-size of the square window, as a share of the depth map's shorter side (7 px at 160x120)."""
    min_support: float = 0.25
    """Share of the window's pixels that must hold a depth."""
    min_quadrant_support: float = 0.05
    """Share of each quarter of the window (above-left, above-right, below-left, below-right of
    the pixel) that must hold a depth: the pixel is surrounded, not at the edge of the data."""
    min_quadrants: int = 3
    """Quarters that must pass `min_quadrant_support`: 4 fills only surrounded holes; 3 also
    fills along concave or ragged edges of the data (a pass then reaches at most the window's
    half-size past them). On `small`, 3 fills 62 % of the ground truth against 56 % with 4, at
    the same AbsRel (docs/results.md, "MVS priors")."""
    max_residual: float = 0.04
    """RMS residual of the plane fit in inverse depth, relative to the fitted inverse depth."""
    passes: int = 3
    """Fill passes; each fits its planes to the depths of the one before."""


def _integral(values: np.ndarray) -> np.ndarray:
    """Integral image `[H + 1, W + 1, K]` of `values [H, W, K]`."""
    h, w, k = values.shape
    integral = np.zeros((h + 1, w + 1, k))
    integral[1:, 1:] = values.cumsum(0).cumsum(1)
    return integral


def _box_sums(integral: np.ndarray, x0: np.ndarray, x1: np.ndarray, y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """Sums over the boxes `[y0, y1) x [x0, x1)` (index arrays `[M]`) from an `_integral` → `[M, K]`."""
    return integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]


def fill_holes(depth: np.ndarray, config: FillConfig = FillConfig()) -> np.ndarray:
    """Fill the holes of a z-depth map by local plane fits, `config.passes` times.

    Args:
        depth: `[H, W]` z-depth in metres, 0 (or non-finite) where missing.
        config: window, support and planarity thresholds.

    Returns:
        `[H, W]` float32 depth: `depth` where it had a value, the fitted depth at the holes that
        pass every test, 0 elsewhere.
    """
    out = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    radius = max(1, round(config.radius * min(out.shape)))
    for _ in range(config.passes):
        out = _fill_pass(out, radius, config)
    return out


def _fill_pass(depth: np.ndarray, r: int, config: FillConfig) -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    holes_y, holes_x = np.nonzero(~valid)
    out = np.where(valid, depth, 0.0).astype(np.float32)
    if not len(holes_y) or not valid.any():
        return out
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    q = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    m = valid.astype(np.float64)
    # Sums of 1, u, v, uu, uv, vv, q, uq, vq, qq over valid pixels.
    fields = np.stack([m, m * u, m * v, m * u * u, m * u * v, m * v * v, q, q * u, q * v, q * q], axis=-1)
    x0, x1 = np.clip(holes_x - r, 0, w), np.clip(holes_x + r + 1, 0, w)
    y0, y1 = np.clip(holes_y - r, 0, h), np.clip(holes_y + r + 1, 0, h)
    integral = _integral(fields)
    n, su, sv, suu, suv, svv, sq, suq, svq, sqq = _box_sums(integral, x0, x1, y0, y1).T
    count = integral[..., :1]  # the valid-pixel channel
    quads = [
        _box_sums(count, a0, a1, b0, b1)[:, 0]
        for (a0, a1) in ((x0, holes_x + 1), (holes_x, x1))
        for (b0, b1) in ((y0, holes_y + 1), (holes_y, y1))
    ]
    full = (2 * r + 1) ** 2
    supported = sum((c >= config.min_quadrant_support * (r + 1) ** 2).astype(int) for c in quads)
    ok = (n >= config.min_support * full) & (supported >= config.min_quadrants)
    # Moments about the hole pixel, so the 3x3 system is well scaled.
    uc, vc = holes_x.astype(np.float64), holes_y.astype(np.float64)
    du, dv = su - n * uc, sv - n * vc
    duu = suu - 2 * uc * su + n * uc * uc
    dvv = svv - 2 * vc * sv + n * vc * vc
    duv = suv - uc * sv - vc * su + n * uc * vc
    duq, dvq = suq - uc * sq, svq - vc * sq
    idx = np.nonzero(ok)[0]
    if not len(idx):
        return out
    M = np.stack([np.stack([n, du, dv], -1), np.stack([du, duu, duv], -1), np.stack([dv, duv, dvv], -1)], -2)[idx]
    b = np.stack([sq, duq, dvq], -1)[idx]
    well_posed = np.linalg.det(M) > 1e-9 * n[idx] ** 3
    beta = np.zeros_like(b)
    beta[well_posed] = np.linalg.solve(M[well_posed], b[well_posed][..., None])[..., 0]
    q0 = beta[:, 0]
    rss = np.maximum(sqq[idx] - (beta * b).sum(-1), 0.0)
    rms = np.sqrt(rss / n[idx])
    accept = well_posed & (q0 > 0) & (rms <= config.max_residual * np.abs(q0))
    sel = idx[accept]
    out[holes_y[sel], holes_x[sel]] = (1.0 / q0[accept]).astype(np.float32)
    return out
