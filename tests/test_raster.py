"""The pure-PyTorch rasterizer against closed forms, gsplat's own torch projection/SH, and a naive
per-pixel transcription of gsplat's CUDA kernel."""

from __future__ import annotations

import math
import sys

import pytest
import torch
from gsplat.cuda._torch_impl import _eval_sh_bases_fast
from gsplat.strategy import DefaultStrategy

from regsplatfacto.raster import rasterization, rasterization_torch, render_expected_depth
from regsplatfacto.raster.projection import project_gaussians
from regsplatfacto.raster.sh import sh_bases
from regsplatfacto.upstream import SyncFreeDefaultStrategy
from tests.raster_oracle import gsplat_projection, naive_render


def _camera(f=40.0, width=33, height=25, dtype=torch.float32):
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return torch.eye(4, dtype=dtype)[None], K[None]


def _random_scene(n=60, seed=3, dtype=torch.float32, sh_degree=None):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([0.8, 0.6, 0.7], dtype=dtype)
    means[:, 2] += 3.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    # Anisotropic: some thin needles, some blobs.
    scales = torch.exp(torch.empty(n, 3, dtype=dtype).uniform_(math.log(0.02), math.log(0.6), generator=g))
    opacities = torch.rand(n, generator=g, dtype=dtype)
    opacities[: n // 3] = 0.99  # saturating Gaussians exercise the 0.999 clamp and the early stop
    if sh_degree is None:
        colors = torch.rand(n, 3, generator=g, dtype=dtype)
    else:
        colors = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.3
    return means, quats, scales, opacities, colors


def test_single_isotropic_gaussian_matches_closed_form():
    """Head-on isotropic Gaussian: footprint variance (f s / z)^2 + 0.3 px^2, alpha o exp(-r^2 / 2 sigma^2)."""
    f, s, z, o, width, height = 40.0, 0.05, 2.0, 0.8, 33, 25
    viewmats, Ks = _camera(f, width, height)
    means = torch.tensor([[0.0, 0.0, z]])
    out, alpha, meta = rasterization_torch(
        means,
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        torch.full((1, 3), s),
        torch.tensor([o]),
        torch.ones(1, 3),
        viewmats,
        Ks,
        width,
        height,
        packed=False,
    )
    var = (f * s / z) ** 2 + 0.3
    jj, ii = torch.meshgrid(torch.arange(width) + 0.5, torch.arange(height) + 0.5, indexing="xy")
    r2 = (jj - width / 2) ** 2 + (ii - height / 2) ** 2
    expected = o * torch.exp(-r2 / (2 * var))
    expected = torch.where(expected >= 1 / 255, expected, torch.zeros_like(expected))
    torch.testing.assert_close(alpha[0, ..., 0], expected, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out[0, ..., 0], expected, atol=1e-6, rtol=1e-5)  # white Gaussian: colour = alpha
    # gsplat 1.4.0 radius: ceil(3 sqrt(b + sqrt(max(0.01, b^2 - det)))) = ceil(3 sqrt(var + 0.1)) here.
    assert int(meta["radii"][0, 0]) == math.ceil(3 * math.sqrt(var + 0.1))
    torch.testing.assert_close(meta["means2d"][0, 0], torch.tensor([width / 2, height / 2]))
    torch.testing.assert_close(meta["conics"][0, 0], torch.tensor([1 / var, 0.0, 1 / var]))


@pytest.mark.parametrize("swap", [False, True])
def test_two_overlapping_gaussians_composite_front_to_back(swap):
    """Two wide Gaussians centred on a pixel: colour o1 c1 + (1 - o1) o2 c2, alpha 1 - (1-o1)(1-o2),
    expected depth (o1 z1 + (1-o1) o2 z2) / alpha, whatever order they are given in."""
    width = height = 9
    viewmats, Ks = _camera(10.0, width, height)
    z1, z2, o1, o2 = 2.0, 5.0, 0.6, 0.7
    c1, c2 = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    means = torch.tensor([[0.0, 0.0, z1], [0.0, 0.0, z2]])
    colors, opac = torch.stack([c1, c2]), torch.tensor([o1, o2])
    if swap:
        means, colors, opac = means.flip(0), colors.flip(0), opac.flip(0)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2)
    bg = torch.tensor([[0.2, 0.3, 0.4]])
    out, alpha, _ = rasterization_torch(
        means,
        quats,
        torch.full((2, 3), 1.0),
        opac,
        colors,
        viewmats,
        Ks,
        width,
        height,
        render_mode="RGB+ED",
        backgrounds=bg,
        packed=False,
    )
    centre = out[0, height // 2, width // 2]
    a = 1 - (1 - o1) * (1 - o2)
    torch.testing.assert_close(centre[:3], o1 * c1 + (1 - o1) * o2 * c2 + (1 - a) * bg[0])
    torch.testing.assert_close(alpha[0, height // 2, width // 2, 0], torch.tensor(a))
    torch.testing.assert_close(centre[3], torch.tensor((o1 * z1 + (1 - o1) * o2 * z2) / a))
    d_out, _, _ = rasterization_torch(
        means, quats, torch.full((2, 3), 1.0), opac, colors, viewmats, Ks, width, height, render_mode="D", packed=False
    )
    torch.testing.assert_close(d_out[0, height // 2, width // 2, 0], torch.tensor(o1 * z1 + (1 - o1) * o2 * z2))


@pytest.mark.parametrize("antialiased", [False, True])
def test_projection_matches_gsplat_torch_impl(antialiased):
    means, quats, scales, _, _ = _random_scene(300)
    means[:20, 2] = -1.0  # behind the camera
    means[20:40, 0] = 40.0  # far outside the view
    viewmats, Ks = _camera()
    ours = project_gaussians(means, quats, scales, viewmats, Ks, 33, 25, calc_compensations=antialiased)
    radii, m2d, depths, conics, comp = gsplat_projection(means, quats, scales, viewmats, Ks, 33, 25, antialiased)
    assert torch.equal(ours.radii, radii)
    v = radii > 0
    assert 100 < int(v.sum()) < 300
    torch.testing.assert_close(ours.means2d[v], m2d[v], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(ours.depths[v], depths[v])
    torch.testing.assert_close(ours.conics[v], conics[v], atol=1e-5, rtol=1e-4)
    if antialiased:
        torch.testing.assert_close(ours.compensations[v], comp[v], atol=1e-5, rtol=1e-4)  # float32 det cancellation


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_sh_bases_match_gsplat(degree):
    dirs = torch.nn.functional.normalize(torch.randn(500, 3, dtype=torch.float64), dim=-1)
    n = (degree + 1) ** 2
    torch.testing.assert_close(sh_bases(degree, dirs), _eval_sh_bases_fast(n, dirs))


@pytest.mark.parametrize("sh_degree", [None, 3])
def test_render_matches_naive_kernel_transcription(sh_degree):
    means, quats, scales, opac, colors = _random_scene(100, sh_degree=sh_degree)
    viewmats, Ks = _camera(30.0, 37, 29)  # not a multiple of the 16-px tile
    bg = torch.tensor([[0.1, 0.5, 0.9]])
    out, alpha, _ = rasterization_torch(
        means,
        quats,
        scales,
        opac,
        colors,
        viewmats,
        Ks,
        37,
        29,
        sh_degree=sh_degree,
        render_mode="RGB+ED",
        backgrounds=bg,
        packed=False,
    )
    ref, ref_alpha = naive_render(means, quats, scales, opac, colors, viewmats[0], Ks[0], 37, 29, sh_degree, bg[0])
    assert float((ref_alpha > 0.9).float().mean()) > 0.2, "the scene should saturate pixels"
    assert float((ref_alpha > 0.9998).float().mean()) > 0.01, "the scene should hit the 1e-4 early stop"
    torch.testing.assert_close(alpha[0, ..., 0], ref_alpha, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(out[0, ..., :3], ref[..., :3], atol=2e-5, rtol=1e-4)
    covered = ref_alpha > 0.01
    torch.testing.assert_close(out[0][covered][:, 3], ref[covered][:, 3], atol=1e-4, rtol=1e-4)


def test_packed_and_unpacked_render_the_same():
    means, quats, scales, opac, colors = _random_scene(80)
    viewmats, Ks = _camera()
    a = rasterization_torch(means, quats, scales, opac, colors, viewmats, Ks, 33, 25, packed=False)
    b = rasterization_torch(means, quats, scales, opac, colors, viewmats, Ks, 33, 25, packed=True)
    torch.testing.assert_close(a[0], b[0])
    assert b[2]["radii"].shape == b[2]["gaussian_ids"].shape and b[2]["radii"].min() > 0


def test_gradcheck_float64():
    means, quats, scales, opac, colors = _random_scene(10, seed=5, dtype=torch.float64)
    scales = scales.clamp(min=0.08)
    opac = opac.clamp(0.05, 0.9)  # keep away from the (non-differentiable) 0.999 clamp
    viewmats, Ks = _camera(12.0, 11, 9, dtype=torch.float64)
    bg = torch.tensor([[0.3, 0.6, 0.1]], dtype=torch.float64)
    inputs = tuple(t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors))

    def render(m, q, s, o, c):
        out, alpha, _ = rasterization_torch(
            m, q, s, o, c, viewmats, Ks, 11, 9, render_mode="RGB+ED", backgrounds=bg, packed=False
        )
        return out, alpha

    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_absgrad_is_sum_of_per_pixel_gradient_magnitudes():
    means, quats, scales, opac, colors = _random_scene(12, seed=7, dtype=torch.float64)
    means.requires_grad_(True)
    viewmats, Ks = _camera(12.0, 8, 6, dtype=torch.float64)
    weights = torch.randn(1, 6, 8, 3, dtype=torch.float64)

    def render():
        return rasterization_torch(means, quats, scales, opac, colors, viewmats, Ks, 8, 6, packed=False, absgrad=True)

    out, _, meta = render()
    meta["means2d"].retain_grad()
    (out * weights).sum().backward()
    expected = torch.zeros_like(meta["means2d"])
    for i in range(6):
        for j in range(8):
            out_p, _, meta_p = render()
            meta_p["means2d"].retain_grad()
            (out_p[0, i, j] * weights[0, i, j]).sum().backward()
            expected += meta_p["means2d"].grad.abs()
    assert expected.abs().sum() > 0
    torch.testing.assert_close(meta["means2d"].absgrad, expected)
    assert meta["means2d"].grad.abs().sum() <= meta["means2d"].absgrad.sum() + 1e-12


def test_default_strategy_refines_with_our_meta():
    """gsplat's DefaultStrategy reads means2d.absgrad, radii, width/height/n_cameras from our meta."""
    means, quats, scales, opac, colors = _random_scene(200)
    params = torch.nn.ParameterDict(
        {
            "means": means,
            "quats": quats,
            "scales": torch.log(scales),
            "opacities": torch.logit(opac.clamp(0.02, 0.98)),
            "colors": colors,
        }
    )
    optimizers = {k: torch.optim.Adam([p], lr=1e-3) for k, p in params.items()}
    strategy = DefaultStrategy(
        refine_start_iter=2,
        refine_every=2,
        reset_every=6,
        grow_grad2d=1e-6,
        pause_refine_after_reset=0,
        absgrad=True,
        verbose=False,
    )
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0)
    viewmats, Ks = _camera()
    target = torch.rand(1, 25, 33, 3)
    counts = []
    for step in range(8):
        out, _, info = rasterization_torch(
            params["means"],
            params["quats"],
            torch.exp(params["scales"]),
            torch.sigmoid(params["opacities"]),
            params["colors"],
            viewmats,
            Ks,
            33,
            25,
            packed=False,
            absgrad=True,
        )
        strategy.step_pre_backward(params, optimizers, state, step, info)
        (out - target).abs().mean().backward()
        strategy.step_post_backward(params, optimizers, state, step, info, packed=False)
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        counts.append(len(params["means"]))
    assert counts[-1] != counts[0], "refinement should have grown or pruned Gaussians"


def test_dispatch_never_touches_gsplat_cuda_on_cpu():
    means, quats, scales, opac, colors = _random_scene(20)
    viewmats, Ks = _camera()
    out_auto = rasterization(means, quats, scales, opac, colors, viewmats, Ks, 33, 25, packed=False)[0]
    out_ref = rasterization_torch(means, quats, scales, opac, colors, viewmats, Ks, 33, 25, packed=False)[0]
    torch.testing.assert_close(out_auto, out_ref)
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        rasterization(means, quats, scales, opac, colors, viewmats, Ks, 33, 25, backend="gsplat")
    assert "gsplat.cuda._backend" not in sys.modules, "a gsplat CUDA function was called on the CPU path"


@pytest.mark.parametrize("packed", [False, True])
def test_separate_depth_pass_renders_expected_depth(packed):
    """`render_expected_depth` on an RGB call's meta gives render mode "ED"'s depth and alpha."""
    means, quats, scales, opac, colors = _random_scene(80)
    viewmats, Ks = _camera()
    ed, ed_alpha, _ = rasterization_torch(
        means, quats, scales, opac, colors, viewmats, Ks, 33, 25, packed=packed, render_mode="ED"
    )
    _, alpha, meta = rasterization_torch(means, quats, scales, opac, colors, viewmats, Ks, 33, 25, packed=packed)
    depth, depth_alpha, _ = render_expected_depth(meta)
    torch.testing.assert_close(depth, ed)
    torch.testing.assert_close(depth_alpha, alpha)
    torch.testing.assert_close(depth_alpha, ed_alpha)
    assert (alpha > 0.5).float().mean() > 0.2, "the scene should cover part of the image"


def test_depth_pass_keeps_gradients_and_leaves_densification_to_colour():
    """With depth in its own pass, every parameter gets the same total gradient as the one-pass
    RGB+ED render, while the densification statistic equals that of the colour loss alone."""
    viewmats, Ks = _camera()
    target_rgb, target_depth = torch.rand(1, 25, 33, 3), 2.0 + 2.0 * torch.rand(1, 25, 33, 1)

    def leaves():
        return [t.clone().requires_grad_() for t in _random_scene(80)]

    def photometric(rgb):
        return (rgb - target_rgb).abs().mean()

    def geometric(depth, alpha):
        return 3.0 * ((depth - target_depth).abs() * (alpha > 0.5)).mean()

    def statistic(info):
        strategy = SyncFreeDefaultStrategy.from_strategy(DefaultStrategy(absgrad=False))
        state = strategy.initialize_state()
        strategy._update_state({"means": torch.zeros(80, 3)}, state, info, packed=False)
        return state["grad2d"]

    runs = {}
    for name in ("one pass", "two passes", "colour only"):
        params = leaves()
        mode = "RGB+ED" if name == "one pass" else "RGB"
        out, alpha, info = rasterization_torch(*params, viewmats, Ks, 33, 25, packed=False, render_mode=mode)
        info["means2d"].retain_grad()
        loss = photometric(out[..., :3])
        if name == "one pass":
            loss = loss + geometric(out[..., 3:], alpha)
        elif name == "two passes":
            depth, depth_alpha, info["means2d_depth"] = render_expected_depth(info)
            loss = loss + geometric(depth, depth_alpha)
        loss.backward()
        runs[name] = ([p.grad for p in params], statistic(info))
    for one, two in zip(runs["one pass"][0], runs["two passes"][0], strict=True):
        torch.testing.assert_close(one, two, atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(runs["two passes"][1], runs["colour only"][1], atol=1e-7, rtol=1e-4)
    # The geometric loss does move the statistic when it shares the pass.
    assert not torch.allclose(runs["one pass"][1], runs["colour only"][1], rtol=0.05)
