"""Real spherical harmonics up to degree 4 in gsplat's (and the 3DGS reference code's) convention."""

from __future__ import annotations

import torch
from torch import Tensor

_C0 = 0.28209479177387814


def sh_bases(degree: int, dirs: Tensor) -> Tensor:
    """SH basis values `[..., (degree+1)^2]` at unit directions `dirs [..., 3]` (Sloan's ordering and signs)."""
    if not 0 <= degree <= 4:
        raise ValueError(f"sh_degree must be in [0, 4], got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree >= 1:
        out += [-0.48860251190292 * y, 0.48860251190292 * z, -0.48860251190292 * x]
    if degree >= 2:
        z2 = z * z
        c1, s1 = x * x - y * y, 2 * x * y
        out += [
            0.5462742152960395 * s1,
            -1.092548430592079 * z * y,
            0.9461746957575601 * z2 - 0.3153915652525201,
            -1.092548430592079 * z * x,
            0.5462742152960395 * c1,
        ]
    if degree >= 3:
        tmp_c = -2.285228997322329 * z2 + 0.4570457994644658
        c2, s2 = x * c1 - y * s1, x * s1 + y * c1
        out += [
            -0.5900435899266435 * s2,
            1.445305721320277 * z * s1,
            tmp_c * y,
            z * (1.865881662950577 * z2 - 1.119528997770346),
            tmp_c * x,
            1.445305721320277 * z * c1,
            -0.5900435899266435 * c2,
        ]
    if degree >= 4:
        tmp_d = z * (-4.683325804901025 * z2 + 2.007139630671868)
        tmp_c = 3.31161143515146 * z2 - 0.47308734787878
        c3, s3 = x * c2 - y * s2, x * s2 + y * c2
        out += [
            0.6258357354491763 * s3,
            -1.770130769779931 * z * s2,
            tmp_c * s1,
            tmp_d * y,
            1.984313483298443 * z2 * (1.865881662950577 * z2 - 1.119528997770346)
            - 1.006230589874905 * (0.9461746957575601 * z2 - 0.3153915652525201),
            tmp_d * x,
            tmp_c * c1,
            -1.770130769779931 * z * c2,
            0.6258357354491763 * c3,
        ]
    return torch.stack(out, dim=-1)


def sh_to_rgb(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Colours `[..., 3]` from SH coefficients `coeffs [..., K, 3]` seen along `dirs [..., 3]`
    (from the camera centre to the Gaussian, any length), using the first `(degree+1)^2` bases.

    As gsplat's `rasterization`: `max(sum_k basis_k * coeff_k + 0.5, 0)`.
    """
    n_bases = (degree + 1) ** 2
    if coeffs.shape[-2] < n_bases:
        raise ValueError(f"sh_degree {degree} needs {n_bases} coefficients, got {coeffs.shape[-2]}")
    bases = sh_bases(degree, torch.nn.functional.normalize(dirs, dim=-1))
    rgb = (bases[..., None] * coeffs[..., :n_bases, :]).sum(dim=-2)
    return torch.clamp_min(rgb + 0.5, 0.0)
