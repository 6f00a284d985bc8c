"""The `metric-submap` nerfstudio dataparser: one submap folder (docs/data_format.md), kept in its
own metric frame — no re-orientation, no centring, no scaling (identity dataparser transform,
scale 1) — with the aggregated LiDAR cloud as seed points and the MVS priors in the metadata."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.utils.rich_utils import CONSOLE

from regsplatfacto.data.lidar_colours import colour_points
from splatmap.submap import TRANSFORMS, Keyframe, Submap, SubmapFormatError, load_submap, read_lidar


@dataclass
class MetricSubmapDataParserConfig(DataParserConfig):
    """A metric submap: keyframes + camera-to-submap poses + aggregated LiDAR (+ MVS priors)."""

    _target: type = field(default_factory=lambda: MetricSubmap)
    data: Path = Path()
    """The submap folder (holding transforms.json)."""
    eval_mode: Literal["interval", "all"] = "interval"
    """"interval": every `eval_interval`-th keyframe is held out for evaluation (the middle one in a
    submap of at most `eval_interval` keyframes; none below 3 keyframes); "all": train and evaluate
    on every keyframe."""
    eval_interval: int = 8
    colour_lidar: bool = True
    """Colour the LiDAR seed points from the training keyframes (else Gaussians start with random colours)."""
    scene_box_margin: float = 2.0
    """Metres added around the LiDAR and camera bounds for the scene box."""


def split_indices(n: int, split: str, mode: str, interval: int) -> list[int]:
    """Keyframe indices of `split` ("train", or "val"/"test" = the held-out keyframes)."""
    if mode == "all" or n < 3:
        return list(range(n))
    held_out = [n // 2] if n <= interval else [i for i in range(n) if i % interval == interval // 2]
    if split == "train":
        return [i for i in range(n) if i not in held_out]
    return held_out


class MetricSubmap(DataParser):
    config: MetricSubmapDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        submap = load_submap(self.config.data)
        n = len(submap.keyframes)
        if n < 3 and self.config.eval_mode == "interval":
            CONSOLE.print(f"[yellow]{submap.root}: only {n} keyframes; evaluating on the training keyframes")
        indices = split_indices(n, split, self.config.eval_mode, self.config.eval_interval)
        train = [
            submap.keyframes[i] for i in split_indices(n, "train", self.config.eval_mode, self.config.eval_interval)
        ]
        kfs = [submap.keyframes[i] for i in indices]

        lidar = read_lidar(submap.lidar_path)
        rgb = np.zeros((0, 3), np.uint8)
        if self.config.colour_lidar and split == "train":  # only the training split seeds Gaussians
            rgb, seen = colour_points(lidar, train)
            if not seen.any():
                CONSOLE.print(
                    f"[yellow]{submap.lidar_path}: no LiDAR point is seen by a training keyframe; "
                    "seed colours will be random"
                )
                rgb = np.zeros((0, 3), np.uint8)
            elif not seen.all():
                # Points no keyframe sees (behind the cameras, occluded) take the median colour.
                rgb[~seen] = np.median(rgb[seen], axis=0).astype(np.uint8)
                CONSOLE.print(
                    f"{submap.lidar_path}: {int((~seen).sum())} of {len(lidar)} LiDAR points unseen "
                    "by the training keyframes; they start with the median colour"
                )

        intr = [kf.intrinsics for kf in kfs]
        c2w = torch.tensor(np.stack([kf.c2w_gl[:3, :4] for kf in kfs]), dtype=torch.float32)
        cameras = Cameras(
            camera_to_worlds=c2w,
            fx=torch.tensor([[i.fx] for i in intr], dtype=torch.float32),
            fy=torch.tensor([[i.fy] for i in intr], dtype=torch.float32),
            cx=torch.tensor([[i.cx] for i in intr], dtype=torch.float32),
            cy=torch.tensor([[i.cy] for i in intr], dtype=torch.float32),
            width=torch.tensor([[i.width] for i in intr], dtype=torch.int32),
            height=torch.tensor([[i.height] for i in intr], dtype=torch.int32),
            camera_type=CameraType.PERSPECTIVE,
        )
        lidar_t = torch.from_numpy(lidar)
        metadata = {
            "points3D_xyz": lidar_t,
            "points3D_rgb": torch.from_numpy(rgb),
            "lidar_xyz": lidar_t,  # the full cloud, for the Chamfer loss and reconstruction metrics
            "depth_filenames": _paths(submap, kfs, "depth_path"),
            "normal_filenames": _paths(submap, kfs, "normal_path"),
            "gt_depth_filenames": _paths(submap, kfs, "gt_depth_path"),
            "camera_centres": c2w[:, :3, 3].clone(),  # for the metric scene scale
            "submap": submap.root.name,
        }
        return DataparserOutputs(
            image_filenames=[kf.image_path for kf in kfs],
            cameras=cameras,
            scene_box=_scene_box(submap, lidar, self.config.scene_box_margin),
            metadata=metadata,
            dataparser_transform=torch.eye(4)[:3, :],
            dataparser_scale=1.0,
        )


def _paths(submap: Submap, kfs: list[Keyframe], attr: str) -> list[Path] | None:
    """Per-keyframe files of one kind, or None when no keyframe has one; raises when only some do."""
    paths = [getattr(kf, attr) for kf in kfs]
    if all(p is None for p in paths):
        return None
    missing = [kf.name for kf, p in zip(kfs, paths, strict=True) if p is None]
    if missing:
        raise SubmapFormatError(
            f"{submap.root / TRANSFORMS}: keyframes {missing} have no {attr[:-5]} file while "
            "others do; every keyframe needs one (rerun reloc-mvs)"
        )
    return paths


def _scene_box(submap: Submap, lidar: np.ndarray, margin: float) -> SceneBox:
    centres = np.stack([kf.c2w_gl[:3, 3] for kf in submap.keyframes])
    pts = np.concatenate([lidar, centres])
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    return SceneBox(aabb=torch.tensor(np.stack([lo, hi]), dtype=torch.float32))
