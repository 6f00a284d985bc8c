"""Parity of the pure-PyTorch rasterizer with gsplat's CUDA kernels on identical scenes: colours,
alphas, expected depth and the gradients of every input (needs a CUDA GPU and gsplat 1.4.0); on
gsplat, the separate depth pass (`render_expected_depth`) against the one-pass RGB+ED render; and
our dispatch's SH colours (camera centres in closed form, no `torch.inverse`) against
`gsplat.rasterization`'s own.

    python -m benchmarks.raster_gpu_parity [--json parity.json]

Both renderers get the same CUDA tensors; ours runs through `backend="torch"`. Pixels "hit by
clamping" are those where a contributing Gaussian's alpha reached the 0.999 clamp (gsplat and we
agree on the clamp, but its derivative is undefined there); the max colour error is reported on
the others and on all pixels.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from rich.console import Console
from rich.table import Table

from benchmarks.scenes import random_scene
from regsplatfacto.raster import rasterization, render_expected_depth
from regsplatfacto.raster.composite import ALPHA_MAX, _enumerate_pairs
from regsplatfacto.raster.projection import project_gaussians

CASES = [  # (gaussians, width, height, footprint std-dev range in px, rasterize_mode)
    (5_000, 64, 48, (0.3, 1.2), "classic"),
    (20_000, 128, 96, (0.3, 1.2), "classic"),
    (100_000, 320, 240, (0.3, 1.2), "classic"),
    (20_000, 128, 96, (0.5, 6.0), "classic"),
    (20_000, 128, 96, (0.3, 1.2), "antialiased"),
]
INPUTS = ("means", "quats", "scales", "opacities", "colors")


def _render(scene, params, backend, mode, absgrad=True, render_mode="RGB+ED"):
    out, alpha, meta = rasterization(
        params["means"], params["quats"], params["scales"], params["opacities"], params["colors"],
        scene["viewmats"], scene["Ks"], scene["width"], scene["height"], sh_degree=scene["sh_degree"],
        render_mode=render_mode, packed=False, absgrad=absgrad, rasterize_mode=mode, backend=backend,
    )  # fmt: skip
    meta["means2d"].retain_grad()
    return out, alpha, meta


def _depth_pass(scene, mode, weights, backend="gsplat") -> dict:
    """gsplat's one-pass RGB+ED render against RGB + `render_expected_depth` on the same backend:
    depth, the total gradient of every input, and the colour pass's share of the `means2d`
    gradient (the densification statistic) against a colour-only render."""
    grads, depth = {}, {}
    for name in ("one pass", "two passes", "colour only"):
        params = {k: scene[k].clone().requires_grad_(True) for k in INPUTS}
        out, alpha, meta = _render(scene, params, backend, mode, absgrad=False,
                                   render_mode="RGB+ED" if name == "one pass" else "RGB")  # fmt: skip
        loss = (out[..., :3] * weights[..., :3]).sum()
        if name == "one pass":
            depth[name] = out[..., 3:]
        elif name == "two passes":
            depth[name], _, means2d_depth = render_expected_depth(meta, backend=backend)
        if name != "colour only":
            loss = loss + (depth[name] * weights[..., 3:4]).sum()
        loss.backward()
        grads[name] = {k: params[k].grad for k in INPUTS}
        grads[name]["colour means2d"] = meta["means2d"].grad - (means2d_depth.grad if name == "two passes" else 0)
    covered = alpha[0, ..., 0] > 0.01

    def rel(a, b):
        return float((a - b).norm() / b.norm().clamp_min(1e-30))

    return {
        "depth_max_abs": float((depth["two passes"] - depth["one pass"]).abs()[0, ..., 0][covered].max()),
        "grad_rel": {k: rel(grads["two passes"][k], grads["one pass"][k]) for k in INPUTS},
        "colour_means2d_rel": rel(grads["two passes"]["colour means2d"], grads["colour only"]["colour means2d"]),
    }


def _native_sh(scene, mode, weights) -> dict:
    """`gsplat.rasterization` evaluating the SH itself against our dispatch (SH colours computed
    before the call): largest difference of the render and of every input's gradient."""
    import gsplat

    outs, grads = {}, {}
    for name in ("native", "dispatch"):
        params = {k: scene[k].clone().requires_grad_(True) for k in INPUTS}
        render = gsplat.rasterization if name == "native" else rasterization
        out, alpha, _ = render(
            params["means"], params["quats"], params["scales"], params["opacities"], params["colors"],
            scene["viewmats"], scene["Ks"], scene["width"], scene["height"], sh_degree=scene["sh_degree"],
            render_mode="RGB+ED", packed=False, rasterize_mode=mode,
        )  # fmt: skip
        (torch.cat([out, alpha], -1) * weights).sum().backward()
        outs[name], grads[name] = out.detach(), {k: params[k].grad for k in INPUTS}
    return {
        "render_max_abs": float((outs["native"] - outs["dispatch"]).abs().max()),
        "grad_rel": {k: float((grads["dispatch"][k] - grads["native"][k]).norm() / grads["native"][k].norm().clamp_min(1e-30))
                     for k in INPUTS},  # fmt: skip
    }


def _project(scene, mode):
    return project_gaussians(
        scene["means"], scene["quats"], scene["scales"], scene["viewmats"], scene["Ks"], scene["width"],
        scene["height"], calc_compensations=mode == "antialiased",
    )  # fmt: skip


def _clamped_pixels(scene, mode) -> torch.Tensor:
    """[H, W] bool: pixels where some composited pair sits at the 0.999 alpha clamp."""
    with torch.no_grad():
        proj = _project(scene, mode)
        opac = scene["opacities"][None] * (proj.compensations if proj.compensations is not None else 1.0)
        n = scene["means"].shape[0]
        pairs = _enumerate_pairs(
            proj.means2d.reshape(-1, 2), proj.conics.reshape(-1, 3), opac.reshape(-1), proj.depths.reshape(-1),
            proj.radii.reshape(-1), torch.zeros(n, dtype=torch.long, device=opac.device),
            scene["width"], scene["height"], 16,
        )  # fmt: skip
        mask = torch.zeros(scene["height"] * scene["width"], dtype=torch.bool, device=opac.device)
        mask[pairs.pix[opac.reshape(-1)[pairs.gid] * pairs.gauss > ALPHA_MAX]] = True
    return mask.reshape(scene["height"], scene["width"])


def _explain_outliers(scene, mode, out_g, out_t, alpha_g, alpha_t, tol=1e-3, max_pixels=8) -> list[dict]:
    """For pixels whose colours differ by more than `tol`, the decisions that could flip between
    the two implementations: Gaussians whose alpha at the pixel is within 2 % of the 1/255 cut,
    and the transmittance there (the 1e-4 early stop)."""
    err = (out_g[0, ..., :3] - out_t[0, ..., :3]).abs().amax(-1)
    rows, cols = torch.nonzero(err > tol, as_tuple=True)
    if not len(rows):
        return []
    with torch.no_grad():
        proj = _project(scene, mode)
        opac = scene["opacities"] * (proj.compensations[0] if proj.compensations is not None else 1.0)
        report = []
        for i, j in zip(rows[:max_pixels].tolist(), cols[:max_pixels].tolist()):
            d = proj.means2d[0] - torch.tensor([j + 0.5, i + 0.5], device=opac.device)
            a, b, c = proj.conics[0].unbind(-1)
            sigma = 0.5 * (a * d[:, 0] ** 2 + c * d[:, 1] ** 2) + b * d[:, 0] * d[:, 1]
            alpha = torch.clamp_max(opac * torch.exp(-sigma), ALPHA_MAX) * (proj.radii[0] > 0)
            near_cut = ((alpha > (1 / 255) * 0.98) & (alpha < (1 / 255) * 1.02)).sum()
            report.append({"pixel": [i, j], "rgb_abs_diff": float(err[i, j]), "alphas_within_2pct_of_cut": int(near_cut),
                           "alpha_gsplat": float(alpha_g[0, i, j, 0]), "alpha_torch": float(alpha_t[0, i, j, 0])})  # fmt: skip
    return report


def _time(fn, repeats=20) -> float:
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    torch.cuda.synchronize()
    return 1e3 * (time.perf_counter() - t0) / repeats


def run_case(n, width, height, footprint, mode, device="cuda") -> dict:
    scene = random_scene(n, width, height, footprint_px=footprint, device=device)
    weights = torch.randn(1, height, width, 5, generator=torch.Generator().manual_seed(1)).to(device)
    results, grads = {}, {}
    for backend in ("gsplat", "torch"):
        params = {k: scene[k].clone().requires_grad_(True) for k in INPUTS}
        out, alpha, meta = _render(scene, params, backend, mode)
        loss = (torch.cat([out, alpha], -1) * weights).sum()
        loss.backward()
        results[backend] = (out.detach(), alpha.detach(), meta["radii"])
        grads[backend] = {k: params[k].grad for k in INPUTS}
        grads[backend]["means2d"] = meta["means2d"].grad
        grads[backend]["absgrad"] = meta["means2d"].absgrad

        def step(params=params, backend=backend):
            o, a, m = _render(scene, params, backend, mode)
            (torch.cat([o, a], -1) * weights).sum().backward()

        results[backend + "_ms"] = _time(step)

    (og, ag, rg), (ot, at, rt) = results["gsplat"], results["torch"]
    clamped = _clamped_pixels(scene, mode)
    free = ~clamped
    rgb_err = (og[0, ..., :3] - ot[0, ..., :3]).abs()
    covered = ag[0, ..., 0] > 0.01
    depth_err = (og[0, ..., 3] - ot[0, ..., 3]).abs()[covered]
    alpha_err = (ag - at).abs()
    row = {
        "gaussians": n, "width": width, "height": height, "footprint_px": list(footprint), "mode": mode,
        "radii_equal": bool(torch.equal(rg, rt)),
        "clamped_pixel_fraction": float(clamped.float().mean()),
        "rgb_mean_abs": float(rgb_err.mean()), "rgb_max_abs": float(rgb_err.max()),
        "rgb_max_abs_unclamped": float(rgb_err[free].max()) if free.any() else 0.0,
        "rgb_pixels_over_1e-3": int((rgb_err.amax(-1) > 1e-3).sum()),
        "alpha_mean_abs": float(alpha_err.mean()), "alpha_max_abs": float(alpha_err.max()),
        "depth_mean_abs": float(depth_err.mean()), "depth_max_abs": float(depth_err.max()),
        "depth_max_abs_unclamped": float((og[0, ..., 3] - ot[0, ..., 3]).abs()[covered & free].max()),
        "gsplat_fwd_bwd_ms": results["gsplat_ms"], "torch_fwd_bwd_ms": results["torch_ms"],
        "grad_rel": {},
        "outliers": _explain_outliers(scene, mode, og, ot, ag, at),
        "depth_pass": _depth_pass(scene, mode, weights),
        "native_sh": _native_sh(scene, mode, weights),
    }  # fmt: skip
    for k in grads["gsplat"]:
        g, t = grads["gsplat"][k], grads["torch"][k]
        row["grad_rel"][k] = float((g - t).norm() / g.norm().clamp_min(1e-30))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("raster_gpu_parity needs a CUDA GPU (gsplat's kernels are the reference here)")
    import gsplat

    rows = [run_case(*case) for case in CASES]
    table = Table(title=f"torch rasterizer vs gsplat {gsplat.__version__} CUDA on {torch.cuda.get_device_name()}")
    for col in ("case", "clamped px", "rgb mean|max (unclamped)", "alpha max", "ED mean|max (unclamped)",
                "grad rel (means quats scales opac sh means2d absgrad)", "ms gsplat|torch",
                "gsplat depth pass: ED max | grad rel max | colour means2d rel",
                "our SH vs gsplat's: render max | grad rel max"):  # fmt: skip
        table.add_column(col)
    for r in rows:
        g, d = r["grad_rel"], r["depth_pass"]
        table.add_row(
            f"{r['gaussians']:,} {r['width']}x{r['height']} {r['footprint_px']} {r['mode']}",
            f"{100 * r['clamped_pixel_fraction']:.1f}%",
            f"{r['rgb_mean_abs']:.1e} | {r['rgb_max_abs']:.1e} ({r['rgb_max_abs_unclamped']:.1e})",
            f"{r['alpha_max_abs']:.1e}",
            f"{r['depth_mean_abs']:.1e} | {r['depth_max_abs']:.1e} ({r['depth_max_abs_unclamped']:.1e})",
            " ".join(f"{g[k]:.1e}" for k in ("means", "quats", "scales", "opacities", "colors", "means2d", "absgrad")),
            f"{r['gsplat_fwd_bwd_ms']:.2f} | {r['torch_fwd_bwd_ms']:.2f}",
            f"{d['depth_max_abs']:.1e} | {max(d['grad_rel'].values()):.1e} | {d['colour_means2d_rel']:.1e}",
            f"{r['native_sh']['render_max_abs']:.1e} | {max(r['native_sh']['grad_rel'].values()):.1e}",
        )
    Console(width=200).print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": torch.cuda.get_device_name(), "torch": torch.__version__,
                       "gsplat": gsplat.__version__, "cases": rows}, f, indent=2)  # fmt: skip


if __name__ == "__main__":
    main()
