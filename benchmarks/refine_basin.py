"""Convergence basin of render-and-compare refinement (reloc.pose.refine) against the ideal map:
the world's own terrain renderer. Starts are a keyframe's true pose perturbed by growing offsets
(in random directions); reports, per matcher and offset, how often the refinement is verified and
how close it lands.

    python -m benchmarks.refine_basin --world outputs/demo/world --preset small --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from reloc.pose.features import make_matcher
from reloc.pose.refine import RefineConfig, refine_pose
from reloc.world.config import PRESETS
from reloc.world.terrain_view import keyframe_in_world, terrain_renderer
from splatmap.camera import rigid, rotation_angle_deg

OFFSETS = ((0.25, 1.0), (0.5, 2.5), (1.0, 5.0), (2.0, 10.0), (4.0, 20.0))  # (metres, degrees)


def perturbed(c2w: np.ndarray, metres: float, degrees: float, rng: np.random.Generator) -> np.ndarray:
    """`c2w` moved by `metres` and turned by `degrees`, both about random directions."""
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    R = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(degrees))[0]
    return c2w @ rigid(R, np.zeros(3)) @ rigid(np.eye(3), shift / np.linalg.norm(shift) * metres)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", type=Path, required=True)
    ap.add_argument("--preset", default="small", help="the preset the world was generated from")
    ap.add_argument("--matchers", nargs="+", default=["aliked-lightglue", "sift"])
    ap.add_argument("--keyframes", type=int, default=3, help="keyframes (spread over submap 0) to start from")
    ap.add_argument("--trials", type=int, default=4, help="random starts per keyframe and offset")
    ap.add_argument("--upscale", type=int, default=1, help="render and match at this multiple of the keyframe size")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    cfg = PRESETS[args.preset][1]
    n_frames = int(json.loads((args.world / "map.json").read_text())["submaps"][0]["keyframes"])
    frames = np.linspace(0, n_frames - 1, args.keyframes + 2)[1:-1].round().astype(int)
    rng = np.random.default_rng(0)
    rows, console = [], Console()
    for frame in frames:
        gt, K, (w, h) = keyframe_in_world(args.world, 0, int(frame))
        K, w, h = np.diag([args.upscale, args.upscale, 1.0]) @ K, w * args.upscale, h * args.upscale
        render = terrain_renderer(cfg, gt[:2, 3])
        query, _ = render(gt, K, w, h, seed=1)
        for metres, degrees in OFFSETS:
            starts = [perturbed(gt, metres, degrees, rng) for _ in range(args.trials)]
            for name in args.matchers:
                matcher = make_matcher(name)
                for start in starts:
                    t0 = time.perf_counter()
                    res = refine_pose(query, K, start, render, matcher, RefineConfig())
                    rows.append(
                        {
                            "frame": int(frame),
                            "offset_m": metres,
                            "offset_deg": degrees,
                            "matcher": name,
                            "refined": res.verified,
                            "rounds": len(res.diagnostics["rounds"]),
                            "s": time.perf_counter() - t0,
                            "t_err_m": float(np.linalg.norm(res.c2w_cv[:3, 3] - gt[:3, 3])),
                            "r_err_deg": float(rotation_angle_deg(res.c2w_cv[:3, :3], gt[:3, :3])),
                        }
                    )
    table = Table(
        title=f"refinement against the ideal map ({args.world}, {w}x{h}, {len(frames)} keyframes x "
        f"{args.trials} starts)"
    )
    for col in ("matcher", "start offset", "verified", "median error (verified)", "max error (verified)", "s / query"):
        table.add_column(col, justify="right")
    summary = []
    for name in args.matchers:
        for metres, degrees in OFFSETS:
            sel = [r for r in rows if r["matcher"] == name and r["offset_m"] == metres]
            ok = [r for r in sel if r["refined"]]
            item = {
                "matcher": name,
                "offset_m": metres,
                "offset_deg": degrees,
                "n": len(sel),
                "verified": len(ok),
                "median_t_m": statistics.median(r["t_err_m"] for r in ok) if ok else None,
                "median_r_deg": statistics.median(r["r_err_deg"] for r in ok) if ok else None,
                "max_t_m": max(r["t_err_m"] for r in ok) if ok else None,
                "max_r_deg": max(r["r_err_deg"] for r in ok) if ok else None,
                "median_s": statistics.median(r["s"] for r in sel),
            }
            summary.append(item)
            fmt = lambda t, r: "-" if t is None else f"{t:.3f} m / {r:.2f}°"
            table.add_row(
                name,
                f"{metres} m / {degrees}°",
                f"{len(ok)}/{len(sel)}",
                fmt(item["median_t_m"], item["median_r_deg"]),
                fmt(item["max_t_m"], item["max_r_deg"]),
                f"{item['median_s']:.2f}",
            )
    console.print(table)
    if args.json:
        args.json.write_text(
            json.dumps({"world": str(args.world), "size": [w, h], "summary": summary, "rows": rows}, indent=1)
        )


if __name__ == "__main__":
    main()
