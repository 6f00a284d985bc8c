"""Render-and-compare pose refinement: from a coarse pose (6DGS's), render the submap's Gaussians
there, match the query to the render, lift the render's keypoints to the submap frame with the
rendered depth, and solve RANSAC PnP; repeat from the new pose.

The render stands in for a keyframe taken where the query was, so the matcher sees two views a
little apart instead of a query and a keyframe up to tens of metres away; what 6DGS gets roughly
right (within the matcher's reach), this makes as exact as the map. A round that finds too few
inliers leaves the pose where it was: the start is kept, marked unverified.

Frames: submap frame in metres; cameras in OpenCV axes; `c2w_cv` is camera-to-submap; pixels and
`K` with pixel centres at +0.5 (`reloc.pose.pnp`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from splatmap.camera import rotation_angle_deg

from .estimator import PoseResult
from .features import Matcher
from .pnp import PnPConfig, Reference, estimate_pose_pnp

Renderer = Callable[[np.ndarray, np.ndarray, int, int], tuple[np.ndarray, np.ndarray]]
"""`(c2w_cv [4, 4], K [3, 3], width, height) -> (rgb [H, W, 3] uint8, depth [H, W])`: the Gaussians
seen from a camera; depth is z-depth in metres, 0 where the render is not opaque enough to trust."""


@dataclass(frozen=True)
class RefineConfig:
    rounds: int = 3
    """Render -> match -> PnP rounds at most; each starts from the last pose a round moved to."""
    min_inliers: int = 20
    """The pose is refined (verified) only if a round ends with this many PnP inliers; a round with
    fewer, but at least the PnP baseline's `min_inliers`, still moves the pose for the next round
    (a start a metre off shares few features with its render), and if no later round verifies it,
    the start is kept. A render shares the query's viewpoint, so a true pose finds many more."""
    converged_m: float = 0.02
    converged_deg: float = 0.2
    """Stop once a verified round moves the pose less than both."""


def refine_pose(
    query_image: np.ndarray,
    K: np.ndarray,
    c2w_init: np.ndarray,
    render: Renderer,
    matcher: Matcher,
    config: RefineConfig = RefineConfig(),
    pnp: PnPConfig = PnPConfig(),
) -> PoseResult:
    """Refine `c2w_init [4, 4]` (camera-to-submap) of `query_image [H, W, 3]` with intrinsics
    `K [3, 3]` against the Gaussians that `render` draws, each round rendering at the query's own
    size and intrinsics, matching with `matcher` and solving with `pnp`'s RANSAC settings (the PnP
    baseline's). Never raises on a failed round.

    The result's pose is the last verified round's (`verified`; confidence 1 + that round's inlier
    share, above every unverified estimate's, which is at most 1), else the start (confidence 0:
    the start's own evidence is the caller's). Diagnostics: the verifying round's `inliers` and
    `correspondences` (0 when none), `rounds`: per round run, its inliers, correspondences, how far
    it moved the pose and, for a round that did not, why."""
    h, w = query_image.shape[:2]
    K = np.asarray(K, np.float64)
    start = c2w = np.asarray(c2w_init, np.float64)
    rounds: list[dict] = []
    verified: tuple[np.ndarray, int, int] | None = None
    for _ in range(config.rounds):
        rgb, depth = render(c2w, K, w, h)
        res = estimate_pose_pnp(query_image, K, [Reference(rgb, K, c2w, depth)], pnp, matcher)
        row = {
            "inliers": res.diagnostics["inliers"],
            "correspondences": res.diagnostics["correspondences"],
            "shift_m": None,
            "rotation_deg": None,
            "verified": False,
            "failure": res.failure,
        }
        rounds.append(row)
        if not res.ok:
            break
        row["shift_m"] = float(np.linalg.norm(res.c2w_cv[:3, 3] - c2w[:3, 3]))
        row["rotation_deg"] = float(rotation_angle_deg(res.c2w_cv[:3, :3], c2w[:3, :3]))
        c2w = res.c2w_cv
        if row["inliers"] >= config.min_inliers:
            row["verified"] = True
            verified = (c2w, row["inliers"], row["correspondences"])
            if row["shift_m"] < config.converged_m and row["rotation_deg"] < config.converged_deg:
                break
    if verified is None:
        return PoseResult(start, diagnostics={"inliers": 0, "correspondences": 0, "rounds": rounds})
    c2w, inliers, correspondences = verified
    return PoseResult(
        c2w,
        1.0 + inliers / max(1, correspondences),
        verified=True,
        diagnostics={"inliers": inliers, "correspondences": correspondences, "rounds": rounds},
    )
