"""Every regsplatfacto variant trains through `ns-train` on a CPU (200 steps of the `cpu` profile's
shape: tests/conftest.py) and learns; the checkpoints work with `ns-export`, `ns-viewer`, `reloc-recon`
and the pose side's renders (`reloc-eval` on these runs: tests/test_demo.py).

The MVS-supervised variants get oracle priors (the synthetic world's exact depth and its normals),
so this tests the training machinery, not an MVS backend.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData

from regsplatfacto.method_configs import VARIANTS
from reloc.checkpoints import load_pipeline
from reloc.eval.recon import reconstruction_metrics
from reloc.mvs.priors import write_exact_priors
from splatmap.ply import read_points_ply
from tests.conftest import SHARED_METHODS, TRAIN_SCHEDULE, train_runs

BIN = Path(sys.executable).parent
ENV = dict(os.environ, TORCH_COMPILE_DISABLE="1", COLUMNS="200")
RANDOM_INIT = {"regsplatfacto-photo", "regsplatfacto-mvsa"}


# Four trainings (and the session's shared two, when no other worker trained them) make this
# module's fixture: ~430 s on an idle 2-core machine at most.
pytestmark = pytest.mark.timeout(1800)


@pytest.fixture(scope="module")
def world(shared_runs):
    """The tiny world the shared runs trained on (oracle MVS priors on submap_001)."""
    return shared_runs[0]


@pytest.fixture(scope="module")
def runs(tiny_world, tmp_path_factory, request):
    """method → config.yml of a `TRAIN_SCHEDULE` run of each variant on the tiny world's submap_001
    (oracle MVS priors): the variants only this module uses, trained here, then the session's
    shared runs (which another worker may train meanwhile)."""
    root = tmp_path_factory.mktemp("training")
    shutil.copytree(tiny_world, root / "world")
    write_exact_priors(root / "world" / "submap_001")
    others = train_runs([m for m in VARIANTS if m not in SHARED_METHODS], root / "world", root / "outputs")
    _, shared = request.getfixturevalue("shared_runs")
    return {**shared, **others}


@pytest.fixture(scope="module")
def metrics(runs):
    """method → (untrained, trained) reconstruction metrics; untrained = the same config and seed, no steps."""
    out = {}
    for method, config_path in runs.items():
        config, pipeline, step = load_pipeline(config_path)
        assert step == TRAIN_SCHEDULE.steps - 1
        torch.manual_seed(42)
        fresh = config.pipeline.setup(device="cpu", test_mode="val")
        fresh.eval()
        out[method] = (reconstruction_metrics(fresh), reconstruction_metrics(pipeline))
    return out


def test_every_variant_learns(metrics):
    for method, (before, after) in metrics.items():
        assert after["psnr"] > before["psnr"] + 1.0, (method, before["psnr"], after["psnr"])
        if method in RANDOM_INIT:
            assert after["chamfer"] < 0.7 * before["chamfer"], (method, before["chamfer"], after["chamfer"])
        else:
            # Seeded from the LiDAR, the start already lies on it (Chamfer ~ LiDAR noise); photometric
            # training drifts from it, geometric supervision holds it close.
            assert before["chamfer"] < 0.3, (method, before["chamfer"])


def test_geometric_supervision_beats_photometric(metrics):
    chamfer = {m: after["chamfer"] for m, (_, after) in metrics.items()}
    photo = chamfer.pop("regsplatfacto-photo")
    assert all(c < photo for c in chamfer.values()), (photo, chamfer)
    assert chamfer["regsplatfacto-mvsa"] < 0.7 * photo, "MVS depth/normals alone fix much of random init's geometry"
    # The Chamfer loss keeps LiDAR-seeded geometry closer to the LiDAR than photometric training alone.
    assert chamfer["regsplatfacto-chamfer-lidar"] < chamfer["regsplatfacto-lidar"]
    assert chamfer["regsplatfacto"] < chamfer["regsplatfacto-lidar"]


def test_mvs_variants_need_priors(tiny_world):
    config = copy.deepcopy(VARIANTS["regsplatfacto"].config)
    config.pipeline.datamanager.dataparser.data = tiny_world / "submap_000"  # no MVS priors there
    with pytest.raises(ValueError, match=r"submap_000: this variant needs MVS depth priors .*reloc-mvs"):
        config.pipeline.setup(device="cpu", test_mode="val")


def test_photometric_densification_statistic_ignores_the_geometric_losses(tiny_world, tmp_path):
    """`densify_gradient="photometric"` (in a real model step, Chamfer and MVS losses on): the
    densification statistic equals the one from the photometric loss alone, while the geometric
    losses still reach the Gaussians; "total" renders one pass and counts every loss."""
    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    write_exact_priors(world / "submap_001")
    config = copy.deepcopy(VARIANTS["regsplatfacto"].config)
    config.pipeline.datamanager.dataparser.data = world / "submap_001"
    config.pipeline.model.chamfer_start, config.pipeline.model.chamfer_end = 0, 1
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    model = pipeline.model.train()
    model.step, model.optimizers = 10, {}  # as the trainer's step callback leaves them
    camera, batch = pipeline.datamanager.next_train(0)

    def step(mode: str, losses: str = "all"):
        model.config.densify_gradient = mode
        model.zero_grad(set_to_none=True)
        torch.manual_seed(0)  # the Chamfer samples
        out = model.get_outputs(camera.to(model.device))
        loss = model.get_loss_dict(out, batch)
        assert {"main_loss", "mvs_depth", "mvs_normal", "lidar_chamfer"} <= set(loss)
        (loss["main_loss"] if losses == "photometric" else sum(loss.values())).backward()
        strategy = model.strategy
        state = strategy.initialize_state()
        strategy._update_state(model.gauss_params, state, model.info, packed=False)
        return state["grad2d"], model.means.grad.clone(), model.info

    photo_stat, photo_means, info = step("photometric")
    assert info["means2d_depth"].grad.abs().sum() > 0
    alone_stat, alone_means, _ = step("photometric", losses="photometric")
    total_stat, total_means, info = step("total")
    assert "means2d_depth" not in info
    torch.testing.assert_close(photo_stat, alone_stat, atol=1e-9, rtol=1e-4)
    assert not torch.allclose(total_stat, alone_stat, rtol=0.05)
    # The geometric losses move the means in both modes, by the same gradient.
    assert not torch.allclose(photo_means, alone_means)
    torch.testing.assert_close(photo_means, total_means, atol=1e-7, rtol=1e-3)


def test_metric_frame_scale_and_backend(runs):
    config, pipeline, _ = load_pipeline(runs["regsplatfacto"])
    model = pipeline.model
    centres = pipeline.datamanager.train_dataparser_outputs.metadata["camera_centres"]
    assert model.scene_scale == pytest.approx(1.1 * float((centres - centres.mean(0)).norm(dim=-1).max()))
    assert model.scene_scale > 2.0, "a 12 m submap is not normalised to [-1, 1]"
    assert model.config.rasterizer == "auto" and not model.means.is_cuda
    assert "gsplat.cuda._backend" not in sys.modules


def test_export_is_in_the_metric_frame(runs, tmp_path, world):
    proc = subprocess.run(
        [
            str(BIN / "ns-export"),
            "gaussian-splat",
            "--load-config",
            str(runs["regsplatfacto"]),
            "--output-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        env=ENV,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    vertex = PlyData.read(str(tmp_path / "splat.ply"))["vertex"]
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1)
    lidar, _ = read_points_ply(world / "submap_001" / "lidar.ply")
    lo, hi = lidar.min(0) - 2.0, lidar.max(0) + 2.0
    assert len(xyz) > 1000
    assert np.mean(np.all((xyz >= lo) & (xyz <= hi), axis=1)) > 0.95
    assert np.ptp(xyz[:, 0]) > 10.0, "metres, not a normalised frame"


def test_viewer_answers_http(runs):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [
            str(BIN / "ns-viewer"),
            "--load-config",
            str(runs["regsplatfacto"]),
            "--viewer.websocket-host",
            "127.0.0.1",
            "--viewer.websocket-port",
            str(port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=ENV,
    )
    try:
        deadline, status = time.time() + 120, None
        while time.time() < deadline and proc.poll() is None:
            try:
                status = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).status
                break
            except OSError:
                time.sleep(1.0)
        assert status == 200, proc.stdout.read().decode()[-3000:] if proc.poll() is not None else "no answer"
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_recon_command(runs, tmp_path):
    out = tmp_path / "recon.json"
    configs = [str(runs["regsplatfacto"]), str(runs["regsplatfacto-photo"])]
    proc = subprocess.run(
        [str(BIN / "reloc-recon"), "--checkpoints", *configs, "--out", str(out)],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads(out.read_text())
    assert set(results) == set(configs)
    assert {r["method"] for r in results.values()} == {"regsplatfacto", "regsplatfacto-photo"}
    for r in results.values():
        assert r["submap"] == "submap_001" and r["lpips"] is None
        assert 0 < r["chamfer"] < 10 and 10 < r["psnr"] < 60 and 0 < r["ssim"] <= 1
    assert "Table I" in proc.stdout and "3DGS + MVSA + LiDAR + Chamfer (ours)" in proc.stdout


def test_render_at_a_pose_is_the_keyframe_render(runs, world):
    """`TrainedSubmap.render` from a keyframe's OpenCV pose and intrinsics reproduces the
    model's own render of that keyframe camera (the GL/CV and intrinsics plumbing of the panels)."""
    from reloc.eval.localize import EvalConfig, TrainedSubmap
    from splatmap.camera import c2w_cv_from_gl
    from splatmap.mapdata import SubmapEntry

    sm = TrainedSubmap(runs["regsplatfacto"], SubmapEntry("submap_001", world / "submap_001", np.eye(4)), EvalConfig())
    cam = sm.pipeline.datamanager.train_dataset.cameras[2:3]
    with torch.no_grad():
        out = sm.pipeline.model.get_outputs_for_camera(cam)
    expected = out["rgb"].numpy()
    expected_depth = (out["depth"][..., 0] * (out["accumulation"][..., 0] > sm.cfg.min_accumulation)).numpy()
    c2w_gl = np.eye(4)
    c2w_gl[:3] = cam.camera_to_worlds[0].numpy()
    K = cam.get_intrinsics_matrices()[0].numpy()
    got, depth = sm.render(c2w_cv_from_gl(c2w_gl), K, int(cam.width), int(cam.height))
    assert got.shape == expected.shape and got.dtype == np.uint8
    assert np.abs(got / 255.0 - expected).max() <= 0.5 / 255 + 1e-4
    assert expected.std() > 0.02  # a real image, not a blank one
    np.testing.assert_allclose(depth, expected_depth, rtol=1e-5, atol=1e-5)
    assert (depth > 0).mean() > 0.5  # a terrain view: mostly opaque, in metres
    # PnP's reference of that keyframe: the same depth, rendered once and shared read-only.
    ref = sm.reference(Path(sm.pipeline.datamanager.train_dataset.image_filenames[2]).stem)
    np.testing.assert_allclose(ref.depth, expected_depth, rtol=1e-5, atol=1e-5)
    assert sm.reference(Path(sm.pipeline.datamanager.train_dataset.image_filenames[2]).stem) is ref
    assert not ref.depth.flags.writeable and not ref.image.flags.writeable
