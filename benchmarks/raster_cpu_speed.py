"""Forward+backward time of the pure-PyTorch rasterizer on the CPU (splatfacto's call: SH degree 3,
RGB+ED, absgrad, unpacked).

    python benchmarks/raster_cpu_speed.py [--threads 2] [--repeats 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch
from rich.console import Console
from rich.table import Table

from benchmarks.scenes import RASTER_INPUTS, random_scene
from regsplatfacto.raster import rasterization_torch

SIZES = [(5_000, 64, 48), (20_000, 128, 96), (100_000, 320, 240)]
# Footprint ranges (per-axis std-dev in pixels): "reference" matches the density behind the
# ~75 ms pair-list figure in the research notes (~250k bounding-square pairs for 5k Gaussians at
# 64x48); "dense" has ~10x more overlap (a stress case).
SCENES = {"reference": (0.3, 1.2), "dense": (0.5, 6.0)}


def time_case(scene_name: str, n: int, width: int, height: int, repeats: int) -> dict:
    scene = random_scene(n, width, height, footprint_px=SCENES[scene_name])
    params = {k: scene[k].clone().requires_grad_(True) for k in RASTER_INPUTS}

    def render(**options):
        args = (*(params[k] for k in RASTER_INPUTS), scene["viewmats"], scene["Ks"], width, height)
        return rasterization_torch(*args, sh_degree=scene["sh_degree"], packed=False, **options)

    def step():
        out, alpha, meta = render(render_mode="RGB+ED", absgrad=True)
        meta["means2d"].retain_grad()
        (out.square().mean() + alpha.mean()).backward()
        return out

    for _ in range(3):
        step()
    fwd, total = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = render(render_mode="RGB+ED", absgrad=True)[0]
        t1 = time.perf_counter()
        (out.square().mean()).backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        total.append(t2 - t0)
    with torch.no_grad():
        _, alpha, meta = render()
    square_pairs = int(((2 * meta["radii"].float()) ** 2).sum())
    return {
        "scene": scene_name,
        "gaussians": n,
        "width": width,
        "height": height,
        "square_pairs": square_pairs,
        "fwd_ms": 1e3 * statistics.median(fwd),
        "fwd_bwd_ms": 1e3 * statistics.median(total),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = [time_case(name, n, w, h, args.repeats) for name in SCENES for n, w, h in SIZES]
    table = Table(
        title=f"torch rasterizer, {args.threads} threads, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}"
    )
    for col in ("scene", "gaussians", "image", "bounding-square pairs", "forward ms", "forward+backward ms"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["scene"],
            f"{r['gaussians']:,}",
            f"{r['width']}x{r['height']}",
            f"{r['square_pairs']:,}",
            f"{r['fwd_ms']:.1f}",
            f"{r['fwd_bwd_ms']:.1f}",
        )
    Console().print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": args.threads, "torch": torch.__version__, "cases": rows}, f, indent=2)


if __name__ == "__main__":
    main()
