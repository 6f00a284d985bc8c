"""PnP baseline (issue #7): match a query image against retrieved keyframes, lift the keyframes'
keypoints to 3D with their depth, pool the 2D-3D correspondences and solve RANSAC PnP with OpenCV.

Frames: submap frame in metres; cameras in OpenCV axes (x right, y down, z forward); `c2w_cv` is
camera-to-submap. Pixels are continuous coordinates with pixel centres at +0.5, the convention of
`K` (`features` converts OpenCV keypoints on extraction). OpenCV's PnP only needs the pixels and
`K` in one shared convention, so both are passed to it unchanged. Depth maps are z-depth in metres
along the OpenCV camera's z, one value per pixel, 0 (or non-finite) = invalid.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np

from splatmap.camera import invert_rigid, rigid
from splatmap.submap import load_submap

from .estimator import PoseResult
from .features import Features, FeatureVotes, Matcher, make_matcher


class Reference(NamedTuple):
    """A retrieved keyframe: image `[H, W, 3]` (float in [0, 1] or uint8), `K [3, 3]`,
    `c2w_cv [4, 4]` camera-to-submap, `depth [H, W]` z-depth in metres (0 = invalid)."""

    image: np.ndarray
    K: np.ndarray
    c2w_cv: np.ndarray
    depth: np.ndarray


@dataclass(frozen=True)
class PnPConfig:
    """Matcher choice and RANSAC PnP settings."""

    matcher: str = "aliked-lightglue"
    matcher_kwargs: dict = field(default_factory=dict)
    reprojection_px: float = 3.0  # RANSAC inlier threshold, pixels
    iterations: int = 2000
    confidence: float = 0.9999
    solver: Literal["epnp", "ap3p"] = "epnp"
    """The model fitted to each RANSAC sample: EPnP (5 points) or AP3P (3 + 1 to disambiguate);
    the pose is refined on all inliers by Levenberg-Marquardt either way."""
    min_correspondences: int = 12  # below this, do not even try RANSAC
    min_inliers: int = 12  # below this, the pose is not trusted


def lift_keypoints(
    pixels: np.ndarray, depth: np.ndarray, K: np.ndarray, c2w_cv: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`(points [N, 3] submap frame, valid [N] bool)` for pixels `[N, 2]` (centres at +0.5) of a
    camera with depth `[H, W]`, `K` and `c2w_cv`. Depth is read at the nearest pixel (pixel i covers
    [i, i + 1), so its index is floor(x)); outside the image or invalid depth -> valid False, point 0."""
    h, w = depth.shape
    col = np.floor(pixels[:, 0]).astype(np.int64)
    row = np.floor(pixels[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    z = np.zeros(len(pixels))
    z[inside] = depth[row[inside], col[inside]]
    valid = inside & np.isfinite(z) & (z > 0)
    rays = np.linalg.solve(K, np.concatenate([pixels, np.ones((len(pixels), 1))], 1).T).T  # [N, 3], z = 1
    pc = rays * np.where(valid, z, 0.0)[:, None]
    points = pc @ c2w_cv[:3, :3].T + c2w_cv[:3, 3]
    points[~valid] = 0.0
    return points, valid


SOLVER_FLAGS = {"epnp": cv2.SOLVEPNP_EPNP, "ap3p": cv2.SOLVEPNP_AP3P}


def _result(
    c2w_cv: np.ndarray | None,
    inliers: np.ndarray,
    matches: Sequence[int] = (),
    correspondences: Sequence[int] = (),
    failure: str = "",
) -> PoseResult:
    """A PnP `PoseResult`: confidence = the inlier share of the correspondences. Diagnostics:
    `inliers`, `correspondences` (counts), `inlier_mask [N]` bool over the pooled correspondences,
    `matches_per_reference` (descriptor matches), `correspondences_per_reference` (those with depth)."""
    n, k = len(inliers), int(inliers.sum())
    diagnostics = {
        "inliers": k,
        "correspondences": n,
        "inlier_mask": inliers,
        "matches_per_reference": list(matches),
        "correspondences_per_reference": list(correspondences),
    }
    confidence = k / max(1, n) if c2w_cv is not None else 0.0
    return PoseResult(c2w_cv, confidence, failure=failure, diagnostics=diagnostics)


def solve_pnp(
    points: np.ndarray,
    pixels: np.ndarray,
    K: np.ndarray,
    config: PnPConfig = PnPConfig(),
    matches_per_reference: Sequence[int] = (),
    correspondences_per_reference: Sequence[int] = (),
) -> PoseResult:
    """RANSAC PnP + Levenberg-Marquardt refinement on the inliers, from submap points `[N, 3]` and
    their query pixels `[N, 2]` (centres at +0.5, like `K [3, 3]`); diagnostics as `_result`. Never
    raises on too little or degenerate data: returns a result with `c2w_cv None` and a `failure`."""
    n = len(points)
    matches, corr = matches_per_reference, correspondences_per_reference
    none = np.zeros(n, bool)
    if n < max(config.min_correspondences, 4):
        return _result(None, none, matches, corr, f"too few 2D-3D correspondences ({n} < {config.min_correspondences})")
    obj = np.ascontiguousarray(points, np.float64)
    img = np.ascontiguousarray(pixels, np.float64)
    Kd = np.asarray(K, np.float64)
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            obj,
            img,
            Kd,
            None,
            iterationsCount=config.iterations,
            reprojectionError=config.reprojection_px,
            confidence=config.confidence,
            flags=SOLVER_FLAGS[config.solver],
        )
    except cv2.error as e:
        return _result(None, none, matches, corr, f"solvePnPRansac failed: {e.msg}")
    if not ok or idx is None:
        return _result(None, none, matches, corr, "RANSAC found no pose")
    inliers = np.zeros(n, bool)
    inliers[idx.ravel()] = True
    if inliers.sum() < config.min_inliers:
        return _result(
            None, inliers, matches, corr, f"too few RANSAC inliers ({int(inliers.sum())} < {config.min_inliers})"
        )
    rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], Kd, None, rvec, tvec)
    # OpenCV returns world(submap)-to-camera: x_cam = R x_world + t; invert to camera-to-submap.
    w2c = rigid(cv2.Rodrigues(rvec)[0], tvec.ravel())
    return _result(invert_rigid(w2c), inliers, matches, corr)


def reprojection_errors(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, c2w_cv: np.ndarray) -> np.ndarray:
    """Pixel distances `[N]` between `pixels [N, 2]` and the projections of `points [N, 3]` (submap
    frame) by the camera `K`, `c2w_cv`; infinite for points not in front of the camera."""
    w2c = invert_rigid(np.asarray(c2w_cv, np.float64))
    pc = np.asarray(points, np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ np.asarray(K, np.float64).T)[:, :2] / z[:, None]
        err = np.linalg.norm(uv - pixels, axis=1)
    return np.where(z > 1e-9, err, np.inf)


def refine_pnp(
    points: np.ndarray,
    pixels: np.ndarray,
    K: np.ndarray,
    c2w_init: np.ndarray,
    reprojection_px: float,
    min_inliers: int = 12,
    widen: Sequence[float] = (4.0, 2.0),
    max_rounds: int = 2,
) -> PoseResult:
    """PnP started from a pose instead of RANSAC: Levenberg-Marquardt on the reprojection inliers.

    The inliers are taken at `widen[i] x reprojection_px` for each factor in `widen` (the start
    may be off by more than the final threshold), then at `reprojection_px` until they stop
    changing (at most `max_rounds` times); each set is refit by OpenCV's LM from the last pose.
    Where a good start is known (6DGS's line solution), this replaces RANSAC's hundreds of samples
    with a few LM runs. Returns `c2w_cv None` with a `failure` when fewer than `min_inliers` remain;
    diagnostics as `_result` (no per-reference counts).
    """
    obj = np.ascontiguousarray(points, np.float64)
    img = np.ascontiguousarray(pixels, np.float64)
    Kd = np.asarray(K, np.float64)
    n = len(obj)
    c2w = np.asarray(c2w_init, np.float64)
    inliers = np.zeros(n, bool)
    for i, factor in enumerate([*widen] + [1.0] * max_rounds):
        new = reprojection_errors(obj, img, Kd, c2w) < factor * reprojection_px
        if new.sum() < max(min_inliers, 4):
            return _result(
                None,
                new,
                failure=f"too few inliers around the start ({int(new.sum())} < "
                f"{max(min_inliers, 4)} within {factor * reprojection_px:.3g} px)",
            )
        if i >= len(widen) and np.array_equal(new, inliers):
            break
        inliers = new
        w2c = invert_rigid(c2w)
        rvec, tvec = cv2.solvePnPRefineLM(
            obj[inliers], img[inliers], Kd, None, cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3].reshape(3, 1).copy()
        )
        c2w = invert_rigid(rigid(cv2.Rodrigues(rvec)[0], tvec.ravel()))
    inliers = reprojection_errors(obj, img, Kd, c2w) < reprojection_px
    if inliers.sum() < min_inliers:
        return _result(
            None, inliers, failure=f"too few inliers after refinement ({int(inliers.sum())} < {min_inliers})"
        )
    return _result(c2w, inliers)


def reference_correspondences(
    query: Features, reference: Reference, features: Features, matcher: Matcher
) -> tuple[np.ndarray, np.ndarray, int]:
    """`(points [N, 3] submap frame, query pixels [N, 2], descriptor matches)`: the query's
    `Features` matched to a reference's (`features`, extracted from `reference.image`), each matched
    reference keypoint with valid depth lifted to the submap frame."""
    if reference.depth.shape != reference.image.shape[:2]:
        raise ValueError(
            f"reference depth {reference.depth.shape} does not match its image {reference.image.shape[:2]}"
        )
    pairs = matcher.match(query, features)
    points, valid = lift_keypoints(
        features.keypoints[pairs[:, 1]],
        reference.depth,
        np.asarray(reference.K, np.float64),
        np.asarray(reference.c2w_cv, np.float64),
    )
    return points[valid], query.keypoints[pairs[valid, 0]], len(pairs)


def solve_pooled(
    query: Features,
    references: Sequence[tuple[Reference, Features]],
    K: np.ndarray,
    config: PnPConfig,
    matcher: Matcher,
) -> PoseResult:
    """One RANSAC PnP (`solve_pnp`) over the correspondences of the query with every reference
    (`reference_correspondences`), all in one submap frame."""
    pts3d, pts2d, n_matches, n_corr = [], [], [], []
    for ref, feats in references:
        points, pixels, matches = reference_correspondences(query, ref, feats, matcher)
        pts3d.append(points)
        pts2d.append(pixels)
        n_matches.append(matches)
        n_corr.append(len(points))
    points = np.concatenate(pts3d) if pts3d else np.zeros((0, 3))
    pixels = np.concatenate(pts2d) if pts2d else np.zeros((0, 2))
    return solve_pnp(points, pixels, K, config, n_matches, n_corr)


def estimate_pose_pnp(
    query_image: np.ndarray,
    K_query: np.ndarray,
    references: Sequence[Reference],
    config: PnPConfig = PnPConfig(),
    matcher: Matcher | None = None,
) -> PoseResult:
    """Pose of the query camera (`c2w_cv [4, 4]`, camera-to-submap) from retrieved references
    (`Reference` or `(image, K, c2w_cv, depth)` tuples, all in one submap frame).

    The query `[H, W, 3]` is matched to every reference; each reference keypoint with valid depth is
    lifted to the submap frame; all references' correspondences are pooled into one RANSAC PnP.
    `matcher` overrides `config.matcher` (e.g. to reuse a loaded learned model)."""
    matcher = matcher if matcher is not None else make_matcher(config.matcher, **config.matcher_kwargs)
    refs = [Reference(*ref) for ref in references]
    pairs = [(ref, matcher.extract(ref.image)) for ref in refs]
    return solve_pooled(matcher.extract(query_image), pairs, K_query, config, matcher)


class KeyframeVotes:
    """A submap's keyframes as a voting index of their local features (`FeatureVotes`): the
    keyframes a query shares most local features with, whichever its global descriptor ranked
    first. Retrieval ranks a submap's keyframes by a descriptor that aliased terrain confuses, so
    the best-retrieved keyframes of the right submap often do not see the query's ground."""

    def __init__(self, submap_dir: Path, matcher: Matcher):
        from PIL import Image

        keyframes = load_submap(submap_dir, check_images=False).keyframes
        self.names = tuple(kf.name for kf in keyframes)
        self.votes = FeatureVotes(
            [matcher.extract(np.asarray(Image.open(kf.image_path).convert("RGB"))) for kf in keyframes]
        )

    def best(self, query: Features, count: int, device: str = "cpu") -> tuple[str, ...]:
        """The names of the (at most) `count` keyframes the query's descriptors vote for most."""
        images, _ = self.votes.vote(query, count, device)
        return tuple(self.names[i] for i in images)
