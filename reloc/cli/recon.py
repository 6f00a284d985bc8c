"""`reloc-recon --checkpoints RUN/config.yml ... --out recon.json`: reconstruction metrics of trained
submaps (paper Table I) — Chamfer to the LiDAR cloud (m), and PSNR / SSIM / LPIPS on held-out
keyframes — as JSON keyed by config path, plus the table averaged per method."""

from __future__ import annotations

from rich.console import Console
from rich.progress import track
from rich.table import Table

from reloc.cli import config_file
from reloc.eval.table_i import table_i_rows
from reloc.pipeline import ReconStage, recon


def table_i(results: dict) -> Table:
    """Per method, the mean over its submaps (the paper's Table I layout)."""
    table = Table(title="Table I: reconstruction quality, mean over submaps")
    for col in ("method", "submaps", "Chamfer (m) ↓", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "Gaussians"):
        table.add_column(col, justify="right")
    for r in table_i_rows(results):
        table.add_row(
            r["label"],
            str(r["submaps"]),
            f"{r['chamfer']:.3f}",
            f"{r['psnr']:.2f}",
            f"{r['ssim']:.3f}",
            "n/a" if r["lpips"] is None else f"{r['lpips']:.3f}",
            f"{r['gaussians']:,.0f}",
        )
    return table


def main() -> None:
    cfg = config_file.cli(ReconStage, __doc__)
    results = recon(cfg, progress=lambda runs: track(runs, description="evaluating checkpoints"))
    Console().print(table_i(results))


if __name__ == "__main__":
    main()
