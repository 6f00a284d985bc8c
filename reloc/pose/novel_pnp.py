"""Relocalization through novel views (`novel-pnp`): PnP against views rendered from a submap's
map at poses a revisit could have, instead of against the keyframes.

A keyframe shows the terrain as the mapping pass saw it; a query from a crossing or a reverse pass
looks at the same ground from the side or from the other way, and a matcher finds little between
the two. The map can be drawn from any pose, so each candidate submap gets a set of reference views
(`sample_reference_poses`): along its keyframe path every `spacing_m`, at lateral offsets
`lateral_m` from it, with `headings` headings over the whole circle (the path's own, reverse and
everything between), at the keyframes' camera height above the ground, tilted with the ground
under it as the rover's camera is (`sample_reference_poses`). The ground comes from the submap's
LiDAR cloud: a position without LiDAR returns within `lidar_radius_m` is
outside the map and gets no view, and no camera is put below a return near it. Each pose is
rendered (rgb + depth); views whose render covers less than `min_coverage` of the rays that point
below the horizon are dropped (the map has a hole there). Views, depths and their features are
built once per submap and saved beside the run (`cache_dir`), as the keyframe references are.

A query is matched against the `views_matched` views its local features vote for (every query
descriptor votes for the view holding its nearest reference descriptor), with LightGlue; each
view's correspondences (its keypoints lifted by the rendered depth) get their own RANSAC PnP and
the solve with most inliers is kept. `novel-pnp-refined` then refines the pose by
render-and-compare (`reloc.pose.refine`).

Frames: submap frame in metres, `up` its vertical (+z in the synthetic worlds and in
gravity-aligned odometry); cameras `c2w_cv` camera-to-submap in OpenCV axes; pixel centres at +0.5.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from rich.progress import track

from splatmap.camera import c2w_cv_from_gl
from splatmap.submap import load_submap, read_lidar

from .estimator import PoseResult, TrainedSubmap
from .features import Features, FeatureVotes, Matcher
from .pnp import PnPConfig, Reference, solve_pooled
from .textured import TextureConfig, textured

FORMAT = 2
"""Version of the saved references; a saved file of another version is rebuilt."""


@dataclass(frozen=True)
class NovelPnPConfig:
    """Where the reference views are rendered and how a query is matched against them."""

    spacing_m: float = 2.5
    """Distance between view positions along the keyframe path (horizontal arc length)."""
    lateral_m: tuple[float, ...] = (-3.0, 0.0, 3.0)
    """Offsets of the view positions from the path, horizontally across it (positive: left)."""
    extend_m: float = 5.0
    """The path is extended this far beyond its first and last keyframes, straight on (a query
    before or after the submap still sees its ground)."""
    headings: int = 12
    """Headings per position, evenly over the circle starting at the path's own (12: every 30
    degrees, half the 61-degree field of view of the generated worlds' cameras)."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The submap frame's vertical, against gravity."""
    lidar_radius_m: float = 1.5
    """A position is inside the map when this many metres (horizontally) hold LiDAR returns; the
    ground height there is their median height."""
    min_lidar_points: int = 5
    """Returns needed within `lidar_radius_m`."""
    clearance_m: float = 0.3
    """No return within `lidar_radius_m / 3` of a camera may be higher than this below it (a camera
    inside a boulder)."""
    min_coverage: float = 0.6
    """A view is kept when its render covers this share of its rays that point below the horizon."""
    views_matched: int = 3
    """Views matched against a query: those its descriptors vote for most."""

    def __post_init__(self):
        if self.spacing_m <= 0 or self.headings < 1 or not self.lateral_m or self.views_matched < 1:
            raise ValueError(
                f"NovelPnPConfig: spacing_m > 0, headings >= 1, a lateral offset and views_matched >= 1 "
                f"are needed, got {self.spacing_m}, {self.headings}, {self.lateral_m}, {self.views_matched}"
            )
        if math.hypot(*self.up) < 1e-6 or len(self.up) != 3:
            raise ValueError(f"NovelPnPConfig.up must be a nonzero 3-vector, got {self.up}")


class LidarGround:
    """The ground under horizontal positions from a LiDAR cloud `[P, 3]` (submap frame), from the
    returns within `radius` horizontally (NaN with fewer than `min_points`: outside the map): their
    median height along `up`, the normal of the plane they span (towards `up`), and the highest
    return within `radius / 3` (boulders)."""

    def __init__(self, xyz: np.ndarray, up: np.ndarray, radius: float, min_points: int):
        from scipy.spatial import cKDTree

        self.up = up / np.linalg.norm(up)
        helper = np.array([0.0, 1.0, 0.0]) if abs(self.up[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
        self.e1 = np.cross(self.up, helper)
        self.e1 /= np.linalg.norm(self.e1)
        self.e2 = np.cross(self.up, self.e1)
        self.radius, self.min_points = radius, min_points
        self.xyz = np.asarray(xyz, np.float64)
        self.height = self.xyz @ self.up
        self.tree = cKDTree(self.plane(self.xyz))

    def plane(self, points: np.ndarray) -> np.ndarray:
        """`[N, 2]` horizontal coordinates of `points [N, 3]`."""
        p = np.asarray(points, np.float64)
        return np.stack([p @ self.e1, p @ self.e2], axis=-1)

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`(ground [N], normal [N, 3], highest nearby return [N])` under `points [N, 3]`: heights
        along `up`; NaN where unmapped (the highest return: -inf where none is near)."""
        plane = self.plane(points)
        n = len(plane)
        ground, normal, top = np.full(n, np.nan), np.full((n, 3), np.nan), np.full(n, -np.inf)
        wides, nears = (
            self.tree.query_ball_point(plane, self.radius),
            self.tree.query_ball_point(plane, self.radius / 3),
        )
        for i, (wide, near) in enumerate(zip(wides, nears, strict=True)):
            if len(wide) >= max(self.min_points, 3):
                ground[i] = np.median(self.height[wide])
                local = self.xyz[wide] - self.xyz[wide].mean(0)
                v = np.linalg.eigh(local.T @ local)[1][:, 0]  # the least spread direction
                normal[i] = v if v @ self.up > 0 else -v
            if near:
                top[i] = self.height[near].max()
        return ground, normal, top


def _body(normal: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """Rover-body rotations `[N, 3, 3]` (columns: forward, left, up; submap frame) standing on
    ground of `normal [N, 3]` and heading along `forward [N, 3]` (projected onto the ground)."""
    x = forward - (forward * normal).sum(-1, keepdims=True) * normal
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, np.cross(normal, x), normal], axis=-1)


def _path_at(centres: np.ndarray, s: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Points `[len(s), 3]` at arc lengths `s` along the polyline `centres [N, 3]` (`arc [N]`,
    increasing), continued straight beyond its ends."""
    inside = np.stack([np.interp(s, arc, centres[:, k]) for k in range(3)], axis=-1)
    first = (centres[1] - centres[0]) / max(arc[1] - arc[0], 1e-12)
    last = (centres[-1] - centres[-2]) / max(arc[-1] - arc[-2], 1e-12)
    return inside + np.minimum(s - arc[0], 0.0)[:, None] * first + np.maximum(s - arc[-1], 0.0)[:, None] * last


def sample_reference_poses(
    keyframes_c2w_cv: np.ndarray, lidar_xyz: np.ndarray, cfg: NovelPnPConfig = NovelPnPConfig()
) -> np.ndarray:
    """Camera-to-submap poses `[V, 4, 4]` (OpenCV axes) of a submap's reference views, from its
    keyframes `[N, 4, 4]` in path order and its LiDAR cloud `[P, 3]`, as the module describes.

    The camera rides a rover: each view's attitude is the ground's under it (the LiDAR plane's
    normal, the rover's pitch and roll) turned to the view's heading, times the camera's mounting
    on the rover, which is the keyframes' attitude relative to their ground (their chordal mean);
    its centre is at the keyframes' median height above the ground. Positions come in path order
    (lateral offsets in turn), each with its headings in turn."""
    kf = np.asarray(keyframes_c2w_cv, np.float64)
    ground = LidarGround(lidar_xyz, np.asarray(cfg.up, np.float64), cfg.lidar_radius_m, cfg.min_lidar_points)
    up = ground.up
    centres, forward = kf[:, :3, 3], kf[:, :3, 2]
    kf_ground, kf_normal, _ = ground(centres)
    mapped = np.isfinite(kf_ground)
    if not mapped.any():
        raise ValueError(
            f"no keyframe has {cfg.min_lidar_points} LiDAR returns within {cfg.lidar_radius_m} m: "
            "the cloud and the keyframes are not in one submap frame"
        )
    height = float(np.median(centres[mapped] @ up - kf_ground[mapped]))
    # Mounting: camera in body axes, averaged over the keyframes (projected back onto rotations).
    mounts = _body(kf_normal[mapped], forward[mapped]).transpose(0, 2, 1) @ kf[mapped, :3, :3]
    u, _, vt = np.linalg.svd(mounts.sum(0))
    mount = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt

    flat = centres - np.outer(centres @ up, up)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(flat, axis=0), axis=1))])
    if arc[-1] > 0:
        s = np.arange(-cfg.extend_m, arc[-1] + cfg.extend_m + 1e-9, cfg.spacing_m)
        here = _path_at(flat, s, arc)
        half = cfg.spacing_m / 2
        tangent = _path_at(flat, s + half, arc) - _path_at(flat, s - half, arc)
    else:  # one position: the keyframes' mean heading
        here = flat[:1]
        tangent = (forward - np.outer(forward @ up, up)).mean(0, keepdims=True)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    left = np.cross(up, tangent)

    positions = (here[:, None, :] + np.asarray(cfg.lateral_m)[None, :, None] * left[:, None, :]).reshape(-1, 3)
    directions = np.repeat(tangent, len(cfg.lateral_m), axis=0)
    ground_h, normal, top = ground(positions)
    eye = ground_h + height
    keep = np.isfinite(ground_h) & (top <= eye - cfg.clearance_m)
    angles = 2 * np.pi * np.arange(cfg.headings) / cfg.headings
    poses = []
    for p, d, n, h in zip(positions[keep], directions[keep], normal[keep], eye[keep], strict=True):
        headings = np.cos(angles)[:, None] * d + np.sin(angles)[:, None] * np.cross(up, d)  # turning left
        c2w = np.repeat(np.eye(4)[None], cfg.headings, axis=0)
        c2w[:, :3, :3] = _body(np.broadcast_to(n, headings.shape), headings) @ mount
        c2w[:, :3, 3] = p + (h - p @ up) * up
        poses.append(c2w)
    return np.concatenate(poses) if poses else np.zeros((0, 4, 4))


def below_horizon(c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int, up: np.ndarray) -> np.ndarray:
    """`[height, width]` bool: the pixels whose rays point below the horizontal plane."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).T).T
    return ((rays @ c2w_cv[:3, :3].T) @ up < 0).reshape(height, width)


@dataclass
class NovelReferences:
    """A submap's reference views: `images [V, H, W, 3]` uint8, `depths [V, H, W]` (0 = untrusted),
    `c2w_cv [V, 4, 4]`, shared `K [3, 3]`, their `features`, and every view's descriptors stacked
    (`descriptors [D_total, C]`, in `votes`). `sampled`: poses
    sampled before the coverage check."""

    images: np.ndarray
    depths: np.ndarray
    c2w_cv: np.ndarray
    K: np.ndarray
    features: list[Features]
    sampled: int

    def __post_init__(self):
        self.votes = FeatureVotes(self.features)

    @property
    def descriptors(self) -> np.ndarray:
        return self.votes.descriptors

    def vote(self, query: Features, count: int, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
        """`(views [<= count], votes)`: the views the query's descriptors vote for most (`FeatureVotes`)."""
        return self.votes.vote(query, count, device)

    def save(self, path: Path, key: dict) -> None:
        """Write to `path` atomically (a temporary file renamed into place), uncompressed: an
        evaluation stopped mid-write leaves no partial file, and an `s3li` submap's views (~1.4 GB)
        are written in seconds instead of compressed in minutes."""
        kp = [f.keypoints for f in self.features]
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as f:
            np.savez(
                f,
                key=json.dumps(key, sort_keys=True),
                images=self.images,
                depths=self.depths.astype(np.float32),
                c2w_cv=self.c2w_cv,
                K=self.K,
                keypoints=np.concatenate(kp) if kp else np.zeros((0, 2)),
                descriptors=self.descriptors,
                counts=np.array([len(k) for k in kp], np.int64),
                sampled=self.sampled,
            )
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, key: dict) -> NovelReferences | None:
        """The references saved at `path` for `key`; None when absent, made for another key, or
        unreadable (a file cut short by a crash before saves were atomic): they are rebuilt."""
        if not path.is_file():
            return None
        try:
            with np.load(path) as data:
                if str(data["key"]) != json.dumps(key, sort_keys=True):
                    return None
                split = np.cumsum(data["counts"])[:-1]
                h, w = data["images"].shape[1:3]
                features = [
                    Features(k, d, (w, h))
                    for k, d in zip(
                        np.split(data["keypoints"], split), np.split(data["descriptors"], split), strict=True
                    )
                ]
                return cls(data["images"], data["depths"], data["c2w_cv"], data["K"], features, int(data["sampled"]))
        except (KeyError, ValueError, EOFError, OSError, zipfile.BadZipFile):
            return None


def build_references(
    submap: TrainedSubmap,
    matcher: Matcher,
    matcher_name: str,
    cfg: NovelPnPConfig,
    texture: TextureConfig | None = None,
    device: str = "cpu",
) -> NovelReferences:
    """`submap`'s reference views, loaded from `submap.cache_dir` when saved there for the same
    settings and checkpoint, else rendered (and saved when the submap has a `cache_dir`). With
    `texture`, the views are coloured by the submap's keyframes (`reloc.pose.textured`, on `device`)."""
    sub = load_submap(submap.entry.path, check_images=False)
    kfs = sorted(sub.keyframes, key=lambda k: (k.timestamp if k.timestamp is not None else 0.0, k.name))
    K = kfs[0].intrinsics.K()
    width, height = kfs[0].intrinsics.width, kfs[0].intrinsics.height
    key = {
        "format": FORMAT,
        "config": asdict(cfg),
        "matcher": matcher_name,
        "run": str(submap.run),
        "step": submap.step,
        "size": [width, height],
        "render": submap.render_settings,
    }
    if texture is not None:
        key["texture"] = asdict(texture)
        if texture.neighbours:  # their keyframes colour the views, their maps give those keyframes' depth
            key["neighbours"] = [[str(n.run), n.step, n.render_settings] for n in submap.neighbours(texture.neighbours)]
    path = None
    if submap.cache_dir is not None:
        digest = hashlib.blake2b(json.dumps(key, sort_keys=True).encode(), digest_size=6).hexdigest()
        path = Path(submap.cache_dir) / f"novel_views_{digest}.npz"
        cached = NovelReferences.load(path, key)
        if cached is not None:
            return cached
    poses = sample_reference_poses(np.stack([c2w_cv_from_gl(k.c2w_gl) for k in kfs]), read_lidar(sub.lidar_path), cfg)
    up = np.asarray(cfg.up, np.float64) / np.linalg.norm(cfg.up)
    render = submap.render if texture is None else textured(submap, texture, device).render
    images, depths, kept, features = [], [], [], []
    for c2w in track(poses, description=f"rendering reference views of {submap.entry.name}", transient=True):
        rgb, depth = render(c2w, K, width, height)
        ground = below_horizon(c2w, K, width, height, up)
        if (depth[ground] > 0).mean() < cfg.min_coverage:
            continue
        images.append(rgb)
        depths.append(depth)
        kept.append(c2w)
        features.append(matcher.extract(rgb))
    refs = NovelReferences(
        np.asarray(images, np.uint8).reshape(-1, height, width, 3),
        np.asarray(depths, np.float32).reshape(-1, height, width),
        np.asarray(kept).reshape(-1, 4, 4),
        K,
        features,
        len(poses),
    )
    if path is not None:
        refs.save(path, key)
    return refs


def estimate_pose_novel(
    query_image: np.ndarray,
    K_query: np.ndarray,
    refs: NovelReferences,
    matcher: Matcher,
    cfg: NovelPnPConfig = NovelPnPConfig(),
    pnp: PnPConfig = PnPConfig(),
    device: str = "cpu",
) -> PoseResult:
    """The query's camera-to-submap pose: RANSAC PnP (`pnp`'s settings) against each of the
    `cfg.views_matched` reference views its features vote for (on torch `device`), the one with
    most inliers kept (a view from elsewhere would only add outliers to a pooled solve).
    Diagnostics: the kept solve's, plus `views` (indices into `refs`), their `votes` and
    `inliers_per_view`."""
    if not len(refs.features):
        return PoseResult.failed("no reference view of this submap covers its rays below the horizon", views=[])
    query = matcher.extract(query_image)
    views, votes = refs.vote(query, cfg.views_matched, device)
    if not len(views):
        return PoseResult.failed("no query feature to vote with", views=[])
    results = [
        solve_pooled(
            query,
            [(Reference(refs.images[v], refs.K, refs.c2w_cv[v], refs.depths[v]), refs.features[v])],
            K_query,
            pnp,
            matcher,
        )
        for v in views
    ]
    inliers = [r.diagnostics["inliers"] if r.ok else 0 for r in results]
    best = results[int(np.argmax(inliers))]
    best.diagnostics.update(views=views.tolist(), votes=votes.tolist(), inliers_per_view=inliers)
    return best
