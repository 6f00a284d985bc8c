"""Ground-truth relevance of submaps to a query image, from exact geometry.

The query's ground between `near` and `far` metres (from its exact depth) is sampled; a point
counts as seen by a keyframe when it projects inside the keyframe's image, in front of it, and the
terrain does not occlude the line of sight. A submap's overlap is the share of the query's points
that at least one of its keyframes sees. Like the S3LI toolkit's covisibility, the keyframe-level
criterion also asks for a view-angle difference of at most 45 degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reloc.world.render import TerrainScene, pixel_rays
from splatmap.camera import project_points


@dataclass(frozen=True)
class Viewpoint:
    submap: str
    keyframe: str
    c2w_cv: np.ndarray  # [4, 4] world frame
    K: np.ndarray
    width: int
    height: int


def query_points(c2w_cv, K, depth, near, far, samples=24) -> np.ndarray:
    """World points `[M, 3]` on a `samples`-wide pixel grid where the depth's range is in [near, far]."""
    h, w = depth.shape
    step = max(1, w // samples)
    origins, dirs = pixel_rays(c2w_cv, K, w, h)
    sel = np.zeros((h, w), bool)
    sel[step // 2 :: step, step // 2 :: step] = True
    sel = sel.ravel()
    t = depth.ravel()[sel]
    p = origins[sel] + dirs[sel] * t[:, None]
    rng_m = t * np.linalg.norm(dirs[sel], axis=1)
    keep = (t > 0) & (rng_m >= near) & (rng_m <= far)
    return p[keep]


def seen_by(scene: TerrainScene, points: np.ndarray, vp: Viewpoint, max_range: float) -> np.ndarray:
    """Whether each world point `[M, 3]` is visible in viewpoint `vp` (within `max_range` metres)."""
    C = vp.c2w_cv[:3, 3]
    ok = project_points(points, vp.c2w_cv, vp.K, vp.width, vp.height)[0]
    ok &= np.linalg.norm(points - C, axis=1) <= max_range
    if ok.any():
        d = points[ok] - C
        t = scene.cast(np.broadcast_to(C, d.shape), d)
        ok[np.flatnonzero(ok)] = t >= 0.98  # the first hit is (near) the point itself
    return ok


def view_angle_deg(c2w_a: np.ndarray, c2w_b: np.ndarray) -> np.ndarray:
    """Angle in degrees between cameras' optical axes (OpenCV z): `c2w_a [..., 4, 4]` against
    `c2w_b [4, 4]`, one angle per camera of `c2w_a` (a 0-d array for one)."""
    c = np.clip((c2w_a[..., :3, 2] * c2w_b[:3, 2]).sum(-1), -1.0, 1.0)
    return np.degrees(np.arccos(c))


def relevance(
    scene: TerrainScene,
    query_c2w_cv: np.ndarray,
    query_K: np.ndarray,
    query_depth: np.ndarray,
    viewpoints: list[Viewpoint],
    near: float,
    far: float,
    max_angle_deg: float = 45.0,
    min_points: int = 20,
) -> tuple[dict[str, float], list[tuple[str, str]]]:
    """`(overlap per submap, [(submap, keyframe)] covisible keyframes)` for one query.

    Covisible keyframes see at least half the query's points with a view angle within `max_angle_deg`.
    A query seeing fewer than `min_points` ground points in range overlaps nothing.
    """
    pts = query_points(query_c2w_cv, query_K, query_depth, near, far)
    if len(pts) < min_points:
        return {}, []
    centre = query_c2w_cv[:3, 3]
    seen: dict[str, np.ndarray] = {}
    covisible = []
    for vp in viewpoints:
        if np.linalg.norm(vp.c2w_cv[:3, 3] - centre) > 2 * far + 10:
            continue
        s = seen_by(scene, pts, vp, max_range=2 * far)
        seen[vp.submap] = seen.get(vp.submap, np.zeros(len(pts), bool)) | s
        if s.mean() >= 0.5 and view_angle_deg(vp.c2w_cv, query_c2w_cv) <= max_angle_deg:
            covisible.append((vp.submap, vp.keyframe))
    overlaps = {k: float(v.mean()) for k, v in seen.items() if v.any()}
    return overlaps, covisible
