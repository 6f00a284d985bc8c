"""Writing MVS priors into a submap: `mvs/depth/<kf>.npy` (z-depth, metres, 0 = invalid),
`mvs/normal/<kf>.npy` (unit normals in the OpenCV camera frame, facing the camera, 0 = invalid),
`mvs/mask/<kf>.png` (255 where the depth is valid), linked from transforms.json as each frame's
`depth_file_path`, `normal_file_path` and `mvs_mask_file_path`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from splatmap.camera import normals_from_depth
from splatmap.submap import TRANSFORMS, Keyframe, load_submap


def normals_of(depth: np.ndarray, K: np.ndarray, max_jump: float = 0.05) -> np.ndarray:
    """Camera-frame normals `[H, W, 3]` of a z-depth map `[H, W]` by central differences; 0 where
    undefined: a neighbour without depth, or a depth jump over `max_jump` (relative) to a
    neighbour (an occlusion edge, where the differences span two surfaces)."""
    d = torch.from_numpy(depth.astype(np.float64))[..., None]
    n, ok = normals_from_depth(d, torch.from_numpy(K))
    z = d[..., 0]
    jump = torch.zeros_like(z, dtype=torch.bool)
    c = z[1:-1, 1:-1].clamp_min(1e-9)
    for nb in (z[1:-1, 2:], z[1:-1, :-2], z[2:, 1:-1], z[:-2, 1:-1]):
        jump[1:-1, 1:-1] |= (nb - c).abs() / c > max_jump
    return (n * (ok & ~jump[..., None])).numpy().astype(np.float32)


def write_priors(root: Path, priors: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Save `{keyframe name: (depth [H, W], normals [H, W, 3])}` and link them in transforms.json."""
    root = Path(root)
    (root / "mvs" / "depth").mkdir(parents=True, exist_ok=True)
    (root / "mvs" / "normal").mkdir(parents=True, exist_ok=True)
    (root / "mvs" / "mask").mkdir(parents=True, exist_ok=True)
    meta = json.loads((root / TRANSFORMS).read_text())
    for frame in meta["frames"]:
        name = Path(frame["file_path"]).stem
        if name not in priors:
            continue
        depth, normals = priors[name]
        frame["depth_file_path"] = f"mvs/depth/{name}.npy"
        frame["normal_file_path"] = f"mvs/normal/{name}.npy"
        frame["mvs_mask_file_path"] = f"mvs/mask/{name}.png"
        np.save(root / frame["depth_file_path"], depth.astype(np.float32))
        np.save(root / frame["normal_file_path"], normals.astype(np.float32))
        Image.fromarray(np.where(depth > 0, 255, 0).astype(np.uint8)).save(root / frame["mvs_mask_file_path"])
    (root / TRANSFORMS).write_text(json.dumps(meta, indent=1) + "\n")


def exact_priors(kf: Keyframe) -> tuple[np.ndarray, np.ndarray]:
    """The oracle prior of a synthetic keyframe: its exact depth and the normals of that depth."""
    if kf.gt_depth_path is None:
        raise ValueError(f"{kf.image_path}: no gt_depth_file_path; exact priors exist only for synthetic worlds")
    depth = np.load(kf.gt_depth_path)
    return depth, normals_of(depth, kf.intrinsics.K())


def write_exact_priors(root: Path) -> None:
    """Oracle MVS priors for a synthetic submap (an upper bound for the MVS-supervised variants)."""
    submap = load_submap(root, check_images=False)
    write_priors(root, {kf.name: exact_priors(kf) for kf in submap.keyframes})
