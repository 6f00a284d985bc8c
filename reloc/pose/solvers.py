"""Pose solvers: camera centre from weighted lines, robust rotation from ray-pixel matches.

Frames: submap frame in metres; camera axes OpenCV (x right, y down, z forward). A rotation
`R_c2w` maps camera-frame vectors to the submap frame; `c2w_cv = [[R_c2w, c], [0, 1]]`.
Pixels are continuous image coordinates with pixel centres at +0.5 (the centre of pixel column i
is x = i + 0.5), the convention of the intrinsics `K`.

NumPy, float64 throughout: a solve works on a few hundred lines or matches with many small steps,
where a torch op's dispatch (tens of microseconds on the host, more as GPU launches) costs more
than the arithmetic. Inputs may be any array-likes (CPU tensors included).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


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


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def _rng(generator: np.random.Generator | None) -> np.random.Generator:
    return np.random.default_rng(0) if generator is None else generator


def _weights(w, shape: tuple) -> np.ndarray:
    if w is None:
        return np.ones(shape)
    w = _f64(w)
    if not np.isfinite(w).all() or (w < 0).any():
        raise ValueError("weights must be finite and >= 0")
    return w


def _normal_equations(origins, directions, weights):
    """`(A [..., 3, 3], b [..., 3], o_bar [..., 3], wsum [...])` of the weighted line problem, with the
    origins centred on their weighted mean `o_bar` (for precision far from the submap origin)."""
    o = _f64(origins)
    d = _unit(_f64(directions))
    w = _weights(weights, o.shape[:-1])
    wsum = w.sum(-1)
    o_bar = (w[..., None] * o).sum(-2) / np.maximum(wsum, 1e-300)[..., None]
    oc = o - o_bar[..., None, :]
    A = wsum[..., None, None] * np.eye(3) - np.einsum("...m,...ma,...mb->...ab", w, d, d)
    b = (w[..., None] * (oc - d * (d * oc).sum(-1, keepdims=True))).sum(-2)
    return A, b, o_bar, wsum


def lines_condition(directions, weights=None) -> np.ndarray:
    """Conditioning `lambda_min / lambda_max` of `A = sum_i w_i (I - d_i d_i^T)`, `[..., M, 3] -> [...]`.

    In [0, 1]: 0 when all lines are parallel, 1 for isotropic directions.
    """
    d = _f64(directions)
    A, _, _, _ = _normal_equations(np.zeros_like(d), d, weights)
    ev = np.linalg.eigvalsh(A)
    return ev[..., 0] / np.maximum(ev[..., 2], 1e-300)


def centre_from_lines(
    origins, directions, weights=None, *, min_condition: float = 1e-6, on_degenerate: str = "raise"
) -> np.ndarray:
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
        `[..., 3]` centre.
    """
    if on_degenerate not in ("raise", "nan"):
        raise ValueError(f"on_degenerate must be 'raise' or 'nan', got {on_degenerate!r}")
    A, b, o_bar, wsum = _normal_equations(origins, directions, weights)
    ev = np.linalg.eigvalsh(A)
    cond = np.where(wsum > 0, ev[..., 0] / np.maximum(ev[..., 2], 1e-300), 0.0)
    bad = ~(cond >= min_condition)
    if bad.any() and on_degenerate == "raise":
        worst = float(cond.min())
        raise DegenerateLinesError(
            f"lines are degenerate (parallel or zero weight): condition {worst:.3g} < {min_condition:g}", worst
        )
    A_safe = np.where(bad[..., None, None], np.eye(3), A)
    c = np.linalg.solve(A_safe, b[..., None])[..., 0] + o_bar
    return np.where(bad[..., None], np.nan, c)


def line_distances(origins, directions, point) -> np.ndarray:
    """Perpendicular distances `||(I - d d^T)(p - o)||` of `point [..., 3]` to lines `[..., M, 3]` -> `[..., M]`."""
    d = _unit(_f64(directions))
    v = _f64(point)[..., None, :] - _f64(origins)
    return np.linalg.norm(v - d * (d * v).sum(-1, keepdims=True), axis=-1)


class RobustCentre(NamedTuple):
    """Result of `robust_centre_from_lines`; `M` lines."""

    centre: np.ndarray  # [3] submap frame
    inliers: np.ndarray  # [M] bool, perpendicular distance < threshold
    distances: np.ndarray  # [M] perpendicular distances to the final centre (metres)
    weights: np.ndarray  # [M] final IRLS weights (prior weight x robust factor)
    condition: float  # lambda_min / lambda_max of the final weighted normal matrix
    residual: float  # prior-weighted RMS distance of the inliers (metres)
    inlier_fraction: float  # prior-weight fraction of inliers


class _LineForms(NamedTuple):
    """Lines `[M]` as quadratic forms, origins centred on `o_bar` for precision far from the submap
    origin: the squared distance of a point `p` (centred) to line m is
    `p^T P_m p - 2 p^T P_m o_m + o_m^T P_m o_m` with `P_m = I - d_m d_m^T`."""

    o_bar: np.ndarray  # [3]
    P: np.ndarray  # [M, 9] flattened projectors
    Po: np.ndarray  # [M, 3] P_m o_m
    oPo: np.ndarray  # [M] o_m^T P_m o_m
    d: np.ndarray  # [M, 3] unit directions

    @classmethod
    def of(cls, origins, directions) -> _LineForms:
        o, d = _f64(origins), _unit(_f64(directions))
        o_bar = o.mean(0)
        oc = o - o_bar
        Po = oc - d * (d * oc).sum(-1, keepdims=True)
        P = (np.eye(3) - d[:, :, None] * d[:, None, :]).reshape(-1, 9)
        return cls(o_bar, P, Po, (oc * Po).sum(-1), d)

    def squared_distances(self, points: np.ndarray) -> np.ndarray:
        """`[H, M]` for centred points `[H, 3]`: two matrix products for all pairs."""
        quad = (points[:, :, None] * points[:, None, :]).reshape(-1, 9) @ self.P.T
        return np.clip(quad - 2 * points @ self.Po.T + self.oPo, 0, None)

    def solve(self, w: np.ndarray) -> np.ndarray:
        """The centred centre `[3]` of the weighted normal equations `(sum_m w_m P_m) c = sum_m w_m P_m o_m`."""
        return np.linalg.solve((w @ self.P).reshape(3, 3), w @ self.Po)

    def condition(self, w: np.ndarray) -> float:
        """`lambda_min / lambda_max` of `sum_m w_m P_m` (0 for parallel lines or all-zero weights)."""
        ev = np.linalg.eigvalsh((w @ self.P).reshape(3, 3))
        return float(ev[0] / max(ev[2], 1e-300))


def robust_centre_from_lines(
    origins,
    directions,
    weights=None,
    *,
    threshold: float,
    hypotheses: int = 256,
    iters: int = 10,
    min_condition: float = 1e-6,
    generator: np.random.Generator | None = None,
) -> RobustCentre:
    """Outlier-tolerant centre: RANSAC over line pairs, then Cauchy IRLS on the perpendicular distances.

    Each hypothesis is the point nearest to two lines drawn with probability ~ weights; it scores
    `sum_i w_i max(0, 1 - (dist_i / threshold)^2)`. The best one seeds IRLS with robust weights
    `w_i / (1 + (dist_i / threshold)^2)`, refitting the weighted normal equations.

    Args:
        origins, directions: `[M, 3]`; weights: `[M]` >= 0 or None.
        threshold: inlier distance (metres; a scale of the expected line noise, e.g. 3 sigma).
        generator: for reproducibility (default: `np.random.default_rng(0)`).
    Raises:
        DegenerateLinesError: if the lines (or the final inliers) are degenerate.
    """
    lines = _LineForms.of(origins, directions)
    M = len(lines.oPo)
    w0 = _weights(weights, (M,))
    condition = lines.condition(w0)
    if not condition >= min_condition:
        raise DegenerateLinesError(
            f"lines are degenerate (parallel or zero weight): condition {condition:.3g} < {min_condition:g}", condition
        )
    best = lines.solve(w0)
    if M >= 2 and hypotheses > 0:
        pairs = _rng(generator).choice(M, size=(hypotheses, 2), p=w0 / w0.sum())
        i, j = pairs[:, 0], pairs[:, 1]
        # two lines: the eigenvalues of P_i + P_j are 2 and 1 +- |cos|, so the condition is (1 - |cos|) / 2
        ok = (1 - np.abs((lines.d[i] * lines.d[j]).sum(-1))) / 2 >= 1e-9
        A = np.where(ok[:, None, None], (lines.P[i] + lines.P[j]).reshape(-1, 3, 3), np.eye(3))
        cand = np.linalg.solve(A, (lines.Po[i] + lines.Po[j])[..., None])[..., 0][ok]
        cand = np.concatenate([cand, best[None]])  # the plain weighted solution competes too
        score = (w0 * np.clip(1 - lines.squared_distances(cand) / threshold**2, 0, None)).sum(-1)
        best = cand[int(score.argmax())]
    for _ in range(iters):
        # Cauchy factors are positive, so A stays as well conditioned as the lines checked above
        # allow; the conditioning of the final weights is checked once, after the loop.
        new = lines.solve(w0 / (1 + lines.squared_distances(best[None])[0] / threshold**2))
        moved = float(np.linalg.norm(new - best))
        best = new
        if moved < 1e-9 * max(1.0, threshold):
            break
    dist = np.sqrt(lines.squared_distances(best[None])[0])
    w = w0 / (1 + (dist / threshold) ** 2)
    condition = lines.condition(w)
    if not condition >= min_condition:
        raise DegenerateLinesError(
            f"IRLS weights leave the lines degenerate: condition {condition:.3g} < {min_condition:g}", condition
        )
    inl = dist < threshold
    wi = w0 * inl
    return RobustCentre(
        centre=best + lines.o_bar,
        inliers=inl,
        distances=dist,
        weights=w,
        condition=condition,
        residual=float(np.sqrt((wi * dist**2).sum() / max(wi.sum(), 1e-300))),
        inlier_fraction=float(wi.sum() / max(w0.sum(), 1e-300)),
    )


def pixel_bearings(pixels, K) -> np.ndarray:
    """Unit camera-frame (OpenCV) bearings `normalize(K^-1 [x, y, 1])`.

    Args:
        pixels: `[..., M, 2]` continuous (x, y) image coordinates, pixel centres at +0.5.
        K: `[..., 3, 3]` pixel intrinsics in the same convention (may include skew).
    Returns:
        `[..., M, 3]` unit bearings.
    """
    p = _f64(pixels)
    p = np.concatenate([p, np.ones_like(p[..., :1])], axis=-1)
    return _unit(np.einsum("...ab,...mb->...ma", np.linalg.inv(_f64(K)), p))


def kabsch_rotation(src, dst, weights=None) -> np.ndarray:
    """Weighted Wahba/Kabsch: the proper rotation R minimising `sum_i w_i ||dst_i - R src_i||^2`.

    `src, dst [..., M, 3]` unit vectors (e.g. src = camera bearings, dst = submap directions, giving
    R = R_c2w), `weights [..., M]` >= 0. SVD of `B = sum w dst src^T = U S V^T`;
    `R = U diag(1, 1, det(U V^T)) V^T` (never a reflection). Returns `[..., 3, 3]`.
    """
    s, t = _f64(src), _f64(dst)
    w = _weights(weights, s.shape[:-1])
    U, _, Vh = np.linalg.svd(np.einsum("...m,...ma,...mb->...ab", w, t, s))
    det = np.linalg.det(U @ Vh)
    D = np.ones(det.shape + (3,))
    D[..., 2] = np.sign(det) + (det == 0)
    return U @ (D[..., :, None] * Vh)


def angular_residuals(R, src, dst) -> np.ndarray:
    """Angles (radians) between `R src_i` and `dst_i`: rotations `R [..., 3, 3]`, `src, dst [..., M, 3]`
    -> `[..., M]`. The directions are normalised before the rotation, which keeps them unit: with
    many hypotheses `R [H, 3, 3]` against one `src [1, M, 3]` that is M normalisations, not H x M."""
    s, t = _unit(_f64(src)), _unit(_f64(dst))
    rs = np.einsum("...ab,...mb->...ma", _f64(R), s)
    return np.arctan2(np.linalg.norm(np.cross(rs, t), axis=-1), (rs * t).sum(-1))


def _pair_rotations(b1, b2, t1, t2) -> tuple[np.ndarray, np.ndarray]:
    """`(R [H, 3, 3], ok [H])`: the rotations taking unit bearings `b1, b2 [H, 3]` closest to `t1, t2`,
    in closed form. With two equally weighted vectors the Kabsch optimum maps the bisector to the
    bisector and the plane normal to the plane normal (swapping the pair is a symmetry of the
    problem); `ok` is False where either pair is (nearly) parallel and the rotation undetermined."""

    def frame(a, c):
        n = np.cross(a, c)
        s = np.linalg.norm(n, axis=-1, keepdims=True)
        u, n = _unit(a + c), n / np.maximum(s, 1e-300)
        return np.stack([u, np.cross(n, u), n], -1), s[..., 0] > 1e-6

    Fc, ok_c = frame(b1, b2)
    Fw, ok_w = frame(t1, t2)
    return Fw @ np.swapaxes(Fc, -1, -2), ok_c & ok_w


class RotationSolution(NamedTuple):
    """Result of `robust_rotation`; `M` correspondences."""

    rotation: np.ndarray  # [3, 3] R_c2w (camera OpenCV -> submap)
    inliers: np.ndarray  # [M] bool, angular residual < threshold
    residuals_deg: np.ndarray  # [M] angular residuals of all correspondences (degrees)
    residual_deg: float  # weighted RMS angular residual of the inliers (degrees)
    inlier_fraction: float  # weight fraction of inliers (a confidence in [0, 1])
    num_inliers: int


def robust_rotation(
    bearings_cam,
    dirs_world,
    weights=None,
    *,
    threshold_deg: float = 2.0,
    hypotheses: int = 256,
    refine_iters: int = 5,
    generator: np.random.Generator | None = None,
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
        generator: for reproducibility (default: `np.random.default_rng(0)`).
    Raises:
        DegenerateRotationError: fewer than 2 usable correspondences, or no non-parallel inlier pair.
    """
    b, t = _f64(bearings_cam), _f64(dirs_world)
    finite = np.isfinite(b).all(-1) & np.isfinite(t).all(-1)
    w = np.where(finite, _weights(weights, b.shape[:-1]), 0.0)
    b, t = _unit(np.where(finite[:, None], b, 0.0)), _unit(np.where(finite[:, None], t, 0.0))
    if int((w > 0).sum()) < 2:
        raise DegenerateRotationError("need at least 2 correspondences with positive weight")
    thr = math.radians(threshold_deg)
    pairs = _rng(generator).choice(len(w), size=(hypotheses, 2), p=w / w.sum())
    Rh, ok = _pair_rotations(b[pairs[:, 0]], b[pairs[:, 1]], t[pairs[:, 0]], t[pairs[:, 1]])  # [H, 3, 3]
    # cos(angle) = (R b) . t = <R, t b^T>: every hypothesis against every match in one product
    res = np.arccos(np.clip(Rh.reshape(-1, 9) @ (t[:, :, None] * b[:, None, :]).reshape(-1, 9).T, -1, 1))  # [H, M]
    score = np.where(ok, (w * np.clip(1 - (res / thr) ** 2, 0, None)).sum(-1), -1.0)
    h = int(score.argmax())
    R, inl = Rh[h], (res[h] < thr) & (w > 0)
    for _ in range(refine_iters):
        wi = w * inl
        if int((wi > 0).sum()) < 2:
            break
        R = kabsch_rotation(b, t, wi)
        inl_new = (angular_residuals(R, b, t) < thr) & (w > 0)
        if np.array_equal(inl_new, inl):
            break
        inl = inl_new
    bi = b[inl]
    ev = np.linalg.eigvalsh(bi.T @ bi)  # rank >= 2 <=> two non-parallel inlier bearings
    if bi.shape[0] < 2 or float(ev[1]) <= 1e-12 * max(float(ev[2]), 1e-300):
        raise DegenerateRotationError("fewer than two non-parallel inlier correspondences")
    res = angular_residuals(R, b, t)
    wi = w * inl
    return RotationSolution(
        rotation=R,
        inliers=inl,
        residuals_deg=np.degrees(res),
        residual_deg=math.degrees(math.sqrt(float((wi * res**2).sum() / wi.sum()))),
        inlier_fraction=float(wi.sum() / w.sum()),
        num_inliers=int(inl.sum()),
    )


def rotation_from_correspondences(centre, points, pixels, K, weights=None, **kwargs) -> RotationSolution:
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
    v = _f64(points) - _f64(centre)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        dirs = np.where(n > 0, v / n, np.nan)
    return robust_rotation(pixel_bearings(pixels, K), dirs, weights, **kwargs)


def c2w_from_rotation_centre(R_c2w, centre) -> np.ndarray:
    """`c2w_cv [..., 4, 4]` = `[[R_c2w, centre], [0, 0, 0, 1]]` from `R_c2w [..., 3, 3]`, `centre [..., 3]`."""
    R = _f64(R_c2w)
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = _f64(centre)
    out[..., 3, 3] = 1
    return out
