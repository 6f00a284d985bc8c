"""MVS priors (reloc.mvs): view selection, plane sweep, SGM, consistency filter, hole filling,
normals, bounds, and `reloc-mvs` end to end, against analytic scenes and the synthetic world's exact depth."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from reloc.eval.depth import DepthErrors
from reloc.mvs.backend import SceneBounds, View
from reloc.mvs.bounds import bounds_from_lidar
from reloc.mvs.consistency import ConsistencyConfig, filter_depths
from reloc.mvs.fill import FillConfig, fill_holes
from reloc.mvs.planesweep import PlaneSweepBackend, PlaneSweepConfig, sgm_aggregate
from reloc.mvs.priors import normals_of
from reloc.mvs.views import NotEnoughSourceViews, ViewSelectionConfig, select_sources
from splatmap.camera import rigid

W, H = 96, 72
K = np.array([[80.0, 0, W / 2], [0, 80.0, H / 2], [0, 0, 1]])


def _texture(seed: int = 0, n: int = 64) -> np.ndarray:
    """Smooth random grey texture on [0, 1]^2: a random grid, bilinearly interpolated at use."""
    return np.random.default_rng(seed).uniform(0.1, 0.9, (n, n))


def _sample(tex: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    n = tex.shape[0]
    x, y = np.clip(s * (n - 1), 0, n - 1.001), np.clip(t * (n - 1), 0, n - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    return (
        (1 - fx) * (1 - fy) * tex[y0, x0]
        + fx * (1 - fy) * tex[y0, x0 + 1]
        + (1 - fx) * fy * tex[y0 + 1, x0]
        + fx * fy * tex[y0 + 1, x0 + 1]
    )


def render_plane(c2w_cv: np.ndarray, point: np.ndarray, normal: np.ndarray, tex: np.ndarray, size: float):
    """Image `[H, W, 3]` and exact z-depth `[H, W]` of a textured plane (through `point`, unit
    `normal`, world frame; the texture spans `size` metres along two in-plane axes)."""
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    rays = rays_cam @ c2w_cv[:3, :3].T
    o = c2w_cv[:3, 3]
    depth = ((point - o) @ normal) / (rays @ normal)  # ray parameter = z-depth since ray z = 1
    X = o + rays * depth[..., None]
    a = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    rel = X - point
    img = _sample(tex, 0.5 + rel @ a / size, 0.5 + rel @ b / size)
    return np.repeat(img[..., None], 3, -1).astype(np.float32), depth.astype(np.float32)


def _rig(n: int = 5, step: float = 0.3, pitch_deg: float = 0.0) -> list[np.ndarray]:
    """Cameras side by side along world x, looking along world +z (OpenCV), optionally pitched down."""
    R = np.eye(3)
    if pitch_deg:
        a = np.deg2rad(pitch_deg)
        R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return [rigid(R, np.array([step * (i - n // 2), 0.0, 0.0])) for i in range(n)]


def _views(c2ws, point, normal, seed=0, size=6.0):
    tex = _texture(seed)
    out = [render_plane(T, point, normal, tex, size) for T in c2ws]
    views = [View(f"v{i}", img, K, T) for i, (T, (img, _)) in enumerate(zip(c2ws, out, strict=True))]
    return views, [d for _, d in out]


def _relative_errors(pred, gt):
    m = pred.valid & (gt > 0)
    return np.abs(pred.depth[m] - gt[m]) / gt[m], m.sum() / (gt > 0).sum()


def test_plane_sweep_recovers_a_fronto_parallel_plane():
    c2ws = _rig()
    views, depths = _views(c2ws, np.array([0.0, 0.0, 4.0]), np.array([0.0, 0.0, -1.0]))
    ps = PlaneSweepBackend(PlaneSweepConfig(num_planes=64, device="cpu"))
    pred = ps.predict(views[2], [views[i] for i in (1, 3, 0, 4)], SceneBounds(2.0, 10.0))
    err, completeness = _relative_errors(pred, depths[2])
    assert completeness > 0.8
    assert np.median(err) < 0.005 and np.mean(err < 0.02) > 0.95


def test_plane_sweep_recovers_a_slanted_ground_plane_with_ground_planes():
    # a rig pitched 30 deg down over flat ground 1.5 m below: strongly oblique, like a rover's view
    c2ws = _rig(pitch_deg=-30.0)
    point, normal = np.array([0.0, 1.5, 0.0]), np.array([0.0, -1.0, 0.0])  # world y points down
    views, depths = _views(c2ws, point, normal, seed=1, size=12.0)
    bounds = bounds_from_lidar(_plane_points(point, normal, 12.0), c2ws[2], K, W, H)
    assert bounds is not None and bounds.ground_normal_cv is not None
    refs = [views[i] for i in (1, 3, 0, 4)]
    errs = {}
    for ground in (False, True):
        pred = PlaneSweepBackend(PlaneSweepConfig(num_planes=64, ground_planes=ground, device="cpu")).predict(
            views[2], refs, bounds
        )
        err, completeness = _relative_errors(pred, depths[2])
        errs[ground] = (np.median(err), np.mean(err < 0.03), completeness)
    median, within, completeness = errs[True]
    assert median < 0.01 and within > 0.9 and completeness > 0.7
    assert within >= errs[False][1]  # ground-parallel planes are at least as good on ground


def _plane_points(point, normal, size, n=4000, seed=3):
    a = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    st = np.random.default_rng(seed).uniform(-size / 2, size / 2, (n, 2))
    return point + st[:, :1] * a + st[:, 1:] * b


def test_bounds_from_lidar_find_the_ground_plane_and_depth_range():
    c2w = _rig(n=1, pitch_deg=-20.0)[0]
    point, normal = np.array([0.0, 1.2, 0.0]), np.array([0.0, -1.0, 0.0])
    b = bounds_from_lidar(_plane_points(point, normal, 30.0), c2w, K, W, H)
    expected = c2w[:3, :3].T @ -normal  # the downward world normal in the camera frame
    assert np.degrees(np.arccos(np.clip(b.ground_normal_cv @ expected, -1, 1))) < 1.0
    assert b.ground_offsets[0] < 1.2 < b.ground_offsets[1]
    assert b.near < 1.2 / np.sin(np.deg2rad(20 + 24.2)) and b.far > 10  # the image's nearest ground is in range
    assert bounds_from_lidar(np.zeros((0, 3)), c2w, K, W, H) is None


def test_sgm_recovers_a_smooth_label_that_winner_takes_all_misses():
    g = torch.Generator().manual_seed(0)
    D, h, w = 32, 40, 50
    truth = 10 + (torch.arange(w) // 25).expand(h, w)  # two flat regions, labels 10 and 11
    cost = torch.rand(D, h, w, generator=g)
    cost.scatter_(0, truth[None], cost.gather(0, truth[None]) - 0.3)  # a weak dip at the truth, in noise
    wta_ok = (cost.argmin(0) == truth).float().mean()
    sgm_ok = (sgm_aggregate(cost, 0.3, 2.0).argmin(0) == truth).float().mean()
    assert wta_ok < 0.4 and sgm_ok > 0.7


def test_consistency_filter_removes_planted_wrong_depths():
    c2ws = _rig()
    _, depths = _views(c2ws, np.array([0.0, 0.0, 4.0]), np.array([0.0, -0.3, -1.0]) / np.linalg.norm([0, -0.3, -1]))
    planted = [d.copy() for d in depths]
    planted[2][20:40, 30:60] *= 1.3  # a wrong patch in the reference
    sources = select_sources(np.stack(c2ws), ViewSelectionConfig(num_sources=4, min_baseline=0.1))
    out = filter_depths(planted, [K] * 5, c2ws, sources, ConsistencyConfig(min_views=2))
    wrong = np.zeros((H, W), bool)
    wrong[20:40, 30:60] = True
    assert (out[2][wrong] == 0).all()
    seen = (out[2] > 0) | wrong  # the rest stays, but for pixels that no neighbour sees
    assert (out[2][~wrong] > 0).mean() > 0.85 and seen.mean() > 0.85
    assert np.allclose(out[2][out[2] > 0], depths[2][out[2] > 0])


def _slanted_plane_depth() -> np.ndarray:
    normal = np.array([0.2, -0.6, -1.0])
    return render_plane(_rig(n=1)[0], np.array([0.0, 0.0, 5.0]), normal / np.linalg.norm(normal), _texture(), 40.0)[1]


def test_fill_restores_holes_in_a_plane_exactly():
    """A slanted plane is affine in inverse depth: its holes (scattered pixels and a block) come
    back at the exact depth."""
    exact = _slanted_plane_depth()
    holes = np.random.default_rng(0).random((H, W)) < 0.3
    holes[30:36, 40:48] = True
    filled = fill_holes(np.where(holes, 0.0, exact), FillConfig(passes=1, min_quadrants=4))
    assert (filled[holes] > 0).mean() > 0.95
    done = holes & (filled > 0)
    np.testing.assert_allclose(filled[done], exact[done], rtol=1e-4)


def test_fill_keeps_off_depth_edges_and_bounds_its_reach():
    """Two planes 40 % apart in depth: no filled pixel mixes them. Past the data's edge a pass
    reaches at most the window's half-size, where 3 of its quarters hold data, and not at all
    with 4 required."""
    exact = _slanted_plane_depth()
    two = np.where(np.arange(W)[None, :] < W // 2, exact, 1.4 * exact)
    holes = np.random.default_rng(1).random((H, W)) < 0.3
    holes[:, W // 2 - 4 : W // 2 + 4] = True
    filled = fill_holes(np.where(holes, 0.0, two))
    done = holes & (filled > 0)
    assert done.sum() > 0.5 * holes.sum()
    np.testing.assert_allclose(filled[done], two[done], rtol=1e-3)

    # An L-shaped data region: its inner corner has data in 3 of a window's 4 quarters.
    rows, cols = np.mgrid[0:H, 0:W]
    data = (rows < 30) | ((rows < 40) & (cols < 40))
    radius = round(FillConfig().radius * min(H, W))
    three = fill_holes(np.where(data, exact, 0.0), FillConfig(passes=1))
    new = (three > 0) & ~data
    assert new[30:40, 40:].any()
    np.testing.assert_allclose(three[new], exact[new], rtol=1e-4)
    near = np.zeros_like(data)  # within the window's half-size of the data
    for y, x in zip(*np.nonzero(data), strict=True):
        near[max(0, y - radius) : y + radius + 1, max(0, x - radius) : x + radius + 1] = True
    assert not (new & ~near).any()
    assert (fill_holes(np.where(data, exact, 0.0), FillConfig(passes=1, min_quadrants=4))[~data] == 0).all()


def test_normals_of_a_plane():
    c2w = _rig(n=1)[0]
    normal = np.array([0.3, -0.5, -1.0])
    normal /= np.linalg.norm(normal)
    _, depth = render_plane(c2w, np.array([0.0, 0.0, 5.0]), normal, _texture(), 10.0)
    n = normals_of(depth, K)
    ok = np.linalg.norm(n, axis=-1) > 0.5
    assert ok[1:-1, 1:-1].all()
    angle = np.degrees(np.arccos(np.clip(n[ok] @ normal, -1, 1)))  # camera = world here; faces the camera
    assert angle.max() < 0.1


def test_view_selection_windows_and_ranking():
    # cameras along x at 0, 0.1, 1.5, 3, 9 m, and one at 1.5 m turned 90 deg away
    c2ws = [rigid(np.eye(3), np.array([x, 0.0, 0.0])) for x in (0.0, 0.1, 1.5, 3.0, 9.0)]
    turned = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # optical axis along world x
    c2ws += [rigid(turned, np.array([1.5, 0.0, z])) for z in (0.5, 1.5)]
    src = select_sources(np.stack(c2ws), ViewSelectionConfig(num_sources=3, min_sources=1))
    assert src[0] == [2, 3]  # 0.1 m too short, 9 m too long, the turned cameras out of the angle window
    assert set(src[2][:2]) == {0, 3} and src[2][2] == 1  # both at the optimal 1.5 m first, then 1.4 m
    assert src[5] == [6] and src[6] == [5]
    with pytest.raises(NotEnoughSourceViews, match="kf_x: 0 usable source view"):
        select_sources(np.stack(c2ws[:2]), ViewSelectionConfig(), names=["kf_x", "kf_y"])


def test_depth_errors_on_a_hand_made_case():
    gt = np.array([[2.0, 4.0], [5.0, 0.0]])
    pred = np.array([[2.2, 4.0], [0.0, 3.0]])
    s = DepthErrors.of(pred, gt).summary()
    assert s["abs_rel"] == pytest.approx(0.05)  # (0.1 + 0) / 2
    assert s["rmse_m"] == pytest.approx(np.sqrt(0.04 / 2))
    assert s["delta1"] == 1.0 and s["completeness"] == pytest.approx(2 / 3)


def _reloc_mvs(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "reloc.cli.mvs", *map(str, args)], capture_output=True, text=True)


def test_reloc_mvs_writes_linked_priors_skips_on_rerun_and_beats_chance(tiny_world, tmp_path):
    from regsplatfacto.data.dataparser import MetricSubmapDataParserConfig

    root = tmp_path / "submap_001"
    shutil.copytree(tiny_world / "submap_001", root)
    run = _reloc_mvs("--map", root, "--planesweep.device", "cpu", "--out", tmp_path / "mvs.json")
    assert run.returncode == 0, run.stdout + run.stderr
    meta = json.loads((root / "transforms.json").read_text())
    for f in meta["frames"]:
        for key in ("depth_file_path", "normal_file_path", "mvs_mask_file_path"):
            assert (root / f[key]).is_file()
    summary = json.loads((root / "mvs" / "mvs.json").read_text())
    assert summary["computed"] == len(meta["frames"])
    acc = summary["accuracy"]  # against the world's exact depth
    assert acc["abs_rel"] < 0.08 and acc["delta1"] > 0.95 and acc["completeness"] > 0.1
    assert acc["abs_rel"] < summary["accuracy_unfiltered"]["abs_rel"]  # the filter removes errors
    outputs = MetricSubmapDataParserConfig(data=root).setup().get_dataparser_outputs("train")
    assert outputs.metadata["depth_filenames"] is not None and outputs.metadata["normal_filenames"] is not None

    again = _reloc_mvs("--map", root, "--planesweep.device", "cpu")
    assert again.returncode == 0 and json.loads((root / "mvs" / "mvs.json").read_text())["computed"] == 0
    assert json.loads((tmp_path / "mvs.json").read_text())["accuracy"]["abs_rel"] == pytest.approx(acc["abs_rel"])


def test_reloc_mvs_on_a_submap_without_enough_source_views(tiny_world, tmp_path):
    root = tmp_path / "lonely"
    shutil.copytree(tiny_world / "submap_001", root)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"] = meta["frames"][:1]
    (root / "transforms.json").write_text(json.dumps(meta))
    run = _reloc_mvs("--map", root)
    assert run.returncode == 1
    assert "usable source view" in run.stdout and "Traceback" not in run.stdout + run.stderr
