"""Reconstruction metrics of a trained submap (paper Table I): photometric quality on the held-out
keyframes and the Chamfer distance between the rendered geometry and the LiDAR cloud.

Chamfer (metres): every keyframe's rendered expected depth (pixels with accumulation > 0.5) is
back-projected into the submap frame (whatever frame the run trained in); the LiDAR cloud is
restricted to points some keyframe sees (the same z-buffer test that colours the seeds).
accuracy = mean distance rendered → LiDAR, completeness = mean distance LiDAR → rendered,
chamfer = (accuracy + completeness) / 2.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from nerfstudio.pipelines.base_pipeline import Pipeline
from scipy.spatial import cKDTree

from regsplatfacto.data.lidar_colours import colour_points
from splatmap.camera import points_from_depth, w2c_cv_from_c2w_gl
from splatmap.submap import load_submap, read_lidar

MAX_POINTS_PER_VIEW = 50_000


@torch.no_grad()
def rendered_points(pipeline: Pipeline, min_accumulation: float = 0.5, seed: int = 0) -> np.ndarray:
    """Submap-frame points `[M, 3]` back-projected from the rendered depth of every keyframe (mapped
    back through the dataparser's transform and scale, so a normalised nerfstudio-data run is
    measured in metres too)."""
    model = pipeline.model
    outputs = pipeline.datamanager.train_dataparser_outputs
    T = torch.eye(4)
    T[:3] = outputs.dataparser_transform
    to_submap = torch.linalg.inv(T).to(model.device)
    scale = float(outputs.dataparser_scale)
    gen = torch.Generator().manual_seed(seed)
    pts = []
    for dataset in (pipeline.datamanager.train_dataset, pipeline.datamanager.eval_dataset):
        cameras = dataset.cameras.to(model.device)
        for i in range(len(cameras)):
            cam = cameras[i : i + 1]
            out = model.get_outputs_for_camera(cam)
            K = cam.get_intrinsics_matrices()[0]
            p = points_from_depth(out["depth"], K)[out["accumulation"][..., 0] > min_accumulation]
            if len(p) > MAX_POINTS_PER_VIEW:
                p = p[torch.randperm(len(p), generator=gen)[:MAX_POINTS_PER_VIEW].to(p.device)]
            c2w = torch.linalg.inv(w2c_cv_from_c2w_gl(cam.camera_to_worlds)[0])
            p = (p @ c2w[:3, :3].T + c2w[:3, 3]) / scale
            pts.append((p @ to_submap[:3, :3].T + to_submap[:3, 3]).cpu().numpy())
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def chamfer(rendered: np.ndarray, lidar: np.ndarray) -> dict:
    """Accuracy, completeness and their mean (metres) between two point sets."""
    if len(rendered) == 0 or len(lidar) == 0:
        return {"accuracy": math.inf, "completeness": math.inf, "chamfer": math.inf}
    acc = float(cKDTree(lidar).query(rendered)[0].mean())
    comp = float(cKDTree(rendered).query(lidar)[0].mean())
    return {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp)}


@torch.no_grad()
def photometric(pipeline: Pipeline) -> dict:
    """Mean PSNR, SSIM and LPIPS (None without its weights) over the held-out keyframes."""
    model = pipeline.model
    rows = []
    dm = pipeline.datamanager
    for i in range(len(dm.eval_dataset)):
        camera = dm.eval_dataset.cameras[i : i + 1].to(model.device)
        batch = dm.eval_dataset.get_data(i, image_type="float32")
        outputs = model.get_outputs_for_camera(camera)
        metrics, _ = model.get_image_metrics_and_images(outputs, batch)
        rows.append(metrics)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("psnr", "ssim", "lpips")}
    if math.isnan(mean["lpips"]):
        mean["lpips"] = None
    mean["eval_keyframes"] = len(rows)
    return mean


def reconstruction_metrics(pipeline: Pipeline) -> dict:
    """Table I's metrics of one trained submap (see the module docstring)."""
    data = pipeline.datamanager.config.dataparser.data
    submap = load_submap(data, check_images=False)
    lidar = read_lidar(submap.lidar_path)
    _, seen = colour_points(lidar, submap.keyframes)
    out = {"submap": submap.root.name, "gaussians": int(pipeline.model.num_points)}
    out.update(photometric(pipeline))
    out.update(chamfer(rendered_points(pipeline), lidar[seen]))
    out["lidar_points_seen"] = int(seen.sum())
    return out
