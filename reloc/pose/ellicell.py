"""Radiant Ellicell ray casting on each Gaussian's own ellipsoid, and the choice of casting Gaussians.

Definition implemented here (our own construction from the maths of the 6DGS paper):

- The ellipsoid is the Gaussian's 1-sigma surface in its *own* local frame: local axis i has
  semi-axis `scales[i]` and maps to the submap frame through the quaternion's rotation `R_g`
  (wxyz, as gsplat/nerfstudio). No axis permutation: a local point `u` has `sum((u_i/s_i)^2) = 1`.
- One local axis is the *polar* (slicing) axis k (default: the shortest, i.e. the surfel normal
  of a flat Gaussian); the other two, i = (k+1)%3 and j = (k+2)%3, span the rings. The surface is
  parametrised by a polar angle theta in [0, pi] and an azimuth phi in [0, 2 pi):
  `u_k = s_k cos(theta)`, `u_i = s_i sin(theta) cos(phi)`, `u_j = s_j sin(theta) sin(phi)`,
  with area element `dA = sin(theta) sqrt(s_k^2 sin^2(theta) (s_j^2 cos^2(phi) + s_i^2 sin^2(phi))
  + s_i^2 s_j^2 cos^2(theta)) dtheta dphi`.
- The ring layout (how many cells each ring holds) is the same for every Gaussian and depends on
  `cells` only (`ring_counts`): it is the layout of square-ish equal-area cells on a sphere. So
  every Gaussian casts exactly `cells` rays and the outputs are dense `[N, R=cells, 3]`.
- Zone boundaries theta_0 = 0 < ... < theta_e = pi are placed so that zone n holds exactly
  `k_n / cells` of the *ellipsoid's* area (numerical quadrature of dA, then inversion), and zone n
  is cut in phi into k_n sectors of exactly equal area (quadrature of dA over the zone, then
  inversion). Every cell therefore has area `A / cells`, up to quadrature error.
- Cell centre: theta = the area median of its zone, phi = the area median of its sector (a polar
  cap that holds a single cell gets the pole). Ray origin = the centre's point on the surface,
  `mean + R_g u`; ray direction = `normalize(R_g u)` (radial, the same supporting line through the
  mean as the paper's), or optionally the outward surface normal `normalize(R_g (u / s^2))`.

Differences from the published code: no axis permutation (the published code slices
along scale_x but lays it on local z); cells are equal in *area* in both directions (the published
code's CDF lookup returns angles uniform in theta, not equal arc); no zero-cell rings and no >=3
clamp (fixed total `cells` per Gaussian, so needles do not emit more rays than spheres); surface
area from quadrature rather than Knud Thomsen's approximation.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from regsplatfacto.raster.projection import quat_to_rotmat
from splatmap.camera import project, w2c_cv_from_c2w_cv

PolarAxis = Literal["shortest", "longest"] | int


def ring_counts(cells: int) -> list[int]:
    """Cells per ring, pole to pole, summing to `cells` (the same layout for every Gaussian).

    `e = max(1, round(sqrt(pi cells) / 2))` rings (the number of square cells of area 4 pi / cells
    along a unit sphere's meridian); ring n spans polar angles [n pi/e, (n+1) pi/e] on the unit
    sphere and gets cells in proportion to that zone's area, rounded by largest remainder, each
    ring >= 1. E.g. 50 -> [3, 9, 13, 13, 9, 3]; 10 -> [3, 5, 2] style layouts for small counts.
    """
    if cells < 2:
        raise ValueError(f"cells must be >= 2, got {cells}")
    e = max(1, round(math.sqrt(math.pi * cells) / 2))
    th = [n * math.pi / e for n in range(e + 1)]
    raw = [(math.cos(th[n]) - math.cos(th[n + 1])) / 2 * cells for n in range(e)]
    counts = [max(1, int(math.floor(r))) for r in raw]
    while sum(counts) < cells:  # largest remainder; ties go to the ring nearest the equator
        rem = [raw[n] - counts[n] + 1e-9 * (e - abs(2 * n - (e - 1))) for n in range(e)]
        counts[max(range(e), key=rem.__getitem__)] += 1
    while sum(counts) > cells:  # only when the >= 1 floor overshoots (very small `cells`)
        n = max(range(e), key=counts.__getitem__)
        counts[n] -= 1
    return counts


class EllicellLayout(NamedTuple):
    """Per-Gaussian Ellicell cells, all in the Gaussian's local frame (before `R_g` and `mean`).

    `N` Gaussians, `R = cells` cells each, `e = len(ring_counts(cells))` rings.
    """

    polar_axis: Tensor  # [N] long, local axis k used as the polar (slicing) axis
    ring: Tensor  # [R] long, ring index of each cell (the same for every Gaussian)
    theta_bounds: Tensor  # [N, e+1] zone boundaries in polar angle, 0 ... pi
    phi_bounds: Tensor  # [N, R, 2] each cell's azimuth interval [lo, hi], within [0, 2 pi]
    theta: Tensor  # [N, R] cell-centre polar angle
    phi: Tensor  # [N, R] cell-centre azimuth
    local_points: Tensor  # [N, R, 3] cell centres on the ellipsoid, local frame
    areas: Tensor  # [N, R] cell areas from this construction's own quadrature (m^2)
    total_area: Tensor  # [N] ellipsoid surface area from the same quadrature (m^2)


def _polar_axes(scales: Tensor, polar_axis: PolarAxis) -> Tensor:
    if polar_axis == "shortest":
        return scales.argmin(dim=-1)
    if polar_axis == "longest":
        return scales.argmax(dim=-1)
    if isinstance(polar_axis, int) and 0 <= polar_axis < 3:
        return torch.full(scales.shape[:-1], polar_axis, dtype=torch.long, device=scales.device)
    raise ValueError(f"polar_axis must be 'shortest', 'longest' or 0/1/2, got {polar_axis!r}")


def _invert_monotone(xs: Tensor, cum: Tensor, targets: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Invert a non-decreasing piecewise-linear function given at abscissae `xs [L]`.

    `cum [B, L]` (rows non-decreasing), `targets [B, T]` -> (x [B, T], idx [B, T], frac [B, T]),
    where x = xs[idx] + frac (xs[idx+1] - xs[idx]).
    """
    L = xs.shape[0]
    idx = torch.searchsorted(cum.contiguous(), targets.contiguous(), right=True) - 1
    idx = idx.clamp(0, L - 2)
    lo = cum.gather(-1, idx)
    hi = cum.gather(-1, idx + 1)
    frac = ((targets - lo) / (hi - lo).clamp_min(torch.finfo(cum.dtype).tiny)).clamp(0.0, 1.0)
    x = xs[idx] + frac * (xs[idx + 1] - xs[idx])
    return x, idx, frac


def _layout_chunk(scales: Tensor, polar: Tensor, counts: list[int], n_theta: int, n_phi: int):
    device, dtype = scales.device, scales.dtype
    N = scales.shape[0]
    e, R = len(counts), sum(counts)
    k = polar
    i, j = (k + 1) % 3, (k + 2) % 3
    sa = scales.gather(-1, k[:, None])  # [N,1] polar semi-axis
    sb = scales.gather(-1, i[:, None])  # along cos(phi)
    sc = scales.gather(-1, j[:, None])  # along sin(phi)

    th = torch.linspace(0.0, math.pi, n_theta, device=device, dtype=dtype)  # [Lt]
    dphi = 2 * math.pi / n_phi
    # dA depends on phi only through cos^2(phi): evaluate the quarter [0, pi/2] and map the full
    # periodic grid phi_m = m dphi (m < n_phi) onto it
    nq = n_phi // 4
    m = torch.arange(n_phi, device=device) % (n_phi // 2)
    to_q = torch.where(m > nq, n_phi // 2 - m, m)  # [Lp] -> quarter index in [0, nq]
    ph = torch.arange(nq + 1, device=device, dtype=dtype) * dphi  # [Lq]
    mult = torch.bincount(to_q, minlength=nq + 1).to(dtype)  # [Lq] multiplicity in the full grid
    st, ct = th.sin()[None, :, None], th.cos()[None, :, None]  # [1,Lt,1]
    sp2, cp2 = ph.sin().square()[None, None, :], ph.cos().square()[None, None, :]  # [1,1,Lq]
    a2, b2, c2 = (x.square()[:, :, None] for x in (sa, sb, sc))  # [N,1,1]
    # area element dA/(dtheta dphi) on the grid, [N, Lt, Lq]
    f = st * torch.sqrt(a2 * st.square() * (c2 * cp2 + b2 * sp2) + b2 * c2 * ct.square())
    dth = th[1:] - th[:-1]
    ctheta = torch.cat(  # cumulative trapezoid over theta, [N, Lt, Lq]
        [f.new_zeros(N, 1, nq + 1), torch.cumsum(0.5 * (f[:, 1:] + f[:, :-1]) * dth[None, :, None], dim=1)],
        dim=1,
    )
    F = (ctheta * mult).sum(-1) * dphi  # [N, Lt] area below polar angle theta (periodic trapezoid)
    total = F[:, -1]

    cnt = torch.tensor(counts, device=device, dtype=dtype)
    start = torch.cat([cnt.new_zeros(1), torch.cumsum(cnt, 0)])  # [e+1] cells before each ring
    bound_t = (start / R)[None, :] * total[:, None]  # [N, e+1]
    mid_t = ((start[:-1] + cnt / 2) / R)[None, :] * total[:, None]  # [N, e]
    theta_b, ib, fb = _invert_monotone(th, F, bound_t)
    theta_b[:, 0], theta_b[:, -1] = 0.0, math.pi
    theta_mid, _, _ = _invert_monotone(th, F, mid_t)

    # cumulative-in-theta area per phi at the zone boundaries (linear in theta, as F is)
    c_lo = ctheta.gather(1, ib[:, :, None].expand(-1, -1, nq + 1))
    c_hi = ctheta.gather(1, (ib + 1)[:, :, None].expand(-1, -1, nq + 1))
    cb = (c_lo + fb[:, :, None] * (c_hi - c_lo))[:, :, to_q]  # [N, e+1, Lp]
    g = cb[:, 1:] - cb[:, :-1]  # [N, e, Lp] zone area density in phi
    gsum = 0.5 * (g + g.roll(-1, dims=-1)) * dphi
    phi_cum = torch.cat([g.new_zeros(N, e, 1), torch.cumsum(gsum, dim=-1)], dim=-1)  # [N, e, Lp+1]
    ph_ext = torch.arange(n_phi + 1, device=device, dtype=dtype) * dphi
    zone_area = phi_cum[:, :, -1]  # [N, e]

    ring = torch.repeat_interleave(torch.arange(e, device=device), torch.tensor(counts, device=device))
    pos = torch.arange(R, device=device) - start.long()[ring]  # position within ring, [R]
    kr = cnt[ring]  # [R]
    q = torch.stack([pos / kr, (pos + 1) / kr, (pos + 0.5) / kr], dim=-1)  # [R, 3] area fractions
    zc = zone_area[:, ring]  # [N, R]
    targets = (q[None] * zc[:, :, None]).reshape(N * R, 3)
    rows = phi_cum[:, ring, :].reshape(N * R, n_phi + 1)
    phi_q, _, _ = _invert_monotone(ph_ext, rows, targets)
    phi_q = phi_q.reshape(N, R, 3)
    first, last = pos == 0, pos == kr.long() - 1
    phi_q[:, first, 0] = 0.0
    phi_q[:, last, 1] = 2 * math.pi
    phi_bounds, phi_c = phi_q[..., :2], phi_q[..., 2]

    theta_c = theta_mid[:, ring].clone()  # [N, R]
    cap1 = torch.tensor([counts[n] == 1 and n in (0, e - 1) for n in range(e)], device=device)[ring]
    if e > 1 and bool(cap1.any()):
        theta_c[:, cap1 & (ring == 0)] = 0.0
        theta_c[:, cap1 & (ring == e - 1)] = math.pi

    # cell centres in the local frame (no axis permutation: scatter back onto axes i, j, k)
    stc = theta_c.sin()
    comps = torch.stack([sb * stc * phi_c.cos(), sc * stc * phi_c.sin(), sa * theta_c.cos()], dim=-1)
    idx = torch.stack([i, j, k], dim=-1)[:, None, :].expand(-1, R, -1)  # [N, R, 3]
    local = torch.zeros_like(comps).scatter_(-1, idx, comps)
    areas = zc / kr[None]  # equal by construction; the test measures them independently
    return theta_b, phi_bounds, theta_c, phi_c, local, areas, total, ring


def ellicell_layout(
    scales: Tensor,
    cells: int,
    *,
    polar_axis: PolarAxis = "shortest",
    n_theta: int = 257,
    n_phi: int = 128,
    chunk: int = 512,
) -> EllicellLayout:
    """Equal-area Ellicell cells of each Gaussian's 1-sigma ellipsoid, in its local frame.

    Args:
        scales: `[N, 3]` per-axis semi-axes (metres, already exp'd; > 0).
        cells: cells per Gaussian `R` (>= 2); the ring layout is `ring_counts(cells)`.
        polar_axis: local axis used as the slicing axis: "shortest" (default; the normal of a
            flat Gaussian), "longest", or a fixed index 0/1/2.
        n_theta, n_phi: quadrature grid (theta includes both poles; phi is periodic, n_phi % 4 == 0).
        chunk: Gaussians per chunk (memory ~ chunk * n_theta * n_phi * 4 tensors).

    Returns:
        `EllicellLayout`; see its fields. The quadrature is done in `scales.dtype`.
    """
    if scales.ndim != 2 or scales.shape[-1] != 3:
        raise ValueError(f"scales must be [N, 3], got {tuple(scales.shape)}")
    if n_phi % 4 or n_phi < 8 or n_theta < 3:
        raise ValueError(f"need n_phi a multiple of 4 (>= 8) and n_theta >= 3, got {n_phi}, {n_theta}")
    counts = ring_counts(cells)
    polar = _polar_axes(scales, polar_axis)
    parts = [
        _layout_chunk(scales[s : s + chunk], polar[s : s + chunk], counts, n_theta, n_phi)
        for s in range(0, scales.shape[0], chunk)
    ]
    if not parts:  # N == 0
        parts = [_layout_chunk(scales, polar, counts, n_theta, n_phi)]
    cat = [torch.cat([p[m] for p in parts], dim=0) for m in range(7)]
    return EllicellLayout(polar, parts[0][7], cat[0], cat[1], cat[2], cat[3], cat[4], cat[5], cat[6])


def ellicell_rays(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    cells: int,
    *,
    direction: Literal["radial", "normal"] = "radial",
    polar_axis: PolarAxis = "shortest",
    n_theta: int = 257,
    n_phi: int = 128,
    chunk: int = 512,
) -> tuple[Tensor, Tensor]:
    """Cast `cells` rays from each Gaussian through the centres of its equal-area Ellicell cells.

    Args:
        means: `[N, 3]` Gaussian centres, submap frame (metres).
        quats: `[N, 4]` wxyz rotations local->submap (any norm, as gsplat/nerfstudio).
        scales: `[N, 3]` per-axis semi-axes of the 1-sigma ellipsoid (metres; exp of log-scales).
        cells: rays per Gaussian `R`.
        direction: "radial" (default, as the paper): `d = normalize(R_g u)`, the line through the
            mean and the cell centre; "normal": the outward surface normal at the cell centre,
            `normalize(R_g (u / s^2))` (a flat Gaussian then casts mostly along its normal).

    Returns:
        origins `[N, R, 3]`: cell centres on the ellipsoid surface, `mean + R_g u`, submap frame;
        directions `[N, R, 3]`: unit, submap frame, pointing outwards.
        Ray r of Gaussian n belongs to ring `ellicell_layout(...).ring[r]`.
    """
    lay = ellicell_layout(scales, cells, polar_axis=polar_axis, n_theta=n_theta, n_phi=n_phi, chunk=chunk)
    rot = quat_to_rotmat(quats).to(scales.dtype)  # [N, 3, 3] local -> submap
    u = lay.local_points
    offset = torch.einsum("nab,nrb->nra", rot, u)
    origins = means[:, None, :] + offset
    if direction == "radial":
        dirs = offset
    elif direction == "normal":
        dirs = torch.einsum("nab,nrb->nra", rot, u / scales[:, None, :].square())
    else:
        raise ValueError(f"direction must be 'radial' or 'normal', got {direction!r}")
    return origins, torch.nn.functional.normalize(dirs, dim=-1)


def frustum_view_counts(
    means: Tensor,
    c2w_cv: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    near: float = 0.05,
    far: float = float("inf"),
) -> Tensor:
    """How many cameras have each Gaussian's mean inside their frustum (no occlusion test).

    Args:
        means: `[N, 3]` submap frame.
        c2w_cv: `[C, 4, 4]` camera-to-submap, OpenCV axes (the training keyframes).
        Ks: `[C, 3, 3]` or `[3, 3]` pixel intrinsics, pixel centres at +0.5.
        width, height: image size in pixels; a mean counts if it projects into [0, W) x [0, H)
            with camera depth in (near, far).
    Returns:
        `[N]` long counts.
    """
    C = c2w_cv.shape[0]
    Ks = Ks.expand(C, 3, 3) if Ks.ndim == 2 else Ks
    counts = torch.zeros(means.shape[0], dtype=torch.long, device=means.device)
    for c2w, K in zip(c2w_cv.to(means.dtype), Ks.to(means.dtype), strict=True):
        inside, _, _, z = project(means, w2c_cv_from_c2w_cv(c2w), K, width, height, near)
        counts += inside & (z < far)
    return counts


def select_casting_gaussians(
    opacities: Tensor,
    scales: Tensor,
    view_counts: Tensor | None = None,
    *,
    means: Tensor | None = None,
    quats: Tensor | None = None,
    min_opacity: float = 0.3,
    min_views: int = 2,
    max_aspect: float = 10.0,
    voxel_size: float | None = None,
    max_count: int | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Indices of the Gaussians that cast Ellicell rays.

    A Gaussian is eligible if its parameters are finite, all scales > 0, its opacity (activated,
    in [0, 1], i.e. sigmoid of the logit) is >= `min_opacity`, `view_counts >= min_views` (number of
    training keyframes that see it, e.g. from `frustum_view_counts` or a render's visibility), and it
    is not a needle: largest / middle scale <= `max_aspect` (flat discs are fine). Priority is
    `opacity * view_count`. With `voxel_size` (needs `means`), only the highest-priority eligible
    Gaussian of each voxel is kept (spatial coverage). With `max_count`, at most that many are drawn
    without replacement with probability proportional to priority (`generator` for reproducibility).

    Args:
        opacities: `[N]` activated opacities. scales: `[N, 3]` semi-axes (metres).
        view_counts: `[N]` int, or None to skip the visibility criterion.
        means: `[N, 3]` submap frame (for the voxel rule and the finiteness check).
        quats: `[N, 4]` optional, checked for finite, non-zero norm.
    Returns:
        `[P]` long indices, sorted ascending.
    Raises:
        ValueError: if no Gaussian is eligible.
    """
    device = opacities.device
    ok = torch.isfinite(opacities) & torch.isfinite(scales).all(-1) & (scales > 0).all(-1)
    if means is not None:
        ok &= torch.isfinite(means).all(-1)
    if quats is not None:
        ok &= torch.isfinite(quats).all(-1) & (quats.norm(dim=-1) > 1e-12)
    ok &= opacities >= min_opacity
    s_sorted = torch.nan_to_num(scales, nan=1.0).sort(dim=-1).values
    ok &= s_sorted[:, 2] <= max_aspect * s_sorted[:, 1]
    prio = torch.nan_to_num(opacities.to(torch.float64), nan=0.0).clamp_min(0.0)
    if view_counts is not None:
        ok &= view_counts >= min_views
        prio = prio * view_counts.to(torch.float64).clamp_min(0.0)
    idx = torch.nonzero(ok).squeeze(-1)
    if idx.numel() == 0:
        raise ValueError("no Gaussian is eligible to cast rays (check opacity/visibility/scale filters)")
    if voxel_size is not None:
        if means is None:
            raise ValueError("voxel_size needs means")
        vox = torch.floor(means[idx].to(torch.float64) / voxel_size).long()
        _, inv = torch.unique(vox, dim=0, return_inverse=True)
        p = prio[idx]
        best = torch.full((int(inv.max()) + 1,), -1.0, dtype=p.dtype, device=device)
        best.scatter_reduce_(0, inv, p, reduce="amax")
        is_best = p >= best[inv]
        # keep the first maximal one per voxel
        order = torch.arange(idx.numel(), device=device)
        first = torch.full_like(best, idx.numel(), dtype=torch.long)
        first.scatter_reduce_(0, inv[is_best], order[is_best], reduce="amin")
        idx = idx[first[first < idx.numel()]]
    if max_count is not None and idx.numel() > max_count:
        p = prio[idx]
        p = torch.where(p > 0, p, torch.full_like(p, 1e-12))
        pick = torch.multinomial(p, max_count, replacement=False, generator=generator)
        idx = idx[pick]
    return idx.sort().values
