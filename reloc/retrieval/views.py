"""Views of a map rendered at poses a revisit could have, for place recognition from other
headings (`reloc-index --views`).

A map's keyframes all look along its mapping passes; a query from a reverse pass or a crossing
looks at the same ground the other way or from the side, and no keyframe resembles it. The map
holds what is needed to draw that ground from any pose: every keyframe's depth (its MVS prior, or
a generated world's exact depth) and its image. Per submap, the poses are novel-pnp's
(`reloc.pose.novel_pnp.sample_reference_poses`: along the keyframe path at lateral offsets, over
the whole circle of headings, at the rover's camera height and ground-following attitude, none
outside the LiDAR's cover or inside a boulder); each view's depth is the keyframes' depth grids
as one mesh cast from the pose (`reloc.pose.textured.KeyframeMesh`), its colour the keyframes'
pixels that see each point, finest first (`reloc.pose.textured.texture`). Pixels no keyframe sees
(the sky, ground hidden from the mapping pass) take the sky's colour: the keyframes' mean where
their depth is unknown above the horizon (black in the generated worlds). A view whose texture covers less than
`min_coverage` of its rays below the horizon is dropped. No trained map is needed, so every
submap of a map gets views before any Gaussians are trained.

Each view is an index entry of its submap (`reloc.retrieval.mapindex.index_map`), and with
`--adapt` a training sample of the map-adapted head (its depth joins the miner's, so a view is
the positive of the keyframes and views that see its ground from its heading). A view names the
keyframe that sees most of its ground (`keyframe`), which pose methods match against when
retrieval ranks the view first.

On disk (`MAP/retrieval/views/<depth>-<digest of the settings>/<submap>/`): `view_NNNN.png` (the
images), `views.npz` (poses in the world frame, intrinsics, depth at `1 / depth_stride` resolution
for the miner, keyframe names, what they were made from); a submap whose keyframes or depth
changed is rendered again.

Frames: world (map) frame in metres for the saved poses, submap frame inside the renderer;
cameras `c2w_cv` camera-to-frame in OpenCV axes; pixel centres at +0.5.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from PIL import Image
from rich.progress import Progress

from reloc.pose.novel_pnp import NovelPnPConfig, below_horizon, sample_reference_poses
from reloc.pose.textured import KeyframeMesh, TextureConfig, texture
from reloc.retrieval.descriptors import read_rgb
from reloc.retrieval.mining import MiningConfig, View, ViewStack, depth_path, keyframe_depth, seen_shares
from splatmap.camera import c2w_cv_from_gl
from splatmap.mapdata import SubmapEntry, load_map
from splatmap.submap import load_submap, read_lidar

VIEWS_DIR = Path("retrieval") / "views"
"""Where a map's rendered views are saved, relative to the map folder."""
FORMAT = 1


@dataclass(frozen=True)
class RevisitViewConfig:
    """Where the views are rendered and how."""

    depth: Literal["mvs", "gt"] = "mvs"
    """The keyframes' depth the views are drawn from: reloc-mvs priors, or a generated world's exact depth."""
    poses: NovelPnPConfig = field(
        default_factory=lambda: NovelPnPConfig(spacing_m=5.0, lateral_m=(-8.0, 0.0, 8.0), extend_m=15.0, headings=6)
    )
    """The pose sampler's settings (novel-pnp's; its matching settings are unused here): every
    5 m along the path and 15 m beyond its ends (a reverse pass looks back at the submap from
    there), on it and 8 m either side (crossings see it from the side), every 60 degrees of heading."""
    max_side: int = 320
    """Longest image side of a view (the descriptors read ~320x240)."""
    min_coverage: float = 0.5
    """A view is kept when its texture covers this share of its rays below the horizon."""
    texture: TextureConfig = TextureConfig(geometry="keyframes", unseen="drop")
    """Blending and mesh settings (`geometry` and `unseen` are fixed: keyframe meshes, unseen filled)."""
    mesh_side: int = 320
    """The keyframe meshes take every s-th pixel, s = keyframe width // mesh_side (at least 1)."""
    depth_stride: int = 4
    """The saved depth (the miner's) keeps every `depth_stride`-th pixel along each axis."""


@dataclass
class SubmapViews:
    """One submap's rendered views: `images [V, H, W, 3]` uint8, `c2w_cv [V, 4, 4]` camera-to-world,
    `K [3, 3]` at `(H, W)`; `depth [V, H / s, W / s]` float32 z-depth (0 = none) with intrinsics
    `K_depth`; `keyframes [V]`: the keyframe seeing most of each view's ground; `sampled`: poses
    drawn before the coverage check; `folder`: where its images are saved."""

    submap: str
    folder: Path
    images: np.ndarray
    c2w_cv: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    K_depth: np.ndarray
    keyframes: list[str]
    sampled: int

    @property
    def names(self) -> list[str]:
        return [f"view_{i:04d}" for i in range(len(self.c2w_cv))]

    def image_paths(self) -> list[Path]:
        return [self.folder / f"{n}.png" for n in self.names]

    def mining_views(self) -> list[View]:
        """The views as the miner's `View`s (world frame, the saved depth)."""
        return [
            View(self.submap, n, c2w, self.K_depth, d)
            for n, c2w, d in zip(self.names, self.c2w_cv, self.depth, strict=True)
        ]


def _scaled(K: np.ndarray, s: float) -> np.ndarray:
    """Intrinsics of an image resized by `s` (pixel centres at +0.5: coordinates scale)."""
    out = np.array(K, np.float64)
    out[:2] *= s
    return out


def views_dir(map_root: Path, cfg: RevisitViewConfig) -> Path:
    """`MAP/retrieval/views/<digest of the settings>`: views made with other settings sit apart
    (an index built on them still finds its images)."""
    digest = hashlib.blake2b(json.dumps([FORMAT, asdict(cfg)], sort_keys=True).encode(), digest_size=4).hexdigest()
    return Path(map_root) / VIEWS_DIR / f"{cfg.depth}-{digest}"


def _key(entry: SubmapEntry, cfg: RevisitViewConfig) -> dict:
    """What a submap's views depend on: the settings, its keyframes (names, poses, depth files)."""
    sub = load_submap(entry.path, check_images=False)
    rows = []
    for kf in sub.keyframes:
        path = depth_path(kf, cfg.depth)
        stamp = os.stat(path).st_mtime_ns if path is not None and path.is_file() else None
        rows.append([kf.name, np.round(c2w_cv_from_gl(kf.c2w_gl), 4).tolist(), str(path), stamp])
    digest = hashlib.blake2b(json.dumps(rows).encode(), digest_size=8).hexdigest()
    return {
        "format": FORMAT,
        "config": asdict(cfg),
        "keyframes": digest,
        "T_world_submap": entry.T_world_submap.tolist(),
    }


def render_submap_views(
    entry: SubmapEntry, cfg: RevisitViewConfig = RevisitViewConfig(), device: str = "cpu"
) -> SubmapViews:
    """Render `entry`'s views (module docstring); raises naming the keyframe without depth."""
    sub = load_submap(entry.path, check_images=False)
    kfs = sorted(sub.keyframes, key=lambda k: (k.timestamp if k.timestamp is not None else 0.0, k.name))
    images, depths, Ks, c2ws = [], [], [], []
    for kf in kfs:
        depths.append(keyframe_depth(entry.path, kf, cfg.depth))
        images.append(read_rgb(kf.image_path))
        Ks.append(kf.intrinsics.K())
        c2ws.append(c2w_cv_from_gl(kf.c2w_gl))
    images_np, depths_np = np.stack(images), np.stack(depths)
    c2w_kf = np.stack(c2ws)
    h_kf, w_kf = depths_np.shape[1:]
    if images_np.shape[1:3] != (h_kf, w_kf):
        raise ValueError(
            f"{entry.path}: keyframe images are {images_np.shape[2]}x{images_np.shape[1]}, their depth {w_kf}x{h_kf}"
        )
    up = np.asarray(cfg.poses.up, np.float64) / np.linalg.norm(cfg.poses.up)
    sky = np.stack(
        [(d <= 0) & ~below_horizon(c2w, k, w_kf, h_kf, up) for d, c2w, k in zip(depths_np, c2w_kf, Ks, strict=True)]
    )
    fill = images_np[sky].mean(0) / 255 if sky.any() else np.zeros(3)
    dev = torch.device(device)
    kf_images = torch.from_numpy(images_np).to(dev).permute(0, 3, 1, 2).float() / 255
    kf_depths = torch.from_numpy(depths_np)[:, None].to(dev)
    w2c_kf = torch.linalg.inv(torch.from_numpy(c2w_kf)).to(dev)
    K_kf = torch.from_numpy(np.stack(Ks)).to(dev)
    stride = max(1, w_kf // cfg.mesh_side)
    mesh = KeyframeMesh(kf_depths[:, 0].cpu(), w2c_kf.cpu(), K_kf.cpu(), stride, cfg.texture.mesh_max_step)

    scale = min(1.0, cfg.max_side / max(h_kf, w_kf))
    width, height = round(w_kf * scale), round(h_kf * scale)
    K = _scaled(Ks[0], width / w_kf)
    s = cfg.depth_stride
    K_depth = _scaled(K, 1 / s)
    poses = sample_reference_poses(c2w_kf, read_lidar(sub.lidar_path), cfg.poses)
    kf_views = [View(entry.name, kf.name, c2w, k, d) for kf, c2w, k, d in zip(kfs, c2w_kf, Ks, depths_np, strict=True)]
    kf_stack = ViewStack(kf_views)  # once: every view is tested against the same keyframes
    out_images, out_depths, kept, sources = [], [], [], []
    for c2w in poses:
        depth = mesh.depth(c2w, K, width, height)
        colour, seen = texture(torch.from_numpy(depth).float(), K, c2w, kf_images, kf_depths, w2c_kf, K_kf, cfg.texture)
        seen_np = seen.cpu().numpy()
        ground = below_horizon(c2w, K, width, height, up)
        if not ground.any() or seen_np[ground].mean() < cfg.min_coverage:
            continue
        rgb = np.where(seen_np[..., None], colour.cpu().numpy(), fill)
        small = np.where(seen_np, depth, 0.0)[s // 2 :: s, s // 2 :: s].astype(np.float32)
        shares = seen_shares(View(entry.name, "", c2w, K_depth, small), kf_views, MiningConfig(), kf_stack)
        out_images.append((rgb * 255 + 0.5).clip(0, 255).astype(np.uint8))
        out_depths.append(small)
        kept.append(entry.T_world_submap @ c2w)
        sources.append(kfs[int(np.argmax(shares))].name)
    hd, wd = len(range(s // 2, height, s)), len(range(s // 2, width, s))
    return SubmapViews(
        entry.name,
        Path(),
        np.asarray(out_images, np.uint8).reshape(-1, height, width, 3),
        np.asarray(kept, np.float64).reshape(-1, 4, 4),
        K,
        np.asarray(out_depths, np.float32).reshape(-1, hd, wd),
        K_depth,
        sources,
        len(poses),
    )


def save_views(views: SubmapViews, folder: Path, key: dict) -> None:
    """Write `views` to `folder` (images, then `views.npz` last and atomically: a cut write leaves
    no npz, so the submap is rendered again)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "views.npz").unlink(missing_ok=True)  # first: older images must not pass for these
    for old in folder.glob("view_*.png"):
        old.unlink()
    views.folder = folder
    for image, path in zip(views.images, views.image_paths(), strict=True):
        Image.fromarray(image).save(path)
    part = folder / "views.part.npz"
    np.savez(
        part,
        key=json.dumps(key, sort_keys=True),
        c2w_cv=views.c2w_cv,
        K=views.K,
        depth=views.depth.astype(np.float16),
        K_depth=views.K_depth,
        keyframes=np.array(views.keyframes, dtype=str),
        sampled=views.sampled,
    )
    os.replace(part, folder / "views.npz")


def load_views(folder: Path, submap: str, key: dict) -> SubmapViews | None:
    """The views saved in `folder`, or None when there are none, they are unreadable, or they were
    made from other keyframes or settings than `key` says."""
    path = folder / "views.npz"
    try:
        with np.load(path) as z:
            if json.loads(str(z["key"])) != json.loads(json.dumps(key, sort_keys=True)):
                return None
            views = SubmapViews(
                submap,
                folder,
                np.zeros((0,), np.uint8),
                z["c2w_cv"],
                z["K"],
                z["depth"].astype(np.float32),
                z["K_depth"],
                [str(k) for k in z["keyframes"]],
                int(z["sampled"]),
            )
    except (OSError, ValueError, KeyError):
        return None
    if not all(p.is_file() for p in views.image_paths()):
        return None
    return views


def map_revisit_views(
    map_root: Path, cfg: RevisitViewConfig = RevisitViewConfig(), device: str = "cpu"
) -> list[SubmapViews]:
    """Every submap's views, in map.json order: loaded from `views_dir(map_root, cfg) / <submap>` when
    saved there (`views_dir`) for the same keyframes, else rendered and saved (images are on disk,
    `SubmapViews.images` is empty for loaded ones)."""
    root = Path(map_root)
    entries = load_map(root)
    out = []
    with Progress() as progress:
        task = progress.add_task("views at revisit poses", total=len(entries))
        for entry in entries:
            folder = views_dir(root, cfg) / entry.name
            key = _key(entry, cfg)
            views = load_views(folder, entry.name, key)
            if views is None:
                views = render_submap_views(entry, cfg, device)
                save_views(views, folder, key)
            out.append(views)
            progress.advance(task)
    return out
