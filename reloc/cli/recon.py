"""`reloc-recon --checkpoints RUN/config.yml ... --out recon.json`: reconstruction metrics of trained
submaps (paper Table I) — Chamfer to the LiDAR cloud (m), and PSNR / SSIM / LPIPS on held-out
keyframes — as JSON keyed by config path, plus the table averaged per method."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from rich.console import Console
from rich.progress import track
from rich.table import Table

from reloc.checkpoints import load_pipeline
from reloc.eval.recon import reconstruction_metrics

TABLE_I_ROWS = {  # method → the paper's row label
    "regsplatfacto-photo": "3DGS",
    "regsplatfacto-mvsa": "3DGS + MVSA",
    "regsplatfacto-lidar": "3DGS + LiDAR",
    "regsplatfacto-chamfer-lidar": "3DGS + Chamfer + LiDAR",
    "regsplatfacto-mvsa-lidar": "3DGS + MVSA + LiDAR",
    "regsplatfacto": "3DGS + MVSA + LiDAR + Chamfer (ours)",
}


@dataclass
class ReconCommand:
    checkpoints: list[Path]
    """Run configs (`outputs/<submap>/<method>/<timestamp>/config.yml`)."""
    out: Path
    """JSON file to write."""


def table_i(results: dict) -> Table:
    """Per method, the mean over its submaps (the paper's Table I layout)."""
    by_method = defaultdict(list)
    for r in results.values():
        by_method[r["method"]].append(r)
    table = Table(title="Table I: reconstruction quality, mean over submaps")
    for col in ("method", "submaps", "Chamfer (m) ↓", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "Gaussians"):
        table.add_column(col, justify="right")
    order = [m for m in TABLE_I_ROWS if m in by_method] + sorted(set(by_method) - set(TABLE_I_ROWS))
    for m in order:
        rows = by_method[m]
        mean = lambda k: np.mean([r[k] for r in rows])  # noqa: E731
        lpips = [r["lpips"] for r in rows if r["lpips"] is not None]
        table.add_row(TABLE_I_ROWS.get(m, m), str(len(rows)), f"{mean('chamfer'):.3f}", f"{mean('psnr'):.2f}",
                      f"{mean('ssim'):.3f}", f"{np.mean(lpips):.3f}" if lpips else "n/a", f"{mean('gaussians'):,.0f}")  # fmt: skip
    return table


def main() -> None:
    cmd = tyro.cli(ReconCommand, description=__doc__)
    results = {}
    for path in track(cmd.checkpoints, description="evaluating checkpoints"):
        config, pipeline, step = load_pipeline(path)
        results[str(path)] = {"method": config.method_name, "step": step, **reconstruction_metrics(pipeline)}
    cmd.out.parent.mkdir(parents=True, exist_ok=True)
    cmd.out.write_text(json.dumps(results, indent=1) + "\n")
    Console().print(table_i(results))


if __name__ == "__main__":
    main()
