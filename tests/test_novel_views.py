"""Views rendered away from the trajectory for 6DGS training (issue #7): poses follow the terrain
and stay level, unmapped ground and views that look off the map are rejected, and training records
what it rendered."""

import json

import numpy as np
import pytest
import torch

from reloc.pose.backbone import make_backbone
from reloc.pose.novel_views import GroundHeight, NovelViewConfig, cell_coverage, render_novel_views, sample_poses
from reloc.pose.rays import RayConfig
from reloc.pose.scene import GaussianScene
from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig, TrainingViews, train_sixdgs

UP = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
K = torch.tensor([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])  # 64 x 48


def _terrain(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 0.1 * x + 0.05 * y


def _ground(x0=0.0, x1=10.0, y0=-5.0, y1=5.0, step=0.1, seed=0) -> GaussianScene:
    """Grey-textured Gaussians on the sloped plane `_terrain` over [x0, x1] x [y0, y1]."""
    xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    xyz = np.stack([xs, ys, _terrain(xs, ys)], -1).reshape(-1, 3)
    rgb = np.random.default_rng(seed).uniform(0.2, 0.8, (len(xyz), 1)).repeat(3, 1)
    return GaussianScene.from_points(torch.from_numpy(xyz).float(), torch.from_numpy(rgb).float())


def _level_camera(x: float, y: float, height: float, yaw_deg: float = 0.0) -> torch.Tensor:
    """c2w_cv of a level camera `height` above `_terrain` at (x, y), heading `yaw_deg` from +x."""
    a = np.radians(yaw_deg)
    fwd, left = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([-left, -UP.numpy(), fwd], 1)  # OpenCV: x right, y down, z forward
    c2w[:3, 3] = [x, y, _terrain(np.array(x), np.array(y)) + height]
    return torch.from_numpy(c2w).float()


def test_poses_keep_their_height_above_the_terrain_and_stay_level():
    scene = _ground()
    keyframes = torch.stack([_level_camera(x, 0.0, 1.5) for x in (2.0, 5.0, 8.0)])
    cfg = NovelViewConfig(count=300, max_offset=0.6, max_height=0.0, max_pitch_deg=0.0, ground_radius=0.1)
    ground = GroundHeight(scene, UP, radius=cfg.ground_radius * 10.0)
    poses, mapped = sample_poses(keyframes, ground, 10.0, 300, cfg, torch.Generator().manual_seed(0))
    c = poses[:, :3, 3].double().numpy()
    # Moved up to 6 m sideways: some leave the 10 m x 10 m patch. Those well off it are unmapped,
    # those well on it mapped, and the mapped ones sit 1.5 m above the slope.
    inside = (c[:, 0] > 0.3) & (c[:, 0] < 9.7) & (np.abs(c[:, 1]) < 4.7)
    outside = (c[:, 0] < -1.1) | (c[:, 0] > 11.1) | (np.abs(c[:, 1]) > 6.1)
    assert inside.sum() > 50 and outside.sum() > 10
    assert mapped[torch.from_numpy(inside)].all() and not mapped[torch.from_numpy(outside)].any()
    m = mapped.numpy()
    np.testing.assert_allclose(c[inside, 2] - _terrain(c[inside, 0], c[inside, 1]), 1.5, atol=0.02)
    # Near the edge the Gaussians all lie to one side: off by at most the slope over the radius.
    np.testing.assert_allclose(c[m, 2] - _terrain(c[m, 0], c[m, 1]), 1.5, atol=0.12)
    offsets = np.linalg.norm(c[:, :2] - keyframes[:, :2, 3].numpy()[:, None], axis=-1).min(0)
    assert offsets.max() <= 6.0 + 1e-4 and offsets.max() > 4.0
    R = poses[:, :3, :3].double()
    eye = torch.eye(3, dtype=torch.float64).expand(300, 3, 3)
    torch.testing.assert_close(R.transpose(1, 2) @ R, eye, atol=1e-5, rtol=0)
    assert (R[:, :, 0] @ UP).abs().max() < 1e-5 and (R[:, :, 2] @ UP).abs().max() < 1e-5  # no roll, no pitch
    headings = torch.atan2(R[:, 1, 2], R[:, 0, 2])
    assert headings.min() < -2.5 and headings.max() > 2.5  # any heading (max_yaw_deg 180)


def test_cell_coverage_counts_the_cells_the_map_reaches():
    scene = _ground()
    ahead = _level_camera(1.0, 0.0, 1.5)
    away = _level_camera(1.0, 0.0, 1.5, yaw_deg=180.0)
    # Looking ahead, the ground's far edge (9 m off, 0.6 m below the camera) projects at row
    # 24 + 40 * 0.6 / 9 = 26.7 and the ground fills the rows below: cell rows 6-11 of 12, less
    # the far rows' corners (the 10 m wide patch is narrower than the 14 m the view spans there).
    # Looking back, past the patch's edge 1 m behind, it sees almost nothing.
    cov = cell_coverage(scene.means, torch.stack([ahead, away]), K, 64, 48)
    assert 0.4 <= float(cov[0]) <= 0.5 and float(cov[1]) < 0.1
    down = _level_camera(5.0, 0.0, 1.5).clone()
    down[:3, :3] = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # looking straight down
    assert float(cell_coverage(scene.means, down[None], K, 64, 48)[0]) == 1.0


def test_rendered_views_look_at_the_map():
    scene = _ground(x0=0.0, x1=12.0)
    keyframes = torch.stack([_level_camera(x, 0.0, 1.5) for x in (1.0, 3.0, 5.0)])
    cfg = NovelViewConfig(count=6, max_offset=0.3, max_yaw_deg=90.0, render_short_side=48, seed=1)
    images, poses, tries = render_novel_views(scene, keyframes, K, 64, 48, 10.0, cfg)
    assert images.shape == (6, 48, 64, 3) and images.dtype == np.uint8 and poses.shape == (6, 4, 4)
    assert tries >= 6
    # Every kept view sees the ground patch over at least the least-covered quarter of the
    # keyframes' share: none looks back past the patch's near edge.
    kf_share = cell_coverage(scene.means, keyframes, K, 64, 48).quantile(0.25)
    assert (cell_coverage(scene.means, poses, K, 64, 48) >= kf_share).all()
    assert ((images > 0).any(-1).mean((1, 2)) > 0.3).all()  # the sky renders black, the ground not


def test_training_with_rendered_views_records_them(tmp_path):
    scene = _ground(x0=0.0, x1=9.0, y0=-3.0, y1=3.0)
    K_big = torch.tensor([[80.0, 0, 64], [0, 80.0, 48], [0, 0, 1]])  # 128 x 96
    keyframes = torch.stack([_level_camera(x, y, 1.5) for x in (1.0, 3.0, 5.0) for y in (-1.0, 1.0)])
    images = np.stack([np.full((96, 128, 3), 100 + 20 * i, np.uint8) for i in range(len(keyframes))])
    views = TrainingViews(images, K_big, keyframes, [f"kf{i}" for i in range(len(keyframes))])
    cfg = SixDGSConfig(short_side=96, width=32, rays=RayConfig(cells=8, max_gaussians=100, min_views=1))
    tcfg = TrainConfig(steps=2, batch=2, novel=NovelViewConfig(count=3, max_yaw_deg=60.0, render_short_side=48))
    backbone = make_backbone("effnet_lite0", cfg.short_side)
    train_sixdgs(scene, views, backbone, tmp_path / "m.pt", cfg, tcfg, progress=False)
    summary = json.loads((tmp_path / "m.json").read_text())
    assert summary["source"]["novel_views"]["wanted"] == 3 and summary["source"]["novel_views"]["rendered"] == 3
    assert summary["train"]["novel"]["count"] == 3
    # A checkpoint from before rendered views existed loads as keyframes-only.
    old = {k: v for k, v in TrainConfig(steps=2).to_dict().items() if k != "novel"}
    assert TrainConfig.from_dict(old) == TrainConfig(steps=2)
    with pytest.raises(ValueError, match="other settings"):
        train_sixdgs(scene, views, backbone, tmp_path / "m.pt", cfg, TrainConfig(steps=2, batch=2), progress=False)


@pytest.mark.parametrize("bad", [dict(up=(0.0, 0.0, 0.0)), dict(min_coverage=1.5), dict(count=-1)])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError, match="NovelViewConfig"):
        NovelViewConfig(**bad)
