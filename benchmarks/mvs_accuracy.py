"""Accuracy and speed of `reloc-mvs --backend planesweep` against the synthetic worlds' exact depth:
AbsRel, RMSE, delta<1.25, completeness and normal error, for the raw sweep and for several
consistency-filter and hole-filling settings (the raw depths are computed once and reused by
every setting).

    python -m benchmarks.mvs_accuracy --worlds /tmp/tiny /tmp/small [--max-side 344] [--json out.json]
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import platform
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from reloc.eval.depth import DepthErrors
from reloc.mvs.consistency import ConsistencyConfig
from reloc.mvs.fill import FillConfig
from reloc.mvs.pipeline import MVSPipelineConfig, run_submap
from reloc.mvs.planesweep import PlaneSweepBackend, PlaneSweepConfig
from splatmap.mapdata import load_map

STRICT = ConsistencyConfig(min_views=1, max_reprojection_px=0.5, max_relative_depth=0.02)
TWO_VIEWS = ConsistencyConfig(min_views=2, max_reprojection_px=1.0, max_relative_depth=0.05)
SETTINGS = {  # name: (consistency filter, hole filling); the first computes the raw depths
    "raw sweep": (None, None),
    "filter (1 view, 1 px, 5 %)": (ConsistencyConfig(), None),
    "default: filter + plane fill": (ConsistencyConfig(), FillConfig()),
    "1 view, 0.5 px, 2 % + fill": (STRICT, FillConfig()),
    "2 views, 1 px, 5 % + fill": (TWO_VIEWS, FillConfig()),
    "filter + fill, 4 quarters (interpolation only)": (ConsistencyConfig(), FillConfig(min_quadrants=4)),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=Path, nargs="+", required=True)
    parser.add_argument("--submaps", nargs="*", default=None, help="only these submap names")
    parser.add_argument("--max-side", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true", help="recompute cached raw depths")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="PlaneSweepConfig overrides")
    args = parser.parse_args()
    overrides = {k: ast.literal_eval(v) for k, v in (a.split("=", 1) for a in args.set)}
    config = PlaneSweepConfig(max_side=args.max_side, **overrides)
    backend = PlaneSweepBackend(config)
    device = (
        torch.cuda.get_device_name() if backend.device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    )
    rows = []
    for world in args.worlds:
        entries = [e for e in load_map(world) if not args.submaps or e.name in args.submaps]
        seconds = []
        for i, (name, (filt, fill)) in enumerate(SETTINGS.items()):
            total = DepthErrors()
            for e in entries:
                config = MVSPipelineConfig(consistency=filt, fill=fill, overwrite=args.overwrite and i == 0)
                s = run_submap(e.path, backend, config)
                if s["seconds_per_frame"] is not None:
                    seconds.append(s["seconds_per_frame"])
                total = total + DepthErrors(**s["accuracy_sums"]["filtered"])
            rows.append(
                {
                    "world": world.name,
                    "setting": name,
                    "submaps": len(entries),
                    "seconds_per_frame": sum(seconds) / len(seconds) if seconds else None,
                    **total.summary(),
                }
            )
        # leave the default priors in place
        for e in entries:
            run_submap(e.path, backend, MVSPipelineConfig())
    table = Table(title=f"plane-sweep MVS vs exact depth, {device}")
    for col in ("world", "setting", "AbsRel", "RMSE m", "δ<1.25", "complete", "normal °", "s/frame"):
        table.add_column(col, justify="right")
    for r in rows:
        sec = f"{r['seconds_per_frame']:.2f}" if r["seconds_per_frame"] is not None else "cached"
        table.add_row(
            r["world"],
            r["setting"],
            f"{r['abs_rel']:.4f}",
            f"{r['rmse_m']:.3f}",
            f"{r['delta1']:.3f}",
            f"{r['completeness']:.1%}",
            f"{r.get('normal_mean_angle_deg', float('nan')):.1f}",
            sec,
        )
    Console(width=150).print(table)
    if args.json:
        meta = {"device": device, "host": platform.node(), "planesweep": dataclasses.asdict(config), "rows": rows}
        args.json.write_text(json.dumps(meta, indent=1) + "\n")


if __name__ == "__main__":
    main()
