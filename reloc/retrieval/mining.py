"""Which views of a map see the same ground, from the map's own poses and depth: the positives a
descriptor adapted to the map trains on, and the far-apart pairs that can serve as its negatives.

The rule is `reloc-synth`'s relevance (reloc/world/overlap.py) with the keyframes' depth maps in
place of the terrain. An anchor view's ground between `near` and `far` metres is sampled on a pixel
grid (`overlap.query_points`); a point counts as seen by a keyframe when it projects into the
keyframe's image, in front of it and within `2 far` of it, and the keyframe's own depth at that
pixel agrees with the point's within `depth_tol` (relative): a z-buffer test instead of a ray cast,
so it needs no terrain, only what a real map has (MVS or LiDAR depth). A submap's overlap is the
share of the anchor's points that at least one of its keyframes sees; a keyframe is covisible when
it alone sees at least `covisible_min` of them with its optical axis within `max_angle_deg` of the
anchor's.

    kfs = map_views(MAP, depth="mvs")                      # every keyframe of every submap, world frame
    cfg = MiningConfig()
    shares = seen_shares(anchor, kfs, cfg)                 # [len(kfs)] share of the anchor's ground each sees
    seen = seen_matrix(kfs, cfg)                           # [N, N] the same for every keyframe as anchor
    pairs = covisible_pairs(kfs, seen, cfg)                # (anchor, positive), across submaps too
    far = far_pairs(kfs, seen, min_distance_m=50)          # candidate negatives: nothing shared, far apart
    hard = hard_negatives(far, descriptors, per_anchor=5)  # those the descriptor confuses most
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from reloc.world.overlap import query_points, view_angle_deg
from splatmap.camera import c2w_cv_from_gl, project_points
from splatmap.mapdata import load_map
from splatmap.submap import Keyframe, load_submap


@dataclass(frozen=True)
class MiningConfig:
    near: float = 3.0
    """Metres: the anchor's ground nearer than this does not count (reloc-synth's `overlap_range`)."""
    far: float = 20.0
    """Metres: nor farther than this."""
    depth_tol: float = 0.05
    """Relative depth difference under which a keyframe's depth map shows the point itself."""
    covisible_min: float = 0.5
    """Share of the anchor's ground a covisible keyframe sees (reloc-synth's covisible rule)."""
    max_angle_deg: float = 45.0
    """Largest angle between the optical axes of covisible views."""
    min_points: int = 20
    """An anchor with fewer ground points in range sees nothing in common with any view."""


@dataclass(frozen=True)
class View:
    """A calibrated view with depth, in the map's world frame."""

    submap: str
    name: str
    c2w_cv: np.ndarray
    """[4, 4] camera-to-world, OpenCV axes."""
    K: np.ndarray
    """[3, 3]"""
    depth: np.ndarray
    """[H, W] z-depth, metres; 0 where unknown."""


def depth_path(kf: Keyframe, depth: Literal["mvs", "gt"]) -> Path | None:
    """Keyframe `kf`'s MVS depth prior file (`reloc-mvs`) or, on synthetic worlds, its exact depth's."""
    return kf.depth_path if depth == "mvs" else kf.gt_depth_path


def keyframe_depth(submap_path: Path, kf: Keyframe, depth: Literal["mvs", "gt"]) -> np.ndarray:
    """`[H, W]` float32: keyframe `kf`'s `depth_path` read; raises naming the submap and keyframe
    that have none."""
    path = depth_path(kf, depth)
    if path is None:
        fix = "run reloc-mvs first" if depth == "mvs" else "only synthetic worlds have exact depth"
        raise FileNotFoundError(
            f"{Path(submap_path) / 'transforms.json'}: keyframe {kf.name} has no {depth} depth ({fix})"
        )
    return np.load(path).astype(np.float32)


def map_views(map_root: Path, depth: Literal["mvs", "gt"] = "mvs") -> list[View]:
    """Every keyframe of every submap of the map, with its `keyframe_depth`, in the world frame."""
    views = []
    for entry in load_map(map_root):
        for kf in load_submap(entry.path, check_images=False).keyframes:
            c2w_cv = entry.T_world_submap @ c2w_cv_from_gl(kf.c2w_gl)
            views.append(View(entry.name, kf.name, c2w_cv, kf.intrinsics.K(), keyframe_depth(entry.path, kf, depth)))
    return views


class ViewStack:
    """`views` with their poses, intrinsics and depth maps stacked, one group per depth size, so
    that a set of points is tested against many views at once (`points_seen_by` for each)."""

    def __init__(self, views: list[View]):
        self.count = len(views)
        self.centres = np.stack([v.c2w_cv[:3, 3] for v in views]) if views else np.zeros((0, 3))
        by_shape: dict[tuple[int, int], list[int]] = {}
        for i, v in enumerate(views):
            by_shape.setdefault(v.depth.shape, []).append(i)
        self.groups = [
            (
                np.array(idx),
                np.stack([views[i].c2w_cv for i in idx]),
                np.stack([views[i].K for i in idx]),
                np.stack([views[i].depth for i in idx]),
            )
            for idx in by_shape.values()
        ]

    def seen(self, points: np.ndarray, which: np.ndarray, cfg: MiningConfig) -> np.ndarray:
        """`[count, M]` bool: whether each of `points [M, 3]` shows in each view (`points_seen_by`);
        rows not in the bool mask `which [count]` stay False."""
        out = np.zeros((self.count, len(points)), bool)
        for idx, c2w, K, depth in self.groups:
            local = np.flatnonzero(which[idx])
            if not len(local) or not len(points):
                continue
            h, w = depth.shape[1:]
            inside, u, v, z = project_points(points, c2w[local], K[local], w, h)  # [G, M] each
            inside &= np.linalg.norm(points[None] - c2w[local, None, :3, 3], axis=-1) <= 2 * cfg.far
            g, m = np.nonzero(inside)
            d = depth[local[g], v[g, m].astype(int), u[g, m].astype(int)]
            ok = (d > 0) & (np.abs(d - z[g, m]) <= cfg.depth_tol * z[g, m])
            out[idx[local[g[ok]]], m[ok]] = True
        return out


def seen_masks(anchor: View, views: list[View], cfg: MiningConfig, stack: ViewStack | None = None) -> np.ndarray:
    """`[len(views), M]` bool: which of `anchor`'s M ground points (its pixel grid between `near`
    and `far`; M = 0 when fewer than `min_points`) each view sees (`points_seen_by`); views beyond
    reloc-synth's reach of `2 far + 10` m see none. `stack`: `ViewStack(views)`, when made once
    for many anchors."""
    pts = query_points(anchor.c2w_cv, anchor.K, anchor.depth, cfg.near, cfg.far)
    if len(pts) < cfg.min_points:
        pts = pts[:0]
    stack = stack or ViewStack(views)
    return stack.seen(pts, np.linalg.norm(stack.centres - anchor.c2w_cv[:3, 3], axis=1) <= 2 * cfg.far + 10, cfg)


def seen_shares(anchor: View, views: list[View], cfg: MiningConfig, stack: ViewStack | None = None) -> np.ndarray:
    """`[len(views)]`: the share of `anchor`'s ground that each view sees (`stack` as `seen_masks`)."""
    return _shares(seen_masks(anchor, views, cfg, stack))


def _shares(masks: np.ndarray) -> np.ndarray:
    """`[V]`: per view, the share of the anchor's points its row of `masks [V, M]` sees (0 when M = 0)."""
    return masks.mean(axis=1) if masks.shape[1] else np.zeros(len(masks))


def points_seen_by(points: np.ndarray, view: View, cfg: MiningConfig) -> np.ndarray:
    """Whether each world point `[M, 3]` shows in `view`: inside its image, in front of it, within
    `2 far` of it, and its depth map at the pixel within `depth_tol` of the point's depth."""
    return ViewStack([view]).seen(points, np.ones(1, bool), cfg)[0]


def relevance(
    anchor: View, views: list[View], cfg: MiningConfig, stack: ViewStack | None = None
) -> tuple[dict[str, float], np.ndarray]:
    """`(overlap per submap, covisible [len(views)] bool)` for `anchor`: reloc-synth's
    `relevant_submaps` and `covisible_keyframes` rules (reloc/world/overlap.py `relevance`), from
    depth maps. Overlap: the share of `anchor`'s ground that at least one of the submap's keyframes
    sees (submaps seeing none left out). `stack` as `seen_masks`."""
    masks = seen_masks(anchor, views, cfg, stack)
    overlaps = {}
    for submap in dict.fromkeys(v.submap for v in views):
        union = masks[[v.submap == submap for v in views]].any(axis=0)
        if union.any():
            overlaps[submap] = float(union.mean())
    return overlaps, covisible(anchor, views, _shares(masks), cfg)


def submap_overlaps(anchor: View, views: list[View], cfg: MiningConfig) -> dict[str, float]:
    """Per submap, the share of `anchor`'s ground that at least one of its keyframes sees (`relevance`)."""
    return relevance(anchor, views, cfg)[0]


def covisible(anchor: View, views: list[View], shares: np.ndarray, cfg: MiningConfig) -> np.ndarray:
    """`[len(views)]` bool: the views covisible with `anchor` (see the module docstring)."""
    angles = view_angle_deg(np.stack([v.c2w_cv for v in views]), anchor.c2w_cv)
    return (shares >= cfg.covisible_min) & (angles <= cfg.max_angle_deg)


def seen_matrix(views: list[View], cfg: MiningConfig) -> np.ndarray:
    """`[N, N]`: row i, the share of view i's ground that each view sees (the diagonal: itself)."""
    stack = ViewStack(views)
    return np.stack([seen_shares(a, views, cfg, stack) for a in views])


def covisible_pairs(views: list[View], seen: np.ndarray, cfg: MiningConfig) -> list[tuple[int, int]]:
    """Positive pairs `(anchor i, positive j)`, i != j: view j covisible with view i (`seen` from
    `seen_matrix`), in one submap or across two. Directed, as retrieval is: a keyframe ahead on the
    path sees little of the ground just in front of the one behind it, which sees most of its."""
    pairs = []
    for i, a in enumerate(views):
        row = covisible(a, views, seen[i], cfg)
        row[i] = False
        pairs += [(i, int(j)) for j in np.flatnonzero(row)]
    return pairs


def far_pairs(views: list[View], seen: np.ndarray, min_distance_m: float) -> list[tuple[int, int]]:
    """Candidate negatives `(i, j)`, i < j: views at least `min_distance_m` apart that share no
    ground either way; a miner ranks them by how alike the current descriptor finds them."""
    centres = np.stack([v.c2w_cv[:3, 3] for v in views])
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    apart = (dist >= min_distance_m) & (seen == 0) & (seen.T == 0)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(apart, 1)), strict=True)]


def hard_negatives(far: list[tuple[int, int]], descriptors: np.ndarray, per_anchor: int) -> list[tuple[int, int]]:
    """For each anchor, the `per_anchor` views among its candidate negatives `far` (`far_pairs`,
    taken both ways) that the descriptor finds most alike (unit descriptors `[N, D]`, cosine), most
    alike first: the far-apart places the current descriptor confuses."""
    others: dict[int, list[int]] = {}
    for i, j in far:
        others.setdefault(i, []).append(j)
        others.setdefault(j, []).append(i)
    chosen = []
    for i in sorted(others):
        js = np.array(others[i])
        order = np.argsort(-(descriptors[js] @ descriptors[i]), kind="stable")[:per_anchor]
        chosen += [(i, int(j)) for j in js[order]]
    return chosen
