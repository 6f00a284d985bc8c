"""Every override in regsplatfacto/upstream.py against the upstream code it mirrors or replaces,
run on the CPU: gsplat's `DefaultStrategy` statistics and growth, splatfacto's own `populate_modules`
and `get_outputs` (with gsplat's CUDA rasterizer swapped for the torch one and `.cuda()` made a
no-op, so that upstream's code runs here), scikit-learn's kNN, and the version check. The override
of gsplat's CUDA compositing (`rasterize_to_pixels`) needs a GPU: tests/cuda/test_raster_parity.py."""

from __future__ import annotations

import functools
import importlib.metadata
import math
import subprocess
import sys
import textwrap

import pytest
import torch
from gsplat.strategy import DefaultStrategy
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.models import splatfacto
from torchmetrics.image import lpip

from regsplatfacto import upstream
from regsplatfacto.data.dataset import RegDatamanager, RegDataset
from regsplatfacto.lpips import OfflineLPIPS
from regsplatfacto.model import RegSplatfactoModelConfig
from regsplatfacto.raster import rasterization
from regsplatfacto.upstream import SyncFreeDefaultStrategy

# --- the version check ----------------------------------------------------------------------------------


VERSIONS = [
    ({"gsplat": "1.4.0", "nerfstudio": "1.1.5"}, True),
    ({"gsplat": "1.4.0+pt24cu124", "nerfstudio": "1.1.5"}, True),  # a local build of the version
    ({"gsplat": "1.5.0", "nerfstudio": "1.1.5"}, False),
    ({"gsplat": "1.4.0", "nerfstudio": "1.1.6"}, False),
    ({"gsplat": "1.4.0"}, False),  # nerfstudio not installed
]


@pytest.mark.parametrize("installed, ok", VERSIONS)
def test_version_check_names_the_supported_and_installed_versions_and_the_fix(monkeypatch, installed, ok):
    def version(name):
        if name not in installed:
            raise importlib.metadata.PackageNotFoundError(name)
        return installed[name]

    monkeypatch.setattr(importlib.metadata, "version", version)
    if ok:
        upstream.check_versions()
        return
    with pytest.raises(ImportError) as err:
        upstream.check_versions()
    message = str(err.value)
    assert "regsplatfacto/upstream.py" in message and "gsplat 1.4.0, nerfstudio 1.1.5 only" in message
    nerfstudio = installed.get("nerfstudio", "not installed")
    assert f"installed: gsplat {installed['gsplat']}, nerfstudio {nerfstudio}" in message
    assert message.endswith("Fix: pip install gsplat==1.4.0 nerfstudio==1.1.5")


def test_import_fails_before_loading_another_version():
    """The check runs when the module is imported, before gsplat or nerfstudio is loaded."""
    code = textwrap.dedent("""
        import importlib.metadata, sys
        importlib.metadata.version = lambda name: "9.9.9"
        try:
            import regsplatfacto.upstream
        except ImportError as err:
            print(err)
            print(sorted({"gsplat", "nerfstudio"} & set(sys.modules)))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    message = (
        "regsplatfacto/upstream.py overrides private internals of gsplat 1.4.0, nerfstudio 1.1.5 only; "
        "installed: gsplat 9.9.9, nerfstudio 9.9.9. Fix: pip install gsplat==1.4.0 nerfstudio==1.1.5"
    )
    assert out.splitlines() == [message, "[]"]


# --- gsplat: DefaultStrategy._update_state and _grow_gs ---------------------------------------------------


def _blurred_conics(own: torch.Tensor, eps2d: float) -> torch.Tensor:
    """gsplat's conics `[..., 3]` (inverse of `own + eps2d I`, upper triangle) of covariances `own [..., 2, 2]`."""
    inv = torch.linalg.inv(own + eps2d * torch.eye(2))
    return torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], dim=-1)


def test_sync_free_strategy_matches_gsplat():
    """The masked gradient and view statistics equal gsplat's own `DefaultStrategy._update_state`
    (the oracle); the radius statistic is the largest own 3-sigma radius over the cameras that see a
    Gaussian, from the eigenvalues of the covariances the conics were made from."""
    g = torch.Generator().manual_seed(0)
    reference = DefaultStrategy(refine_scale2d_stop_iter=100, absgrad=False)
    ours = SyncFreeDefaultStrategy.from_strategy(reference)
    assert ours.refine_scale2d_stop_iter == 100 and isinstance(ours, DefaultStrategy)
    params = {"means": torch.zeros(500, 3)}
    for cameras in (1, 2):
        states = [reference.initialize_state(), ours.initialize_state()]
        expected = torch.zeros(500)
        for _ in range(3):  # several steps accumulate
            means2d = torch.zeros(cameras, 500, 2, requires_grad=True)
            means2d.grad = torch.randn(cameras, 500, 2, generator=g)
            shape = (cameras, 500)
            half = torch.randn(*shape, 2, 2, generator=g, dtype=torch.float64) * 4.0
            own = half @ half.transpose(-1, -2)  # [C, N, 2, 2] SPD, radii up to tens of px
            lam = torch.linalg.eigvalsh(own)[..., -1]
            seen = torch.rand(shape, generator=g) > 0.4
            radii = torch.ceil(3.0 * torch.sqrt(lam + ours.eps2d)).int() * seen  # gsplat's, blur included
            conics = torch.where(seen[..., None], _blurred_conics(own, ours.eps2d), torch.nan).float()
            info = {
                "width": 640,
                "height": 480,
                "n_cameras": cameras,
                "radii": radii,
                "gaussian_ids": None,
                "means2d": means2d,
                "conics": conics,
            }
            for strategy, state in zip((reference, ours), states, strict=True):
                strategy._update_state(params, state, info, packed=False)
            expected = torch.maximum(expected, (3.0 * lam.sqrt() * seen).amax(0).float() / 640)
        for key in ("grad2d", "count"):
            assert torch.allclose(states[0][key], states[1][key], atol=1e-5), key
        assert torch.allclose(states[1]["radii"], expected, rtol=1e-4, atol=1e-7)
        assert (states[1]["radii"] < states[0]["radii"]).any()  # gsplat's include the blur, and round up
        assert states[1]["count"].max() > 1 and (states[1]["count"] == 0).any()


def test_screen_size_split_ignores_the_rasterizer_blur():
    """At 24x18 px (splatfacto's quarter resolution of a 96x72 image) gsplat's 2-px radius floor is
    8 % of the long side, past the 5 % split threshold: gsplat's rule splits every Gaussian in view
    at every refinement, whatever its size. Rendered by the reference rasterizer: sub-pixel
    Gaussians are no screen-size split candidates here, Gaussians of 1 px sigma (3 px, 12 %) are."""
    from regsplatfacto.raster import rasterization

    n = 40
    scales = torch.cat([torch.full((n, 3), 0.001), torch.full((n, 3), 0.1)])  # at 2 m, f = 20 px: 0.01 and 1 px sigma
    g = torch.Generator().manual_seed(3)
    means = torch.cat(
        [0.1 * torch.rand(2 * n, 2, generator=g) - 0.05, torch.full((2 * n, 1), 2.0)], dim=1
    )  # near the axis
    means.requires_grad_()  # as in training: the conics carry a graph
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(2 * n, 4)
    K = torch.tensor([[[20.0, 0.0, 12.0], [0.0, 20.0, 9.0], [0.0, 0.0, 1.0]]])
    _, _, info = rasterization(
        means,
        quats,
        scales,
        torch.ones(2 * n),
        torch.rand(2 * n, 3, generator=g),
        torch.eye(4)[None],
        K,
        24,
        18,
        packed=False,
        backend="torch",
    )
    info["means2d"].grad = torch.zeros_like(info["means2d"])
    assert (info["radii"] > 0).all()
    for strategy, splits_sub_pixel in (
        (DefaultStrategy(refine_scale2d_stop_iter=4000), True),
        (SyncFreeDefaultStrategy(refine_scale2d_stop_iter=4000), False),
    ):
        state = strategy.initialize_state()
        strategy._update_state({"means": means.detach()}, state, info, packed=False)
        candidates = state["radii"] > strategy.grow_scale2d
        assert candidates[:n].all() if splits_sub_pixel else not candidates[:n].any()
        assert candidates[n:].all()
    assert torch.allclose(
        state["radii"] * 24, torch.cat([torch.full((n,), 0.03), torch.full((n,), 3.0)]), rtol=0.01, atol=0.005
    )


def _gaussians(n: int, g: torch.Generator):
    params = torch.nn.ParameterDict(
        {
            "means": torch.randn(n, 3, generator=g),
            "scales": torch.full((n, 3), -6.0),  # smaller than grow_scale3d: duplicated, not split
            "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
            "opacities": torch.zeros(n, 1),
            "features_dc": torch.rand(n, 3, generator=g),
        }
    )
    optimizers = {k: torch.optim.Adam([v], lr=1e-3) for k, v in params.items()}
    return params, optimizers


def test_gaussian_budget_grows_the_highest_gradients_only():
    """With `max_gaussians`, a refinement duplicates only the candidates of largest mean gradient
    that fit the budget; without it, all of them (gsplat's growth, which runs in both cases)."""
    g = torch.Generator().manual_seed(2)
    for budget, grown in ((0, 300), (1100, 100), (900, 0)):
        params, optimizers = _gaussians(1000, g)
        strategy = SyncFreeDefaultStrategy(max_gaussians=budget, grow_grad2d=2e-4)
        state = strategy.initialize_state(scene_scale=1.0)
        grads = torch.rand(1000, generator=g) * 1e-4  # below the threshold ...
        hot = torch.randperm(1000, generator=g)[:300]
        grads[hot] = 3e-4 + torch.rand(300, generator=g) * 1e-3  # ... but for 300 candidates
        state.update(grad2d=grads * 2, count=torch.full((1000,), 2.0))  # mean = grads
        before = params["means"].detach().clone()
        n_dupli, n_split = strategy._grow_gs(params, optimizers, state, step=600)
        assert (n_dupli, n_split) == (grown, 0) and len(params["means"]) == 1000 + grown
        copies = params["means"][1000:].detach()  # duplicates are appended as exact copies
        expected = before[hot[grads[hot].argsort(descending=True)[:grown]]]
        assert torch.equal(copies[copies[:, 0].argsort()], expected[expected[:, 0].argsort()])


# --- nerfstudio: splatfacto's internals -------------------------------------------------------------------


def _seeds(n: int = 300):
    g = torch.Generator().manual_seed(5)
    xyz = torch.randn(n, 3, generator=g) * 0.8 + torch.tensor([0.0, 0.0, -4.0])
    return xyz, torch.randint(0, 256, (n, 3), generator=g, dtype=torch.uint8)


def _setup(config, seeds):
    torch.manual_seed(0)
    box = SceneBox(aabb=torch.tensor([[-5.0, -5, -9], [5, 5, 1]]))
    return config.setup(scene_box=box, num_train_data=2, metadata={}, seed_points=seeds)


@pytest.fixture
def splatfacto_on_cpu(monkeypatch):
    """Upstream's own splatfacto code, runnable here: gsplat's CUDA rasterizer replaced by the torch
    reference (the same function, tested against gsplat in tests/test_raster.py and tests/cuda),
    `.cuda()` a no-op, LPIPS offline."""
    monkeypatch.setattr(splatfacto, "rasterization", functools.partial(rasterization, backend="torch"))
    monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *args, **kwargs: self)
    monkeypatch.setattr(lpip, "LearnedPerceptualImagePatchSimilarity", OfflineLPIPS)


def _ours(sh_degree: int = 3):
    return RegSplatfactoModelConfig(
        depth_loss_weight=0.0, normal_loss_weight=0.0, chamfer_weight=0.0, rasterizer="torch", sh_degree=sh_degree
    )


@pytest.mark.parametrize("sh_degree", [3, 0])
def test_populate_splatfacto_seeds_gaussians_as_splatfacto_does(splatfacto_on_cpu, sh_degree):
    """The same Gaussians (positions, kNN scales, random rotations, colours as SH DC or logits) as
    splatfacto's own `populate_modules` seeded with the same coloured points."""
    seeds = _seeds()
    theirs = _setup(splatfacto.SplatfactoModelConfig(sh_degree=sh_degree), seeds)
    ours = _setup(_ours(sh_degree), seeds)
    assert type(ours.lpips) is OfflineLPIPS and not ours.config.random_init
    for key, value in theirs.gauss_params.items():
        torch.testing.assert_close(ours.gauss_params[key], value, rtol=1e-6, atol=1e-6, msg=key)
    assert (ours.gauss_params["features_dc"] != 0).all()


def test_offline_lpips_is_in_place_only_inside():
    original = lpip.LearnedPerceptualImagePatchSimilarity
    with upstream.offline_lpips():
        assert lpip.LearnedPerceptualImagePatchSimilarity is OfflineLPIPS
    assert lpip.LearnedPerceptualImagePatchSimilarity is original is not OfflineLPIPS


def test_k_nearest_matches_scikit_learn():
    """scipy's KD-tree gives splatfacto's scikit-learn neighbour distances and indices."""
    xyz, _ = _seeds(500)
    dist, idx = upstream.SplatfactoBase.k_nearest_sklearn(None, xyz, 3)
    ref_dist, ref_idx = splatfacto.SplatfactoModel.k_nearest_sklearn(None, xyz, 3)
    assert dist.shape == (500, 3) and dist.dtype == ref_dist.dtype and (dist > 0).all()
    torch.testing.assert_close(torch.from_numpy(dist), torch.from_numpy(ref_dist), rtol=1e-6, atol=1e-7)
    assert (idx == ref_idx).mean() > 0.99  # ties between equidistant neighbours may order either way


def _camera() -> Cameras:
    a = math.radians(10.0)
    c2w = torch.tensor([[math.cos(a), 0, math.sin(a), 0.3], [0, 1, 0, -0.1], [-math.sin(a), 0, math.cos(a), 0.2]])
    return Cameras(
        camera_to_worlds=c2w[None],
        fx=torch.tensor([[40.0]]),
        fy=torch.tensor([[42.0]]),
        cx=torch.tensor([[32.0]]),
        cy=torch.tensor([[24.0]]),
        width=torch.tensor([[64]]),
        height=torch.tensor([[48]]),
        camera_type=CameraType.PERSPECTIVE,
    )


@pytest.mark.parametrize("training", [True, False])
def test_get_outputs_matches_splatfactos(splatfacto_on_cpu, training):
    """`SplatfactoBase.get_outputs` (through `RegSplatfactoModel.render`) against splatfacto's own
    `get_outputs` on the same model and camera: colour, depth, opacity and background, at the
    training resolution of the schedule (a quarter at step 2,500) and in eval (full, SH degree 2)."""
    model = _setup(_ours(), _seeds())
    model.train(training)
    model.step, model.optimizers = 2500, None  # the trainer sets both
    assert model.downscale_factor() == (4 if training else 1)
    size = (12, 16) if training else (48, 64)
    outputs = []
    for get_outputs in (splatfacto.SplatfactoModel.get_outputs, type(model).get_outputs):
        camera = _camera()
        if training:  # the datamanager's host-side size (ours reads it; splatfacto ignores it)
            camera.metadata = {"cam_idx": 0, "image_size_hw": (48, 64)}
        outputs.append(get_outputs(model, camera))
        assert model.last_size == size
    theirs, ours = outputs
    assert ours.keys() == theirs.keys() and ours["rgb"].shape == (*size, 3)
    assert 0.2 < float(ours["accumulation"].detach().mean()) < 0.99
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-5, atol=1e-5, msg=key)


def test_downscale_factor_follows_splatfactos_resolution_schedule():
    model = _setup(_ours(), _seeds(50))
    cfg = model.config
    schedule = cfg.resolution_schedule
    for step, factor in ((0, 4), (schedule - 1, 4), (schedule, 2), (2 * schedule, 1), (10 * schedule, 1)):
        model.step = step
        assert model.train().downscale_factor() == factor and model.eval().downscale_factor() == 1


def test_priors_are_cached_on_the_models_device(monkeypatch):
    """`FullImageDatamanager._load_images`'s data, with the priors moved where the images are cached
    ("gpu": the model's device, `meta` standing in for it here) and left alone otherwise."""

    def load_images(self, split, cache_images_device):
        priors = {"depth_prior": torch.ones(4, 5, 1), "normal_prior": torch.ones(4, 5, 3), "other": torch.ones(1)}
        return [{"image": torch.zeros(4, 5, 3), **priors}, {"image": torch.zeros(4, 5, 3)}]

    monkeypatch.setattr(FullImageDatamanager, "_load_images", load_images)
    manager = RegDatamanager.__new__(RegDatamanager)  # no dataset needed for this method
    manager.device = "meta"
    assert manager.dataset_type is RegDataset  # the generic argument still picks the dataset
    for cache, moved in (("gpu", True), ("cpu", False)):
        first, second = manager._load_images("train", cache)
        on_device = [first[k].is_meta for k in ("image", "depth_prior", "normal_prior", "other")]
        assert on_device == [False, moved, moved, False]
        assert second.keys() == {"image"}
