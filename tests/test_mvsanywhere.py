"""The MVSAnywhere backend without MVSAnywhere.

The conversions are checked against analytic geometry: ray-cast renders, a tilted plane's exact
depth, rigid-motion identities. The plumbing of `predict` is checked with a stand-in for MVSA's
`DepthModel` that renders that plane from the tensors it is given, following MVSA's conventions
(pixel centres at +0.5, s0 intrinsics = matching intrinsics / matching_scale). The error paths
(package, checkpoint, config, downloads) are checked as the user would meet them.
"""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch
import torch.utils.model_zoo
from scipy.spatial.transform import Rotation

from reloc.mvs import mvsanywhere as mvsa
from reloc.mvs.backend import SceneBounds, View

MODEL_WH = (640, 480)


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pose(rotvec=(0.0, 0.0, 0.0), centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera-to-world, OpenCV camera axes."""
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    c2w[:3, 3] = centre
    return c2w


def pixel_centres(w: int, h: int) -> np.ndarray:
    """[h, w, 3] homogeneous pixel centres (u + 0.5, v + 0.5, 1)."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.stack([u, v, np.ones_like(u)], axis=-1)


PLANE_N = np.array([0.15, -0.35, 1.0])  # world plane n . X = d, tilted so depth varies across the image
PLANE_D = 4.0


def plane_depth(K: np.ndarray, c2w: np.ndarray, w: int, h: int) -> np.ndarray:
    """Exact z-depth [h, w] of the plane n . X = d seen by a camera: X = c + s R K^-1 p, z-depth = s."""
    rays_cam = pixel_centres(w, h) @ np.linalg.inv(K).T
    rays_world = rays_cam @ c2w[:3, :3].T
    return (PLANE_D - PLANE_N @ c2w[:3, 3]) / (rays_world @ PLANE_N)


def make_view(name: str, w: int, h: int, K: np.ndarray, c2w: np.ndarray, value: float = 0.5) -> View:
    return View(name=name, image=np.full((h, w, 3), value, np.float32), K=K, c2w_cv=c2w)


# ---------------------------------------------------------------------------------- intrinsics


def test_scaled_K_sends_a_3d_point_to_the_same_image_location():
    """Resizing w x h -> w' x h' (align_corners=False) moves the continuous coordinate x to x w'/w;
    the scaled K must agree."""
    K = intrinsics(600.0, 610.0, 351.3, 247.9)  # a 688x512 camera, principal point off-centre
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-2, 2, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(1, 10, 50)]
    uv = (X / X[:, 2:]) @ K.T
    K_small = mvsa.scale_intrinsics(K, (688, 512), MODEL_WH)
    uv_small = (X / X[:, 2:]) @ K_small.T
    np.testing.assert_allclose(uv_small[:, 0], uv[:, 0] * 640 / 688, rtol=0, atol=1e-9)
    np.testing.assert_allclose(uv_small[:, 1], uv[:, 1] * 480 / 512, rtol=0, atol=1e-9)
    # the image corners stay the corners: (0, 0) -> (0, 0) and (688, 512) -> (640, 480)
    for corner, expected in (((0.0, 0.0), (0.0, 0.0)), ((688.0, 512.0), (640.0, 480.0))):
        ray = np.linalg.inv(K) @ [*corner, 1.0]
        np.testing.assert_allclose((K_small @ ray)[:2], expected, atol=1e-9)
    np.testing.assert_allclose(mvsa.scale_intrinsics(K_small, MODEL_WH, (688, 512)), K, atol=1e-12)


def render_texture(K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Ray-cast [h, w, 3] image of an oblique sine texture on the plane z = 3 m, camera at the origin."""
    X = 3.0 * (pixel_centres(w, h) @ np.linalg.inv(K).T)
    phase = 2 * np.pi * (X[..., 0] + 0.6 * X[..., 1]) / 0.25
    grey = 0.5 + 0.35 * np.sin(phase)
    return np.stack([grey, 1.0 - grey, 0.5 + 0.3 * np.cos(phase)], axis=-1).astype(np.float32)


def test_resized_image_matches_a_render_with_the_scaled_K():
    """Image resize and K scaling agree: resizing a 1376x1024 render equals rendering at 640x480 with the scaled K.

    The misconception "pixel centres at integers" would map cx to (cx + 0.5) s - 0.5, about a
    quarter pixel away here. The same comparison must catch that shift.
    """
    K_big = intrinsics(1100.0, 1080.0, 700.3, 495.8)
    big = render_texture(K_big, 1376, 1024)
    resized = mvsa.resize_image(big, MODEL_WH).permute(1, 2, 0).numpy()
    K_small = mvsa.scale_intrinsics(K_big, (1376, 1024), MODEL_WH)
    err = np.abs(resized - render_texture(K_small, *MODEL_WH)).mean()

    sx, sy = 640 / 1376, 480 / 1024
    K_wrong = K_small.copy()
    K_wrong[0, 2], K_wrong[1, 2] = (K_big[0, 2] + 0.5) * sx - 0.5, (K_big[1, 2] + 0.5) * sy - 0.5
    err_wrong = np.abs(resized - render_texture(K_wrong, *MODEL_WH)).mean()
    assert err < 0.004, err
    assert err_wrong > 5 * err, (err, err_wrong)


def test_matching_intrinsics_are_4x4_at_a_quarter_of_the_model_size():
    K = intrinsics(600.0, 610.0, 351.3, 247.9)  # 688x512
    K44, invK44 = mvsa.matching_intrinsics(K, (688, 512), MODEL_WH, 0.25)
    assert K44.shape == invK44.shape == (4, 4)
    np.testing.assert_allclose(K44 @ invK44, np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(K44[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(K44[:, 3], [0, 0, 0, 1])
    # the far image corner (688, 512) of the original lands on the far corner (160, 120) of the matching grid
    ray = np.linalg.inv(K) @ [688.0, 512.0, 1.0]
    np.testing.assert_allclose((K44[:3, :3] @ ray)[:2], [160.0, 120.0], atol=1e-9)
    # MVSA back-projects matching pixel centres (i + 0.5) with invK: pixel (0, 0) is the ray of
    # original pixel (0.5*688/160 ...)
    ray0 = invK44[:3, :3] @ [0.5, 0.5, 1.0]
    np.testing.assert_allclose((K @ ray0)[:2], [0.5 * 688 / 160, 0.5 * 512 / 120], atol=1e-9)


# ---------------------------------------------------------------------------------- poses


def test_extrinsics_are_inverse_rigid_motions_with_points_in_front_at_positive_z():
    c2w = pose(rotvec=(0.3, -1.1, 0.4), centre=(2.0, -1.0, 0.5))
    cam_T_world, world_T_cam = mvsa.mvsa_extrinsics(c2w)
    np.testing.assert_allclose(world_T_cam, c2w)
    np.testing.assert_allclose(cam_T_world @ world_T_cam, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(world_T_cam @ cam_T_world, np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(cam_T_world[3], [0, 0, 0, 1])
    # a point 4 m along the optical axis (plus an offset) sits at those camera coordinates
    X_world = c2w @ [0.3, -0.2, 4.0, 1.0]
    X_cam = cam_T_world @ X_world
    np.testing.assert_allclose(X_cam, [0.3, -0.2, 4.0, 1.0], atol=1e-12)
    assert X_cam[2] > 0


def test_relative_pose_of_a_sideways_step():
    """Camera 2 is camera 1 moved 1 m along camera 1's x axis: a point 5 m ahead of camera 1 is 1 m
    to camera 2's left."""
    c2w_1 = pose(rotvec=(0.2, 0.7, -0.1), centre=(3.0, 1.0, -2.0))
    c2w_2 = c2w_1.copy()
    c2w_2[:3, 3] += c2w_1[:3, 0]
    _cam1_T_world, world_T_cam1 = mvsa.mvsa_extrinsics(c2w_1)
    cam2_T_world, _ = mvsa.mvsa_extrinsics(c2w_2)
    src_cam_T_cur_cam = cam2_T_world @ world_T_cam1  # what MVSA's forward computes
    np.testing.assert_allclose(src_cam_T_cur_cam @ [0.0, 0.0, 5.0, 1.0], [-1.0, 0.0, 5.0, 1.0], atol=1e-12)


# ---------------------------------------------------------------------------------- images and batch


def test_imagenet_normalisation():
    mean, std = np.array(mvsa.IMAGENET_MEAN), np.array(mvsa.IMAGENET_STD)
    img = torch.from_numpy(np.stack([np.full((2, 3), m) for m in mean])).float()
    np.testing.assert_allclose(mvsa.imagenet_normalize(img).numpy(), 0.0, atol=1e-6)
    img = torch.from_numpy(np.stack([np.full((2, 3), m + s) for m, s in zip(mean, std, strict=True)])).float()
    np.testing.assert_allclose(mvsa.imagenet_normalize(img).numpy(), 1.0, atol=1e-6)


def test_batch_has_mvsa_layout_and_keeps_source_order():
    K = intrinsics(600.0, 600.0, 344.0, 256.0)
    ref = make_view("ref", 688, 512, K, pose())
    sources = [
        make_view("s0", 688, 512, K, pose(centre=(1.0, 0.0, 0.0))),
        make_view("s1", 1376, 1024, K * [[2], [2], [1]], pose(centre=(0.0, 1.0, 0.0))),  # another resolution
        make_view("s2", 688, 512, K, pose(centre=(0.0, 0.0, 1.0))),
    ]
    cur, src = mvsa.build_mvsa_batch(ref, sources, MODEL_WH)
    keys = {"image_b3hw", "K_matching_b44", "invK_matching_b44", "cam_T_world_b44", "world_T_cam_b44"}
    assert set(cur) == set(src) == keys
    assert cur["image_b3hw"].shape == (1, 3, 480, 640)
    assert src["image_b3hw"].shape == (1, 3, 3, 480, 640)
    for k in keys - {"image_b3hw"}:
        assert cur[k].shape == (1, 4, 4) and src[k].shape == (1, 3, 4, 4), k
    assert all(t.dtype == torch.float32 for t in (*cur.values(), *src.values()))
    for i, s in enumerate(sources):
        np.testing.assert_allclose(src["world_T_cam_b44"][0, i].numpy(), s.c2w_cv, atol=1e-6)
    # both source resolutions describe the same camera, so their matching intrinsics coincide
    np.testing.assert_allclose(src["K_matching_b44"][0, 1].numpy(), src["K_matching_b44"][0, 0].numpy(), atol=1e-5)
    # a grey 0.5 image becomes (0.5 - mean) / std in every pixel
    expected = (0.5 - np.array(mvsa.IMAGENET_MEAN)) / np.array(mvsa.IMAGENET_STD)
    np.testing.assert_allclose(cur["image_b3hw"][0, :, 100, 200].numpy(), expected, atol=1e-5)
    with pytest.raises(ValueError, match="at least one source"):
        mvsa.build_mvsa_batch(ref, [], MODEL_WH)


def test_cycle_sources_for_fixed_size_volumes():
    views = [make_view(n, 16, 16, np.eye(3), np.eye(4)) for n in "abc"]
    assert [v.name for v in mvsa.cycle_sources(views, 7)] == list("abcabca")
    assert [v.name for v in mvsa.cycle_sources(views, 2)] == list("ab")


# ---------------------------------------------------------------------------------- outputs


REF_WH = (688, 512)
REF_K = intrinsics(560.0, 565.0, 351.3, 247.9)
REF_C2W = pose(rotvec=(0.05, -0.08, 0.02), centre=(0.3, -0.2, 0.1))


def nearest_tolerance(depth_model: np.ndarray) -> float:
    """Largest error of sampling the nearest model pixel: half a model pixel's depth change in x and in y."""
    return 0.5 * (np.abs(np.diff(depth_model, axis=1)).max() + np.abs(np.diff(depth_model, axis=0)).max()) + 1e-5


def test_planar_depth_survives_the_resize_back_and_sky_and_coverage_zero_it():
    K_model = mvsa.scale_intrinsics(REF_K, REF_WH, MODEL_WH)
    depth_model = plane_depth(K_model, REF_C2W, *MODEL_WH)
    sky = np.zeros((480, 640))
    sky[:100] = 0.9  # top 100 model rows are sky
    coverage = np.ones((120, 160), bool)
    coverage[:, :40] = False  # no source sees the left quarter (matching grid)
    depth_model_bad = depth_model.copy()
    depth_model_bad[300, 501] = np.nan  # a non-finite pixel is invalid too
    outputs = {
        "depth_pred_s0_b1hw": torch.from_numpy(depth_model_bad).float()[None, None],
        "sky_pred_s0_b1hw": torch.from_numpy(sky).float()[None, None],
        "overall_mask_bhw": torch.from_numpy(coverage)[None],
    }
    pred = mvsa.prediction_from_outputs(outputs, (REF_WH[1], REF_WH[0]))
    assert pred.depth.shape == pred.valid.shape == (512, 688)
    assert pred.depth.dtype == np.float32 and pred.valid.dtype == bool

    # Nearest sampling at pixel centres: ref row y reads model row floor((y + 0.5) 480 / 512), column likewise.
    rows = (np.arange(512) + 0.5) * 480 / 512
    cols = (np.arange(688) + 0.5) * 640 / 688
    sky_rows = rows < 100  # rows 0..106
    uncovered_cols = cols * 160 / 640 < 40  # columns 0..171
    assert sky_rows.sum() == 107 and uncovered_cols.sum() == 172
    expected_valid = ~sky_rows[:, None] & ~uncovered_cols[None, :]
    nan_rows, nan_cols = np.floor(rows) == 300, np.floor(cols) == 501  # ref pixels reading the NaN (one, no ties)
    assert nan_rows.sum() == nan_cols.sum() == 1
    expected_valid &= ~(nan_rows[:, None] & nan_cols[None, :])
    np.testing.assert_array_equal(pred.valid, expected_valid)
    assert (pred.depth[~pred.valid] == 0).all()

    truth = plane_depth(REF_K, REF_C2W, *REF_WH)
    err = np.abs(pred.depth - truth)[pred.valid]
    assert err.max() <= nearest_tolerance(depth_model), (err.max(), nearest_tolerance(depth_model))


def test_missing_sky_and_coverage_maps_mean_no_sky_and_covered():
    depth = torch.full((1, 1, 480, 640), 2.0)
    depth[0, 0, 0, 0] = 0.0  # non-positive depth is invalid
    pred = mvsa.prediction_from_outputs({"depth_pred_s0_b1hw": depth, "overall_mask_bhw": None}, (480, 640))
    assert pred.valid.sum() == 480 * 640 - 1 and not pred.valid[0, 0]
    assert pred.depth[0, 0] == 0 and (pred.depth[pred.valid] == 2.0).all()


class PlaneStandIn(torch.nn.Module):
    """A stand-in for MVSA's DepthModel: renders the test plane from the tensors it receives.

    It follows MVSA's own conventions and not the backend's code: K_s0 = K_matching / matching_scale,
    pixel centres at +0.5 (BackprojectDepth), world_T_cam = camera-to-world.
    """

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[dict] = []

    def forward(
        self,
        phase,
        cur_data,
        src_data,
        unbatched_matching_encoder_forward=False,
        return_mask=False,
        num_refinement_steps=0,
        estimate_depth_range=True,
    ):
        b, _, h, w = cur_data["image_b3hw"].shape
        n = src_data["image_b3hw"].shape[1]
        assert b == 1 and src_data["image_b3hw"].shape == (1, n, 3, h, w)
        assert src_data["K_matching_b44"].shape == (1, n, 4, 4)
        self.calls.append(
            {
                "phase": phase,
                "n": n,
                "return_mask": return_mask,
                "estimate": estimate_depth_range,
                "min_depth": cur_data.get("min_depth"),
                "refine": num_refinement_steps,
            }
        )
        K_s0 = np.diag([4.0, 4.0, 1.0]) @ cur_data["K_matching_b44"][0, :3, :3].double().numpy()
        depth = plane_depth(K_s0, cur_data["world_T_cam_b44"][0].double().numpy(), w, h)
        return {
            "depth_pred_s0_b1hw": torch.from_numpy(depth).float()[None, None],
            "sky_pred_s0_b1hw": torch.zeros(1, 1, h, w),
            "overall_mask_bhw": torch.ones(1, h // 4, w // 4, dtype=torch.bool),
        }


def test_predict_end_to_end_with_a_stand_in_model():
    stand_in = PlaneStandIn()
    backend = mvsa.MVSAnywhereBackend(model=stand_in, device="cpu")
    assert backend.name == "mvsanywhere"
    ref = make_view("ref", *REF_WH, REF_K, REF_C2W)
    sources = [make_view(f"s{i}", *REF_WH, REF_K, pose(centre=(0.5 * i, 0.0, 0.0))) for i in range(1, 10)]

    pred = backend.predict(ref, sources[:3], bounds=SceneBounds(1.0, 9.0))
    truth = plane_depth(REF_K, REF_C2W, *REF_WH)
    depth_model = plane_depth(mvsa.scale_intrinsics(REF_K, REF_WH, MODEL_WH), REF_C2W, *MODEL_WH)
    assert pred.valid.all()
    assert np.abs(pred.depth - truth).max() <= nearest_tolerance(depth_model)
    call = stand_in.calls[-1]
    assert call["n"] == 3, "fewer than 7 sources are passed as they are, not repeated"
    assert call["phase"] == "test" and call["return_mask"] and call["refine"] == 1
    assert call["estimate"] and call["min_depth"] is None, "MVSA's own depth range by default"

    backend.predict(ref, sources, bounds=None)
    assert stand_in.calls[-1]["n"] == 7, "at most the 7 best sources"

    with_range = mvsa.MVSAnywhereBackend(model=stand_in, device="cpu", use_depth_range=True)
    with_range.predict(ref, sources[:2], bounds=SceneBounds(1.0, 9.0))
    assert not stand_in.calls[-1]["estimate"] and float(stand_in.calls[-1]["min_depth"]) == 1.0
    with pytest.raises(ValueError, match="at least one source"):
        backend.predict(ref, [], None)


def test_image_size_must_be_multiples_of_16():
    with pytest.raises(ValueError, match="multiples of 16"):
        mvsa.MVSAnywhereBackend(model=PlaneStandIn(), device="cpu", image_size=(650, 480))


# ---------------------------------------------------------------------------------- installation errors


@pytest.fixture
def no_mvsa_env(monkeypatch):
    for var in (mvsa.ENV_CHECKPOINT, mvsa.ENV_CONFIG, mvsa.ENV_DINOV2):
        monkeypatch.delenv(var, raising=False)
    return monkeypatch


def test_missing_checkpoint_lists_where_it_looked(no_mvsa_env, tmp_path):
    with pytest.raises(mvsa.MVSAnywhereCheckpointNotFound) as e:
        mvsa.MVSAnywhereBackend(device="cpu")
    msg = str(e.value)
    assert "`checkpoint` argument: not given" in msg and f"${mvsa.ENV_CHECKPOINT}: unset" in msg
    assert "Nothing is downloaded" in msg

    missing = tmp_path / "nope.ckpt"
    no_mvsa_env.setenv(mvsa.ENV_CHECKPOINT, str(missing))
    with pytest.raises(mvsa.MVSAnywhereCheckpointNotFound, match="nope.ckpt \\(not a file\\)"):
        mvsa.MVSAnywhereBackend(device="cpu")
    with pytest.raises(mvsa.MVSAnywhereCheckpointNotFound, match="other.ckpt \\(not a file\\).*ignored"):
        mvsa.MVSAnywhereBackend(checkpoint=tmp_path / "other.ckpt", device="cpu")
    assert issubclass(mvsa.MVSAnywhereCheckpointNotFound, mvsa.MVSAnywhereUnavailable)


def test_checkpoint_from_env(no_mvsa_env, tmp_path):
    ckpt = tmp_path / "hero.ckpt"
    ckpt.write_bytes(b"")
    no_mvsa_env.setenv(mvsa.ENV_CHECKPOINT, str(ckpt))
    assert mvsa.resolve_checkpoint(None) == ckpt


def test_missing_package_says_how_to_install(no_mvsa_env, tmp_path):
    ckpt = tmp_path / "hero.ckpt"
    ckpt.write_bytes(b"")
    no_mvsa_env.setitem(sys.modules, "mvsanywhere", None)  # not importable, whatever is installed
    with pytest.raises(mvsa.MVSAnywhereUnavailable) as e:
        mvsa.MVSAnywhereBackend(checkpoint=ckpt, device="cpu")
    msg = str(e.value)
    for needle in (
        "`mvsanywhere` package is not importable",
        "non-commercial",
        "pip install -e",
        "kornia 0.6",
        mvsa.DINOV2_LAST_GOOD_COMMIT,
    ):
        assert needle in msg, needle


def test_hero_config_found_in_an_editable_checkout(no_mvsa_env, tmp_path):
    checkout = tmp_path / "mvsanywhere_checkout"
    (checkout / "src" / "mvsanywhere").mkdir(parents=True)
    (checkout / "src" / "mvsanywhere" / "__init__.py").write_text("")
    config = checkout / "configs" / "models" / "mvsanywhere_model.yaml"
    config.parent.mkdir(parents=True)
    config.write_text("model_type: depth_model\n")
    no_mvsa_env.delitem(sys.modules, "mvsanywhere", raising=False)
    no_mvsa_env.syspath_prepend(str(checkout / "src"))
    assert mvsa.resolve_config(None) == config

    other = tmp_path / "mine.yaml"
    other.write_text("")
    no_mvsa_env.setenv(mvsa.ENV_CONFIG, str(other))
    assert mvsa.resolve_config(None) == other
    assert mvsa.resolve_config(config) == config


def test_missing_config_lists_where_it_looked(no_mvsa_env, tmp_path):
    no_mvsa_env.setitem(sys.modules, "mvsanywhere", None)
    with pytest.raises(mvsa.MVSAnywhereUnavailable, match="config_file` argument: not given.*RELOC_MVSA_CONFIG"):
        mvsa.resolve_config(None)
    with pytest.raises(mvsa.MVSAnywhereUnavailable, match="not a file"):
        mvsa.resolve_config(tmp_path / "absent.yaml")


def test_dinov2_code_must_be_local(no_mvsa_env, tmp_path):
    no_mvsa_env.setitem(sys.modules, "dinov2", None)
    no_mvsa_env.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    with pytest.raises(mvsa.MVSAnywhereUnavailable, match="never download.*Looked at"):
        mvsa.dinov2_builder(None)
    with pytest.raises(mvsa.MVSAnywhereUnavailable, match="no hubconf.py"):
        mvsa.dinov2_builder(tmp_path)
    (tmp_path / "hubconf.py").write_text("")
    assert callable(mvsa.dinov2_builder(tmp_path))


# ---------------------------------------------------------------------------------- offline construction


def test_construction_guard_builds_locally_and_refuses_downloads(monkeypatch):
    built = []
    fake_aa = types.ModuleType("antialiased_cnns")
    fake_aa.resnet18 = lambda pretrained=False, **kw: ("resnet18", pretrained)
    monkeypatch.setitem(sys.modules, "antialiased_cnns", fake_aa)
    originals = (
        torch.hub.load,
        torch.hub.load_state_dict_from_url,
        torch.hub.download_url_to_file,
        torch.utils.model_zoo.load_url,
        fake_aa.resnet18,
    )

    with mvsa.offline_model_construction(lambda name: built.append(name) or "local dinov2"):
        assert torch.hub.load("facebookresearch/dinov2", "dinov2_vitb14") == "local dinov2"
        assert built == ["dinov2_vitb14"]
        assert fake_aa.resnet18(True) == ("resnet18", False)  # MVSA passes pretrained=True positionally
        assert fake_aa.resnet18(pretrained=True) == ("resnet18", False)
        with pytest.raises(mvsa.DownloadRefused):
            torch.hub.load("pytorch/vision", "resnet18")
        for fetch in (torch.hub.load_state_dict_from_url, torch.utils.model_zoo.load_url):
            with pytest.raises(mvsa.DownloadRefused, match="dl.fbaipublicfiles"):
                fetch("https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14_pretrain.pth")
        with pytest.raises(mvsa.DownloadRefused):
            torch.hub.download_url_to_file("https://example.com/x", "/tmp/x")

    assert (
        torch.hub.load,
        torch.hub.load_state_dict_from_url,
        torch.hub.download_url_to_file,
        torch.utils.model_zoo.load_url,
        fake_aa.resnet18,
    ) == originals


def test_load_weights_tolerates_only_geometry_buffers():
    class Tiny(torch.nn.Module):
        def __init__(self, n: int) -> None:
            super().__init__()
            self.mlp = torch.nn.Linear(2, 2)
            self.register_buffer("pix_coords_13N", torch.zeros(1, 3, n))

    trained = Tiny(12)
    torch.nn.init.constant_(trained.mlp.weight, 3.0)
    target = Tiny(48)  # built for another input size
    mvsa.load_weights(target, trained.state_dict(), source="ckpt")
    assert (target.mlp.weight == 3.0).all() and target.pix_coords_13N.shape == (1, 3, 48)

    with pytest.raises(mvsa.MVSAnywhereUnavailable, match="does not fit"):
        mvsa.load_weights(Tiny(12), {**trained.state_dict(), "extra.weight": torch.zeros(1)}, source="ckpt")
    with pytest.raises(mvsa.MVSAnywhereUnavailable, match="does not fit"):
        mvsa.load_weights(Tiny(12), {"pix_coords_13N": torch.zeros(1, 3, 12)}, source="ckpt")


def test_read_checkpoint_returns_weights_and_training_options(tmp_path):
    weights = {"module.mlp.weight": torch.ones(2, 2)}
    path = tmp_path / "lightning.ckpt"
    torch.save({"state_dict": weights, "hyper_parameters": {"opts": types.SimpleNamespace(image_width=640)}}, path)
    state, trained = mvsa.read_checkpoint(path)
    assert list(state) == ["mlp.weight"] and trained == {"image_width": 640}
    torch.save({"mlp.weight": torch.ones(2, 2)}, tmp_path / "bare.pt")
    state, trained = mvsa.read_checkpoint(tmp_path / "bare.pt")
    assert list(state) == ["mlp.weight"] and trained is None
    torch.save({"epoch": 3}, tmp_path / "odd.pt")
    with pytest.raises(mvsa.MVSAnywhereUnavailable, match="not a checkpoint"):
        mvsa.read_checkpoint(tmp_path / "odd.pt")
