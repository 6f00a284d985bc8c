"""Pose solvers: camera centre from weighted lines, robust rotation from ray-pixel matches.

Frames: submap frame in metres; camera axes OpenCV (x right, y down, z forward). A rotation
`R_c2w` maps camera-frame vectors to the submap frame; `c2w_cv = [[R_c2w, c], [0, 1]]`.
Pixels are continuous image coordinates with pixel centres at +0.5 (the centre of pixel column i
is x = i + 0.5), the convention of the intrinsics `K`.

The 3x3 algebra runs in float64 and results are cast back to the input dtype.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch
from torch import Tensor


class DegenerateLinesError(ValueError):
    """The lines do not pin down a point: all (weighted) lines are parallel, or all weights are 0.

    `condition` is lambda_min / lambda_max of `A = sum_i w_i (I - d_i d_i^T)` (scale-free: it depends
    on the directions and weights only); 0 for exactly parallel lines.
    """

    def __init__(self, message: str, condition: float):
        super().__init__(message)
        self.condition = condition


class DegenerateRotationError(ValueError):
    """Fewer than two usable, non-parallel correspondences: the rotation is not determined."""


def _weights(w: Optional[Tensor], like: Tensor) -> Tensor:
    if w is None:
        return torch.ones(like.shape[:-1], dtype=torch.float64, device=like.device)
    w = w.to(torch.float64)
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise ValueError("weights must be finite and >= 0")
    return w


def _normal_equations(origins: Tensor, directions: Tensor, weights: Optional[Tensor]):
    o = origins.to(torch.float64)
    d = torch.nn.functional.normalize(directions.to(torch.float64), dim=-1)
    w = _weights(weights, o)
    wsum = w.sum(-1)  # [...]
    o_bar = (w[..., None] * o).sum(-2) / wsum.clamp_min(1e-300)[..., None]  # centring for precision
    oc = o - o_bar[..., None, :]
    eye = torch.eye(3, dtype=torch.float64, device=o.device)
    A = wsum[..., None, None] * eye - torch.einsum("...m,...ma,...mb->...ab", w, d, d)
    b = (w[..., None] * (oc - d * (d * oc).sum(-1, keepdim=True))).sum(-2)
    return A, b, o_bar, wsum


def lines_condition(directions: Tensor, weights: Optional[Tensor] = None) -> Tensor:
    """Conditioning `lambda_min / lambda_max` of `A = sum_i w_i (I - d_i d_i^T)`, `[..., M, 3] -> [...]`.

    In [0, 1]: 0 when all lines are parallel, 1 for isotropic directions.
    """
    A, _, _, _ = _normal_equations(torch.zeros_like(directions), directions, weights)
    ev = torch.linalg.eigvalsh(A)
    return ev[..., 0] / ev[..., 2].clamp_min(1e-300)


def centre_from_lines(
    origins: Tensor,
    directions: Tensor,
    weights: Optional[Tensor] = None,
    *,
    min_condition: float = 1e-6,
    on_degenerate: str = "raise",
) -> Tensor:
    """Point nearest to weighted lines: `argmin_c sum_i w_i ||(I - d_i d_i^T)(c - o_i)||^2`.

    Closed form: `A c = b` with `A = sum w (I - d d^T)`, `b = sum w (I - d d^T) o` (origins are
    centred on their weighted mean first, for precision far from the submap origin).

    Args:
        origins: `[..., M, 3]` points on the lines (submap frame, metres).
        directions: `[..., M, 3]` line directions (normalised here; sign irrelevant).
        weights: `[..., M]` >= 0, or None for unweighted.
        min_condition: lines are degenerate when `lambda_min(A) / lambda_max(A) < min_condition`
            (scale-free) or all weights are 0.
        on_degenerate: "raise" -> `DegenerateLinesError`; "nan" -> NaN centre for those batch entries.
    Returns:
        `[..., 3]` centre, dtype of `origins`.
    """
    A, b, o_bar, wsum = _normal_equations(origins, directions, weights)
    ev = torch.linalg.eigvalsh(A)
    cond = torch.where(wsum > 0, ev[..., 0] / ev[..., 2].clamp_min(1e-300), torch.zeros_like(wsum))
    bad = ~(cond >= min_condition)
    if bool(bad.any()):
        if on_degenerate == "raise":
            worst = float(cond.min())
            raise DegenerateLinesError(
                f"lines are degenerate (parallel or zero weight): condition {worst:.3g} < {min_condition:g}",
                worst,
            )
        if on_degenerate != "nan":
            raise ValueError(f"on_degenerate must be 'raise' or 'nan', got {on_degenerate!r}")
    eye = torch.eye(3, dtype=A.dtype, device=A.device)
    A_safe = torch.where(bad[..., None, None], eye.expand_as(A), A)
    c = torch.linalg.solve(A_safe, b[..., None])[..., 0] + o_bar
    c = torch.where(bad[..., None], torch.full_like(c, float("nan")), c)
    return c.to(origins.dtype)


def line_distances(origins: Tensor, directions: Tensor, point: Tensor) -> Tensor:
    """Perpendicular distances `||(I - d d^T)(p - o)||` of `point [..., 3]` to lines `[..., M, 3]` -> `[..., M]`."""
    d = torch.nn.functional.normalize(directions, dim=-1)
    v = point[..., None, :] - origins
    return (v - d * (d * v).sum(-1, keepdim=True)).norm(dim=-1)


class RobustCentre(NamedTuple):
    """Result of `robust_centre_from_lines`; `M` lines."""

    centre: Tensor  # [3] submap frame
    inliers: Tensor  # [M] bool, perpendicular distance < threshold
    distances: Tensor  # [M] perpendicular distances to the final centre (metres)
    weights: Tensor  # [M] final IRLS weights (prior weight x robust factor)
    condition: float  # lambda_min / lambda_max of the final weighted normal matrix
    residual: float  # prior-weighted RMS distance of the inliers (metres)
    inlier_fraction: float  # prior-weight fraction of inliers


def robust_centre_from_lines(
    origins: Tensor,
    directions: Tensor,
    weights: Optional[Tensor] = None,
    *,
    threshold: float,
    hypotheses: int = 256,
    iters: int = 10,
    min_condition: float = 1e-6,
    generator: Optional[torch.Generator] = None,
) -> RobustCentre:
    """Outlier-tolerant centre: RANSAC over line pairs, then Cauchy IRLS on the perpendicular distances.

    Each hypothesis is the point nearest to two lines drawn with probability ~ weights; it scores
    `sum_i w_i max(0, 1 - (dist_i / threshold)^2)`. The best one seeds IRLS with robust weights
    `w_i / (1 + (dist_i / threshold)^2)`, refitting with `centre_from_lines`.

    Args:
        origins, directions: `[M, 3]`; weights: `[M]` >= 0 or None.
        threshold: inlier distance (metres; a scale of the expected line noise, e.g. 3 sigma).
        generator: for reproducibility (default: a fresh generator seeded 0 on the inputs' device).
    Raises:
        DegenerateLinesError: if the lines (or the final inliers) are degenerate.
    """
    M = origins.shape[0]
    w0 = _weights(weights, origins)
    if generator is None:
        generator = torch.Generator(device=origins.device).manual_seed(0)
    o64, d64 = origins.to(torch.float64), directions.to(torch.float64)
    best = centre_from_lines(o64, d64, w0, min_condition=min_condition).to(torch.float64)
    if M >= 2 and hypotheses > 0:
        p = torch.where(w0 > 0, w0, torch.zeros_like(w0))
        pairs = torch.multinomial(p, 2 * hypotheses, replacement=True, generator=generator).view(hypotheses, 2)
        cand = centre_from_lines(o64[pairs], d64[pairs], None, min_condition=1e-9, on_degenerate="nan")
        cand = torch.cat([cand, best[None]], dim=0)  # the plain weighted solution competes too
        dist = line_distances(o64[None], d64[None], cand)  # [H+1, M]
        score = (w0 * (1 - (dist / threshold).square()).clamp_min(0)).sum(-1)
        score = torch.nan_to_num(score, nan=-1.0)
        best = cand[int(score.argmax())]
    w = w0
    for _ in range(iters):
        dist = line_distances(o64, d64, best)
        w = w0 / (1 + (dist / threshold).square())
        # Cauchy factors are positive, so A stays as well conditioned as the lines checked above
        # allow; the conditioning of the final weights is checked once, after the loop.
        A, b, o_bar, _ = _normal_equations(o64, d64, w)
        new = torch.linalg.solve(A, b[..., None])[..., 0] + o_bar
        moved = float((new - best).norm())
        best = new
        if moved < 1e-9 * max(1.0, threshold):
            break
    dist = line_distances(o64, d64, best)
    w = w0 / (1 + (dist / threshold).square())
    condition = float(lines_condition(d64, w))
    if not condition >= min_condition:
        raise DegenerateLinesError(f"IRLS weights leave the lines degenerate: condition {condition:.3g} < {min_condition:g}",
                                   condition)  # fmt: skip
    inl = dist < threshold
    wi = w0 * inl
    resid = float(torch.sqrt((wi * dist.square()).sum() / wi.sum().clamp_min(1e-300)))
    return RobustCentre(
        centre=best.to(origins.dtype),
        inliers=inl,
        distances=dist.to(origins.dtype),
        weights=w.to(origins.dtype),
        condition=condition,
        residual=resid,
        inlier_fraction=float(wi.sum() / w0.sum().clamp_min(1e-300)),
    )


def pixel_bearings(pixels: Tensor, K: Tensor) -> Tensor:
    """Unit camera-frame (OpenCV) bearings `normalize(K^-1 [x, y, 1])`.

    Args:
        pixels: `[..., M, 2]` continuous (x, y) image coordinates, pixel centres at +0.5.
        K: `[..., 3, 3]` pixel intrinsics in the same convention (may include skew).
    Returns:
        `[..., M, 3]` unit bearings.
    """
    p = torch.cat([pixels, torch.ones_like(pixels[..., :1])], dim=-1).to(torch.float64)
    Kinv = torch.linalg.inv(K.to(torch.float64))
    rays = torch.einsum("...ab,...mb->...ma", Kinv, p)
    return torch.nn.functional.normalize(rays, dim=-1).to(pixels.dtype)


def kabsch_rotation(src: Tensor, dst: Tensor, weights: Optional[Tensor] = None) -> Tensor:
    """Weighted Wahba/Kabsch: the proper rotation R minimising `sum_i w_i ||dst_i - R src_i||^2`.

    `src, dst [..., M, 3]` unit vectors (e.g. src = camera bearings, dst = submap directions, giving
    R = R_c2w), `weights [..., M]` >= 0. SVD of `B = sum w dst src^T = U S V^T`;
    `R = U diag(1, 1, det(U V^T)) V^T` (never a reflection). Returns `[..., 3, 3]`.
    """
    s, t = src.to(torch.float64), dst.to(torch.float64)
    w = _weights(weights, s)
    B = torch.einsum("...m,...ma,...mb->...ab", w, t, s)
    U, _, Vh = torch.linalg.svd(B)
    det = torch.linalg.det(U @ Vh)
    D = torch.ones(det.shape + (3,), dtype=torch.float64, device=s.device)
    D[..., 2] = torch.sign(det) + (det == 0).to(det.dtype)
    R = U @ (D[..., :, None] * Vh)
    return R.to(src.dtype)


def angular_residuals(R: Tensor, src: Tensor, dst: Tensor) -> Tensor:
    """Angles (radians) between `R src_i` and `dst_i`: rotations `R [..., 3, 3]`, `src, dst [..., M, 3]`
    -> `[..., M]`. The directions are normalised before the rotation, which keeps them unit: with
    many hypotheses `R [H, 3, 3]` against one `src [1, M, 3]` that is M normalisations, not H x M."""
    s = torch.nn.functional.normalize(src, dim=-1)
    t = torch.nn.functional.normalize(dst, dim=-1)
    rs = torch.einsum("...ab,...mb->...ma", R, s)
    return torch.atan2(torch.linalg.vector_norm(torch.cross(rs, t, dim=-1), dim=-1), (rs * t).sum(-1))


class RotationSolution(NamedTuple):
    """Result of `robust_rotation`; `M` correspondences."""

    rotation: Tensor  # [3, 3] R_c2w (camera OpenCV -> submap)
    inliers: Tensor  # [M] bool, angular residual < threshold
    residuals_deg: Tensor  # [M] angular residuals of all correspondences (degrees)
    residual_deg: float  # weighted RMS angular residual of the inliers (degrees)
    inlier_fraction: float  # weight fraction of inliers (a confidence in [0, 1])
    num_inliers: int


def robust_rotation(
    bearings_cam: Tensor,
    dirs_world: Tensor,
    weights: Optional[Tensor] = None,
    *,
    threshold_deg: float = 2.0,
    hypotheses: int = 256,
    refine_iters: int = 5,
    generator: Optional[torch.Generator] = None,
) -> RotationSolution:
    """RANSAC + weighted Kabsch for `R_c2w` with `dirs_world_i ~ R_c2w bearings_cam_i`.

    Minimal sets are pairs of correspondences (drawn with probability ~ weights), solved in one
    batched SVD; a hypothesis scores `sum_i w_i max(0, 1 - (angle_i / threshold)^2)`. The best is
    refit by weighted Kabsch on its inliers until the inlier set stops changing.

    Args:
        bearings_cam: `[M, 3]` unit camera-frame bearings (e.g. `pixel_bearings`).
        dirs_world: `[M, 3]` unit submap-frame directions from the camera centre to the matched points.
        weights: `[M]` >= 0 match confidences, or None. Non-finite rows get weight 0.
        threshold_deg: inlier angle.
        generator: for reproducibility (default: a fresh generator seeded 0 on the inputs' device).
    Raises:
        DegenerateRotationError: fewer than 2 usable correspondences, or no non-parallel inlier pair.
    """
    b = bearings_cam.to(torch.float64)
    t = dirs_world.to(torch.float64)
    w = _weights(weights, b)
    finite = torch.isfinite(b).all(-1) & torch.isfinite(t).all(-1)
    w = torch.where(finite, w, torch.zeros_like(w))
    b = torch.where(finite[:, None], b, torch.zeros_like(b))
    t = torch.where(finite[:, None], t, torch.zeros_like(t))
    if int((w > 0).sum()) < 2:
        raise DegenerateRotationError("need at least 2 correspondences with positive weight")
    thr = math.radians(threshold_deg)
    if generator is None:
        generator = torch.Generator(device=b.device).manual_seed(0)

    pairs = torch.multinomial(w, 2 * hypotheses, replacement=True, generator=generator).view(hypotheses, 2)
    Rh = kabsch_rotation(b[pairs], t[pairs])  # [H, 3, 3]
    res = angular_residuals(Rh, b[None], t[None])  # [H, M]
    score = (w * (1 - (res / thr).square()).clamp_min(0)).sum(-1)
    # a hypothesis from (nearly) parallel pairs is not a rotation estimate
    sep = torch.cross(b[pairs[:, 0]], b[pairs[:, 1]], dim=-1).norm(dim=-1)
    score = torch.where(sep > 1e-6, score, torch.full_like(score, -1.0))
    R = Rh[int(score.argmax())]
    inl = (res[int(score.argmax())] < thr) & (w > 0)
    for _ in range(refine_iters):
        wi = w * inl
        if int((wi > 0).sum()) < 2:
            break
        R_new = kabsch_rotation(b, t, wi)
        inl_new = (angular_residuals(R_new, b, t) < thr) & (w > 0)
        R = R_new
        if bool((inl_new == inl).all()):
            break
        inl = inl_new
    bi = b[inl]
    ev = torch.linalg.eigvalsh(bi.T @ bi)  # rank >= 2 <=> two non-parallel inlier bearings
    if bi.shape[0] < 2 or float(ev[1]) <= 1e-12 * max(float(ev[2]), 1e-300):
        raise DegenerateRotationError("fewer than two non-parallel inlier correspondences")
    res = angular_residuals(R, b, t)
    wi = w * inl
    rms = float(torch.sqrt((wi * res.square()).sum() / wi.sum()))
    return RotationSolution(
        rotation=R.to(bearings_cam.dtype),
        inliers=inl,
        residuals_deg=torch.rad2deg(res).to(bearings_cam.dtype),
        residual_deg=math.degrees(rms),
        inlier_fraction=float(wi.sum() / w.sum()),
        num_inliers=int(inl.sum()),
    )


def rotation_from_correspondences(
    centre: Tensor,
    points: Tensor,
    pixels: Tensor,
    K: Tensor,
    weights: Optional[Tensor] = None,
    **kwargs,
) -> RotationSolution:
    """Robust `R_c2w` given the camera centre, from point-pixel matches.

    The bearing of `pixels[i]` (camera frame, via `K`) must align with `normalize(points[i] - centre)`
    (submap frame). For 6DGS, `points` are the matched rays' Gaussians (their means or their ray
    origins) and `pixels` the matched patch centres mapped back to original image pixels.

    Args:
        centre: `[3]` camera centre, submap frame (e.g. `centre_from_lines`).
        points: `[M, 3]` submap frame. pixels: `[M, 2]` (x, y), pixel centres at +0.5.
        K: `[3, 3]` intrinsics of the query image. weights: `[M]` or None.
        **kwargs: passed to `robust_rotation` (threshold_deg, hypotheses, refine_iters, generator).
    Points at the centre (zero direction) get weight 0.
    """
    v = points.to(torch.float64) - centre.to(torch.float64)
    n = v.norm(dim=-1, keepdim=True)
    dirs = torch.where(n > 0, v / n.clamp_min(1e-300), torch.full_like(v, float("nan")))
    return robust_rotation(pixel_bearings(pixels, K), dirs, weights, **kwargs)


def c2w_from_rotation_centre(R_c2w: Tensor, centre: Tensor) -> Tensor:
    """`c2w_cv [..., 4, 4]` = `[[R_c2w, centre], [0, 0, 0, 1]]` from `R_c2w [..., 3, 3]`, `centre [..., 3]`."""
    out = torch.zeros(R_c2w.shape[:-2] + (4, 4), dtype=R_c2w.dtype, device=R_c2w.device)
    out[..., :3, :3] = R_c2w
    out[..., :3, 3] = centre.to(R_c2w.dtype)
    out[..., 3, 3] = 1
    return out
