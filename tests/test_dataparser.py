"""The `metric-submap` dataparser: loading through nerfstudio, the metric frame, and every bad input."""

from __future__ import annotations

import json
import shutil
from importlib.metadata import entry_points

import numpy as np
import pytest
import torch
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanagerConfig

from regsplatfacto.data.dataparser import MetricSubmapDataParserConfig, split_indices
from splatmap.ply import read_points_ply, write_points_ply
from splatmap.submap import SubmapFormatError


def _parse(path, split="train", **kw):
    return MetricSubmapDataParserConfig(data=path, **kw).setup().get_dataparser_outputs(split)


def test_registered_as_nerfstudio_dataparser():
    eps = {ep.name: ep for ep in entry_points(group="nerfstudio.dataparser_configs")}
    assert "metric-submap" in eps
    from nerfstudio.configs.dataparser_configs import all_dataparsers

    assert isinstance(all_dataparsers["metric-submap"], MetricSubmapDataParserConfig)


def test_loads_tiny_submap_through_the_datamanager(tiny_world):
    root = tiny_world / "submap_000"
    cfg = FullImageDatamanagerConfig(dataparser=MetricSubmapDataParserConfig(data=root))
    dm = cfg.setup(device="cpu", test_mode="val")
    camera, batch = dm.next_train(0)
    meta = json.loads((root / "transforms.json").read_text())
    assert batch["image"].shape == (meta["h"], meta["w"], 3)
    assert len(dm.train_dataset) == 7 and len(dm.eval_dataset) == 1
    out = dm.train_dataparser_outputs
    # The metric frame is kept: identity transform, unit scale, poses exactly as in transforms.json.
    assert out.dataparser_scale == 1.0 and torch.equal(out.dataparser_transform, torch.eye(4)[:3])
    train_frames = [meta["frames"][i] for i in split_indices(len(meta["frames"]), "train", "interval", 8)]
    expected = torch.tensor([f["transform_matrix"] for f in train_frames], dtype=torch.float32)[:, :3]
    torch.testing.assert_close(out.cameras.camera_to_worlds, expected)
    xyz, _ = read_points_ply(root / "lidar.ply")
    torch.testing.assert_close(out.metadata["points3D_xyz"], torch.from_numpy(xyz))
    rgb = out.metadata["points3D_rgb"]
    assert rgb.shape == (len(xyz), 3) and rgb.dtype == torch.uint8 and rgb.float().std() > 1.0
    lo, hi = out.scene_box.aabb
    assert torch.all(out.metadata["points3D_xyz"] >= lo) and torch.all(out.metadata["points3D_xyz"] <= hi)
    assert out.metadata["gt_depth_filenames"] is not None and out.metadata["depth_filenames"] is None


def test_eval_split_for_small_submaps():
    assert split_indices(8, "val", "interval", 8) == [4]
    assert split_indices(5, "val", "interval", 8) == [2]
    assert split_indices(5, "train", "interval", 8) == [0, 1, 3, 4]
    assert split_indices(2, "val", "interval", 8) == [0, 1]  # too small to hold one out
    assert split_indices(20, "val", "interval", 8) == [4, 12]
    assert split_indices(6, "train", "all", 8) == list(range(6))


@pytest.fixture
def submap_copy(tiny_world, tmp_path):
    dst = tmp_path / "submap"
    shutil.copytree(tiny_world / "submap_001", dst)
    return dst


def _edit(root, fn):
    path = root / "transforms.json"
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


def test_missing_image(submap_copy):
    (submap_copy / "images" / "kf_0003.png").unlink()
    with pytest.raises(SubmapFormatError, match=r"frame 3 \(images/kf_0003.png\).*does not exist"):
        _parse(submap_copy)


def test_unreadable_image(submap_copy):
    (submap_copy / "images" / "kf_0002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(SubmapFormatError, match=r"frame 2 .*kf_0002.png cannot be read"):
        _parse(submap_copy)


def test_image_size_disagrees_with_intrinsics(submap_copy):
    _edit(submap_copy, lambda m: m.update(w=m["w"] + 2))
    with pytest.raises(SubmapFormatError, match=r"frame 0 .* is 96x72 but the intrinsics say 98x72"):
        _parse(submap_copy)


def test_non_orthonormal_rotation(submap_copy):
    def skew(meta):
        meta["frames"][5]["transform_matrix"][0][0] *= 1.05

    _edit(submap_copy, skew)
    with pytest.raises(SubmapFormatError, match=r"frame 5 .*not orthonormal"):
        _parse(submap_copy)


def test_reflection_is_not_a_rotation(submap_copy):
    def mirror(meta):
        for row in meta["frames"][1]["transform_matrix"][:3]:
            row[0] = -row[0]

    _edit(submap_copy, mirror)
    with pytest.raises(SubmapFormatError, match=r"frame 1 .*reflection"):
        _parse(submap_copy)


def test_nan_lidar_points(submap_copy):
    xyz, _ = read_points_ply(submap_copy / "lidar.ply")
    xyz[[3, 7, 11]] = np.nan
    write_points_ply(submap_copy / "lidar.ply", xyz)
    with pytest.raises(SubmapFormatError, match=r"lidar.ply: 3 of \d+ LiDAR points are NaN or infinite"):
        _parse(submap_copy)


def test_empty_lidar(submap_copy):
    write_points_ply(submap_copy / "lidar.ply", np.zeros((0, 3), np.float32))
    with pytest.raises(SubmapFormatError, match=r"lidar.ply: the LiDAR cloud is empty"):
        _parse(submap_copy)


def test_missing_lidar_and_transforms(submap_copy):
    (submap_copy / "lidar.ply").unlink()
    with pytest.raises(SubmapFormatError, match=r"ply_file_path .*lidar.ply does not exist"):
        _parse(submap_copy)
    (submap_copy / "transforms.json").unlink()
    with pytest.raises(SubmapFormatError, match=r"transforms.json does not exist: not a submap folder"):
        _parse(submap_copy)


def test_empty_submap(submap_copy):
    _edit(submap_copy, lambda m: m.update(frames=[]))
    with pytest.raises(SubmapFormatError, match=r"no frames \(an empty submap\)"):
        _parse(submap_copy)


def test_priors_on_some_keyframes_only(submap_copy):
    np.save(submap_copy / "depth0.npy", np.ones((72, 96), np.float32))
    _edit(submap_copy, lambda m: m["frames"][0].update(depth_file_path="depth0.npy"))
    with pytest.raises(SubmapFormatError, match=r"keyframes \[.*'kf_0001'.*\] have no depth file"):
        _parse(submap_copy)
