"""The pure-PyTorch rasterizer against gsplat's CUDA kernels on the scenes of
`benchmarks.scenes.RASTER_CASES` (the targets of issue 2), gsplat's separate depth pass against its
one-pass render, and the dispatch's SH colours against gsplat's own. Needs a CUDA GPU:
`RELOC_TEST_CUDA=1 pytest tests/cuda`.

Both renderers get the same CUDA tensors; ours runs through `backend="torch"`. Loss = random
weights · (RGB, ED, alpha), SH degree 3, `absgrad`.
"""

from __future__ import annotations

import pytest
import torch

from benchmarks.scenes import RASTER_CASES, RASTER_INPUTS, random_scene, render_scene
from regsplatfacto.raster import rasterization, render_expected_depth
from regsplatfacto.raster.composite import ALPHA_MAX, ALPHA_MIN, _enumerate_pairs
from regsplatfacto.raster.projection import project_gaussians

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA GPU: RELOC_TEST_CUDA=1 pytest tests/cuda"
)

MEAN_ABS, MAX_ABS, GRAD_REL = 1e-4, 1e-3, 1e-3
"""Issue 2's targets: colour, depth (and alpha) mean and max absolute error; gradients
‖g_ours − g_gsplat‖ / ‖g_gsplat‖ per input."""
CUT_MARGIN = 2e-3
"""Relative margin around the 1/255 alpha cut inside which the two implementations may decide a pair
differently. gsplat evaluates the Gaussian with fast-math `__expf` (a few ulp) on a projection of its own;
the larger share is the projected mean, which float32 holds to ~4e-5 px at x = 320 and which moves sigma
by up to ~2e-4 there (a dx · 4e-5 px at the cut's distance): 2e-3 in alpha is ten times that."""
CASE_IDS = [f"{n // 1000}k-{w}x{h}-{fp[0]}-{fp[1]}px-{mode}" for n, w, h, fp, mode in RASTER_CASES]


def _rel(ours: torch.Tensor, theirs: torch.Tensor) -> float:
    return float((ours - theirs).norm() / theirs.norm().clamp_min(1e-30))


def undecided_pixels(scene: dict, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """`(clamped [H, W], near_cut [H, W])` bool, from the inputs: pixels where a composited pair's alpha
    reaches the 0.999 clamp (its derivative is undefined there), and pixels with a pair whose alpha is
    within `CUT_MARGIN` of the 1/255 cut (either renderer may keep or skip it). The pairs are enumerated
    with opacities raised by the margin, so that those just below the cut are found too."""
    with torch.no_grad():
        width, height = scene["width"], scene["height"]
        proj = project_gaussians(
            scene["means"],
            scene["quats"],
            scene["scales"],
            scene["viewmats"],
            scene["Ks"],
            width,
            height,
            calc_compensations=mode == "antialiased",
        )
        compensations = proj.compensations if proj.compensations is not None else 1.0
        opac = (scene["opacities"][None] * compensations).reshape(-1)
        camera = torch.zeros(len(opac), dtype=torch.long, device=opac.device)
        pairs = _enumerate_pairs(
            proj.means2d.reshape(-1, 2),
            proj.conics.reshape(-1, 3),
            opac * (1 + CUT_MARGIN),
            proj.depths.reshape(-1),
            proj.radii.reshape(-1),
            camera,
            width,
            height,
            16,
        )
        alpha = opac[pairs.gid] * pairs.gauss
        masks = []
        for hit in (alpha > ALPHA_MAX, alpha < ALPHA_MIN * (1 + CUT_MARGIN)):
            mask = torch.zeros(height * width, dtype=torch.bool, device=opac.device)
            mask[pairs.pix[hit]] = True
            masks.append(mask.reshape(height, width))
    return masks[0], masks[1]


@pytest.fixture(scope="module", params=RASTER_CASES, ids=CASE_IDS)
def case(request) -> dict:
    n, width, height, footprint, mode = request.param
    scene = random_scene(n, width, height, footprint_px=footprint, device="cuda")
    weights = torch.randn(1, height, width, 5, generator=torch.Generator().manual_seed(1)).to("cuda")
    runs = {}
    for backend in ("gsplat", "torch"):
        params = {k: scene[k].clone().requires_grad_(True) for k in RASTER_INPUTS}
        out, alpha, meta = render_scene(scene, params, backend, mode)
        (torch.cat([out, alpha], -1) * weights).sum().backward()
        grads = {k: params[k].grad for k in RASTER_INPUTS}
        grads.update(means2d=meta["means2d"].grad, absgrad=meta["means2d"].absgrad)
        alpha = alpha.detach()[0, ..., 0]
        runs[backend] = {"out": out.detach()[0], "alpha": alpha, "radii": meta["radii"], "grads": grads}
    clamped, near_cut = undecided_pixels(scene, mode)
    return {"scene": scene, "mode": mode, "weights": weights, "clamped": clamped, "near_cut": near_cut, **runs}


def test_the_same_gaussians_are_in_view(case):
    assert torch.equal(case["gsplat"]["radii"], case["torch"]["radii"])


def test_colour_alpha_and_depth_match_gsplat(case):
    """Means over every pixel, maxima over the pixels that no threshold decision can tell apart
    (`undecided_pixels`: 2-6 % of them here); depth where the render is not transparent (alpha > 0.01)."""
    g, t = case["gsplat"], case["torch"]
    decided = ~(case["clamped"] | case["near_cut"])
    assert float(decided.float().mean()) > 0.9, "the margins must leave nearly all pixels to the check"
    covered = g["alpha"] > 0.01
    errors = {
        "rgb": ((g["out"][..., :3] - t["out"][..., :3]).abs().amax(-1), torch.ones_like(covered)),
        "alpha": ((g["alpha"] - t["alpha"]).abs(), torch.ones_like(covered)),
        "depth": ((g["out"][..., 3] - t["out"][..., 3]).abs(), covered),
    }
    for name, (err, where) in errors.items():
        assert float(err[where].mean()) <= MEAN_ABS, name
        worst = err * (where & decided)
        i, j = divmod(int(worst.argmax()), worst.shape[1])
        assert float(worst[i, j]) <= MAX_ABS, f"{name} differs by {float(worst[i, j]):.2e} at pixel ({i}, {j})"


def test_gradients_match_gsplat(case):
    for name, theirs in case["gsplat"]["grads"].items():
        assert _rel(case["torch"]["grads"][name], theirs) <= GRAD_REL, name


def test_gsplat_depth_pass_matches_its_one_pass_render(case):
    """`render_expected_depth` on gsplat's projection (its private `rasterize_to_pixels`, through
    regsplatfacto/upstream.py) gives the one-pass RGB+ED depth and the same total gradient of every input,
    and the colour pass's share of the `means2d` gradient equals that of a colour-only render."""
    scene, mode, weights = case["scene"], case["mode"], case["weights"]
    grads, depth = {}, {}
    for name in ("one pass", "two passes", "colour only"):
        params = {k: scene[k].clone().requires_grad_(True) for k in RASTER_INPUTS}
        render_mode = "RGB+ED" if name == "one pass" else "RGB"
        out, alpha, meta = render_scene(scene, params, "gsplat", mode, absgrad=False, render_mode=render_mode)
        loss = (out[..., :3] * weights[..., :3]).sum()
        depth_grad = 0.0
        if name == "one pass":
            depth[name] = out[..., 3:]
        elif name == "two passes":
            depth[name], _, means2d_depth = render_expected_depth(meta, backend="gsplat")
        if name != "colour only":
            loss = loss + (depth[name] * weights[..., 3:4]).sum()
        loss.backward()
        if name == "two passes":
            depth_grad = means2d_depth.grad
        grads[name] = {k: params[k].grad for k in RASTER_INPUTS}
        grads[name]["colour means2d"] = meta["means2d"].grad - depth_grad
    covered = alpha[0, ..., 0] > 0.01
    assert float((depth["two passes"] - depth["one pass"]).abs()[0, ..., 0][covered].max()) <= 1e-5
    for k in RASTER_INPUTS:
        assert _rel(grads["two passes"][k], grads["one pass"][k]) <= 1e-5, k
    assert _rel(grads["two passes"]["colour means2d"], grads["colour only"]["colour means2d"]) <= 1e-5


def test_dispatch_sh_colours_match_gsplats(case):
    """The dispatch evaluates SH itself (camera centres in closed form, no `torch.inverse`): the same render
    and gradients as `gsplat.rasterization` evaluating them."""
    import gsplat

    scene, weights = case["scene"], case["weights"]
    outs, grads = {}, {}
    for name, render in (("native", gsplat.rasterization), ("dispatch", rasterization)):
        params = {k: scene[k].clone().requires_grad_(True) for k in RASTER_INPUTS}
        out, alpha, _ = render(
            *(params[k] for k in RASTER_INPUTS),
            scene["viewmats"],
            scene["Ks"],
            scene["width"],
            scene["height"],
            sh_degree=scene["sh_degree"],
            render_mode="RGB+ED",
            packed=False,
            rasterize_mode=case["mode"],
        )
        (torch.cat([out, alpha], -1) * weights).sum().backward()
        outs[name], grads[name] = out.detach(), {k: params[k].grad for k in RASTER_INPUTS}
    assert float((outs["native"] - outs["dispatch"]).abs().max()) <= 1e-6
    for k in RASTER_INPUTS:
        assert _rel(grads["dispatch"][k], grads["native"][k]) <= 1e-6, k
