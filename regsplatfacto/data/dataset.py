"""The training dataset and datamanager: nerfstudio's full-image pipeline plus per-keyframe MVS
priors (depth and normals) as tensors in each batch."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.data.datasets.base_dataset import InputDataset

from regsplatfacto.upstream import PriorCachingDatamanager
from splatmap.submap import SubmapFormatError


def load_prior(path: Path, shape: tuple[int, ...], what: str) -> torch.Tensor:
    """A prior map from `.npy` as float32 of `shape` ([H, W, 1] depth in metres, 0 = invalid;
    [H, W, 3] unit normals in the OpenCV camera frame, 0 = invalid); raises naming the file."""
    try:
        arr = np.load(path)
    except Exception as err:  # numpy raises several types for broken files
        raise SubmapFormatError(f"{path}: {what} prior cannot be read ({err})") from err
    arr = np.asarray(arr, dtype=np.float32).reshape(arr.shape[0], arr.shape[1], -1) if arr.ndim in (2, 3) else arr
    if arr.shape != shape:
        raise SubmapFormatError(f"{path}: {what} prior has shape {arr.shape}, the image needs {shape}")
    if not np.all(np.isfinite(arr)):
        raise SubmapFormatError(f"{path}: {what} prior holds NaN or infinite values (use 0 for invalid)")
    return torch.from_numpy(arr)


class RegDataset(InputDataset):
    """Adds `depth_prior [H, W, 1]` and `normal_prior [H, W, 3]` to a batch when the submap has them."""

    def get_metadata(self, data: dict) -> dict:
        out = {}
        idx = data["image_idx"]
        h, w = data["image"].shape[:2]
        for key, name, channels in (("depth_filenames", "depth_prior", 1), ("normal_filenames", "normal_prior", 3)):
            paths = self.metadata.get(key)
            if paths is not None:
                out[name] = load_prior(paths[idx], (h, w, channels), name.replace("_prior", ""))
        return out


class RegDatamanager(PriorCachingDatamanager, FullImageDatamanager[RegDataset]):
    """`FullImageDatamanager` over `RegDataset` (the generic argument picks the dataset class), with
    the priors cached on the model's device beside the images."""

    device_keys = ("depth_prior", "normal_prior")

    def next_train(self, step: int):
        """nerfstudio's next training view, with its image size as host ints in the camera's
        metadata (`image_size_hw`), so the model need not read it back from the GPU."""
        camera, data = super().next_train(step)
        cpu = self.train_dataset.cameras
        i = camera.metadata["cam_idx"]
        camera.metadata["image_size_hw"] = (int(cpu.height[i, 0]), int(cpu.width[i, 0]))
        return camera, data


@dataclass
class RegDatamanagerConfig(FullImageDatamanagerConfig):
    _target: type = field(default_factory=lambda: RegDatamanager)

    def __post_init__(self):
        # ns-train names the run after `datamanager.data`, which stays unset when the path comes
        # through the dataparser (`metric-submap --data submap_003`); mirror it so runs are named
        # after their submap instead of "unnamed".
        if self.data is None and getattr(self.dataparser, "data", None) not in (None, Path()):
            self.data = self.dataparser.data
