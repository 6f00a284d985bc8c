"""6DGS (issue #7): ray targets, one-ray-per-Gaussian selection, patch soft-argmax, exact resume,
and pose estimates on held-out keyframes of a `tiny` world far better than random poses."""

import numpy as np
import pytest
import torch

from benchmarks.gpu.bundle import strip_module
from regsplatfacto.data.lidar_colours import colour_points
from reloc.pose.backbone import PatchFeatures, make_backbone
from reloc.pose.rays import RayConfig, RaySet
from reloc.pose.scene import GaussianScene
from reloc.pose.sixdgs import SixDGSConfig, estimate_pose, soft_argmax_pixels, top_rays_one_per_gaussian
from reloc.pose.sixdgs_train import (
    TrainConfig,
    TrainingViews,
    load_sixdgs,
    ray_targets,
    train_sixdgs,
    views_from_submap,
)
from splatmap.camera import rotation_angle_deg
from splatmap.mapdata import load_map
from splatmap.submap import load_submap, read_lidar

SMALL = SixDGSConfig(short_side=128, width=128, rays=RayConfig(cells=20, max_gaussians=600))


def _camera(centre) -> torch.Tensor:
    """c2w_cv of a camera at `centre` looking along +x (OpenCV: z forward = +x, y down = -z)."""
    c2w = torch.eye(4)
    c2w[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c2w[:3, 3] = torch.tensor(centre)
    return c2w


def test_ray_targets_follow_distance_to_camera_and_visibility():
    K = torch.tensor([[50.0, 0, 50], [0, 50.0, 40], [0, 0, 1]])
    views = TrainingViews(np.zeros((1, 80, 100, 3), np.uint8), K, _camera([0.0, 0.0, 0.0])[None], ["kf"])
    o = torch.tensor([[5.0, 0, 0], [5.0, 0, 0], [2.0, 1, 0], [-5.0, 0, 0]])
    d = torch.nn.functional.normalize(torch.tensor([[-1.0, 0, 0], [-1.0, 0.3, 0], [1.0, 0, 0], [1.0, 0, 0]]), dim=-1)
    rays = RaySet(o, d, torch.zeros(4, 3), torch.arange(4), o.clone())
    t = ray_targets(rays, views, (4, 5), width_m=1.0)
    s = t.scores[0]
    # Ray 0 passes through the centre: the largest target. Ray 1 misses by 5 sin(16.7 deg) = 1.44 m:
    # target ratio (1 - tanh(1.44)) / 1. Ray 2 points away (its half-line stays 1 m off at best).
    # Ray 3's Gaussian is behind the camera: no target and no patch.
    miss = 5 * np.sin(np.arctan(0.3))
    np.testing.assert_allclose(float(s[1] / s[0]), 1 - np.tanh(miss), rtol=1e-5)
    np.testing.assert_allclose(float(s[2] / s[0]), 1 - np.tanh(np.sqrt(1 + 4)), rtol=1e-5)
    assert s[3] == 0 and t.patch[0, 3] == -1
    np.testing.assert_allclose(float(s.sum()), 4 * 5, rtol=1e-6)  # the softmax budget M
    # Gaussian 0 at (5, 0, 0) projects to the principal point (50, 40): patch row 2, column 2 of 4x5.
    assert int(t.patch[0, 0]) == 2 * 5 + 2


def test_top_rays_keep_each_gaussians_best_ray():
    scores = torch.tensor([0.9, 0.8, 0.1, 0.7, 0.95, 0.2])
    gaussian = torch.tensor([0, 0, 1, 1, 2, 2])
    top = top_rays_one_per_gaussian(scores, gaussian, k=2)
    assert top.tolist() == [4, 0]
    assert top_rays_one_per_gaussian(scores, gaussian, k=10).tolist() == [4, 0, 3]


def test_soft_argmax_returns_patch_centre_of_a_peak():
    h, w = 3, 4
    pixels = torch.stack(
        torch.meshgrid(torch.arange(h) * 10.0 + 5, torch.arange(w) * 10.0 + 5, indexing="ij")[::-1], -1
    ).reshape(-1, 2)
    patches = PatchFeatures(torch.zeros(1, h * w, 1), pixels, (h, w))
    logits = torch.full((h * w, 2), -30.0)
    logits[1 * w + 2, 0] = 0.0  # ray 0 peaks at row 1, col 2
    logits[0 * w + 0, 1] = logits[0 * w + 1, 1] = 0.0  # ray 1 splits between two neighbours
    logits[2 * w + 3, 1] = 5.0  # ...unless a far patch is stronger: only its 3x3 window counts
    out = soft_argmax_pixels(logits, patches)
    np.testing.assert_allclose(out[0].numpy(), [25.0, 15.0], atol=1e-4)
    np.testing.assert_allclose(out[1].numpy(), [35.0, 25.0], atol=1e-3)


@pytest.fixture(scope="module")
def tiny_submap(tiny_world):
    entry = {e.name: e for e in load_map(tiny_world)}["submap_001"]
    sub = load_submap(entry.path)
    xyz = read_lidar(sub.lidar_path)
    rgb, seen = colour_points(xyz, sub.keyframes)
    scene = GaussianScene.from_points(torch.from_numpy(xyz[seen]).float(), torch.from_numpy(rgb[seen]).float() / 255)
    return scene, views_from_submap(entry.path)


def _split(views: TrainingViews, held_out: list[int]) -> tuple[TrainingViews, TrainingViews]:
    keep = [i for i in range(len(views.names)) if i not in held_out]
    pick = lambda idx: TrainingViews(views.images[idx], views.K, views.c2w_cv[idx], [views.names[i] for i in idx])
    return pick(keep), pick(held_out)


def test_training_resumes_exactly(tiny_submap, tmp_path, monkeypatch):
    scene, views = tiny_submap
    backbone = make_backbone("effnet_lite0", SMALL.short_side)
    tcfg = TrainConfig(steps=4, batch=2, save_every=2)
    full = train_sixdgs(scene, views, backbone, tmp_path / "full.pt", SMALL, tcfg, progress=False)

    calls = {"n": 0}
    step = torch.optim.AdamW.step

    def crash_on_third(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return step(self, *a, **k)

    monkeypatch.setattr(torch.optim.AdamW, "step", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        train_sixdgs(scene, views, backbone, tmp_path / "cut.pt", SMALL, tcfg, progress=False)
    monkeypatch.setattr(torch.optim.AdamW, "step", step)
    assert torch.load(tmp_path / "cut.pt", weights_only=False)["step"] == 2
    resumed = train_sixdgs(scene, views, backbone, tmp_path / "cut.pt", SMALL, tcfg, progress=False)
    for (name, a), b in zip(full.state_dict().items(), resumed.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, msg=name)
    loaded = load_sixdgs(tmp_path / "cut.pt")
    torch.testing.assert_close(loaded.state_dict()["key.weight"], full.state_dict()["key.weight"])
    with pytest.raises(ValueError, match="other settings"):
        train_sixdgs(scene, views, backbone, tmp_path / "cut.pt", SMALL, TrainConfig(steps=5), progress=False)
    # The GPU harness carries modules without their optimizer state: the same model, a smaller file.
    strip_module(tmp_path / "full.pt", tmp_path / "carried.pt")
    assert (tmp_path / "carried.pt").stat().st_size < (tmp_path / "full.pt").stat().st_size
    carried = load_sixdgs(tmp_path / "carried.pt").state_dict()
    assert carried.keys() == full.state_dict().keys()
    for name, value in full.state_dict().items():
        torch.testing.assert_close(carried[name], value, msg=name)


def test_improved_mode_beats_random_poses_on_held_out_keyframes(tiny_submap, tmp_path):
    """Trained on 6 of the 8 keyframes, the improved mode places the 2 held-out ones far closer
    than random poses in the submap do, and recovers the training views' poses to about a degree."""
    scene, views = tiny_submap
    train, held = _split(views, [2, 6])
    backbone = make_backbone("effnet_lite0", SMALL.short_side)
    model = train_sixdgs(
        scene, train, backbone, tmp_path / "m.pt", SMALL, TrainConfig(steps=200, batch=4), progress=False
    )
    K = views.K.double()

    def errors(v: TrainingViews, mode: str):
        t, r = [], []
        for img, gt in zip(v.images, v.c2w_cv.double().numpy(), strict=True):
            est = estimate_pose(model, backbone(img[None]), K, mode)
            assert est.ok, est.failure
            assert 0.0 <= est.confidence <= 1.0
            t.append(np.linalg.norm(est.c2w_cv[:3, 3] - gt[:3, 3]))
            r.append(float(rotation_angle_deg(est.c2w_cv[:3, :3], gt[:3, :3])))
        return np.array(t), np.array(r)

    centres = views.c2w_cv[:, :3, 3].numpy()
    rng = np.random.default_rng(0)
    random_err = [
        np.linalg.norm(rng.uniform(centres.min(0) - 5, centres.max(0) + 5) - c)
        for c in held.c2w_cv[:, :3, 3].numpy()
        for _ in range(200)
    ]
    t_held, _ = errors(held, "improved")
    assert np.median(t_held) < 0.4 * np.median(random_err), (t_held, np.median(random_err))
    t_train, r_train = errors(train, "improved")
    assert np.median(t_train) < 0.5 and np.median(r_train) < 3.0, (t_train, r_train)
    t_paper, r_paper = errors(held, "paper")
    assert np.median(t_paper) < 0.5 * np.median(random_err), t_paper
