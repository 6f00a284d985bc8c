"""Forward + backward time of the pure-PyTorch rasterizer and gsplat's CUDA kernels on the scenes of the
parity tests (`benchmarks.scenes.RASTER_CASES`; the parity itself is asserted by
tests/cuda/test_raster_parity.py). Needs a CUDA GPU and gsplat 1.4.0.

    python -m benchmarks.raster_gpu_parity [--json timing.json]

Both renderers get the same CUDA tensors (ours through `backend="torch"`): SH degree 3, `RGB+ED`,
`absgrad`, loss = random weights · (RGB, ED, alpha).
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from rich.console import Console
from rich.table import Table

from benchmarks.scenes import RASTER_CASES, RASTER_INPUTS, random_scene, render_scene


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
    row = {"gaussians": n, "width": width, "height": height, "footprint_px": list(footprint), "mode": mode}
    for backend in ("gsplat", "torch"):
        params = {k: scene[k].clone().requires_grad_(True) for k in RASTER_INPUTS}

        def step(params=params, backend=backend):
            out, alpha, _ = render_scene(scene, params, backend, mode)
            (torch.cat([out, alpha], -1) * weights).sum().backward()

        row[f"{backend}_fwd_bwd_ms"] = _time(step)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("raster_gpu_parity needs a CUDA GPU (it times gsplat's kernels)")
    import gsplat

    rows = [run_case(*case) for case in RASTER_CASES]
    table = Table(title=f"torch rasterizer vs gsplat {gsplat.__version__} CUDA on {torch.cuda.get_device_name()}")
    for col in ("case", "ms gsplat", "ms torch"):
        table.add_column(col)
    for r in rows:
        case = f"{r['gaussians']:,} {r['width']}x{r['height']} {r['footprint_px']} {r['mode']}"
        table.add_row(case, f"{r['gsplat_fwd_bwd_ms']:.2f}", f"{r['torch_fwd_bwd_ms']:.2f}")
    Console(width=200).print(table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "device": torch.cuda.get_device_name(),
                    "torch": torch.__version__,
                    "gsplat": gsplat.__version__,
                    "cases": rows,
                },
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
