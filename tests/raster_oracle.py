"""An independent, deliberately naive Gaussian compositor for tests: one pixel at a time, a
literal transcription of gsplat 1.4.0's CUDA forward kernel (tile membership, alpha rules, early
stop), fed by gsplat's own pure-torch projection and SH (`gsplat.cuda._torch_impl`)."""

from __future__ import annotations

import math

import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci, _spherical_harmonics


def gsplat_projection(means, quats, scales, viewmats, Ks, width, height, antialiased=False):
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    return _fully_fused_projection(means, covars, viewmats, Ks, width, height, calc_compensations=antialiased)


def naive_render(
    means, quats, scales, opacities, colors, viewmat, K, width, height, sh_degree=None, background=None, tile_size=16
):
    """RGB (+ expected depth as the last channel) and alpha images `[H, W, D+1]`, `[H, W]` of one camera."""
    radii, m2d, depths, conics, _ = gsplat_projection(means, quats, scales, viewmat[None], K[None], width, height)
    radii, m2d, depths, conics = radii[0], m2d[0], depths[0], conics[0]
    if sh_degree is not None:
        campos = torch.linalg.inv(viewmat)[:3, 3]
        colors = torch.clamp_min(_spherical_harmonics(sh_degree, means - campos, colors) + 0.5, 0.0)
    feats = torch.cat([colors, depths[:, None]], dim=-1)
    order = torch.sort(depths, stable=True).indices
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    image = torch.zeros(height, width, feats.shape[1], dtype=means.dtype)
    alpha_img = torch.zeros(height, width, dtype=means.dtype)
    for i in range(height):
        for j in range(width):
            t, acc = 1.0, torch.zeros(feats.shape[1], dtype=means.dtype)
            for g in order.tolist():
                r = float(radii[g])
                if r <= 0:
                    continue
                mx, my = float(m2d[g, 0]), float(m2d[g, 1])
                tx0 = min(max(0, math.floor(mx / tile_size - r / tile_size)), tiles_x)
                tx1 = min(max(0, math.ceil(mx / tile_size + r / tile_size)), tiles_x)
                ty0 = min(max(0, math.floor(my / tile_size - r / tile_size)), tiles_y)
                ty1 = min(max(0, math.ceil(my / tile_size + r / tile_size)), tiles_y)
                if not (tx0 <= j // tile_size < tx1 and ty0 <= i // tile_size < ty1):
                    continue
                dx, dy = mx - (j + 0.5), my - (i + 0.5)
                a, b, c = conics[g].tolist()
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                alpha = min(0.999, float(opacities[g]) * math.exp(-sigma))
                if sigma < 0 or alpha < 1.0 / 255.0:
                    continue
                if t * (1.0 - alpha) <= 1e-4:
                    break
                acc = acc + alpha * t * feats[g]
                t *= 1.0 - alpha
            alpha_img[i, j] = 1.0 - t
            if background is not None:
                acc[:-1] = acc[:-1] + t * background
            image[i, j] = acc
    image[..., -1] = image[..., -1] / alpha_img.clamp(min=1e-10)
    return image, alpha_img
