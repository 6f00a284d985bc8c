"""`reloc-validate MAP_DIR`: check a map folder (map.json, every submap through the `metric-submap`
dataparser, queries.json) and print what it holds. Exits 1 with the first problem found."""

from __future__ import annotations

import sys

import tyro
from rich.console import Console
from rich.table import Table

from reloc.pipeline import ValidateStage, validate
from splatmap.submap import SubmapFormatError


def show(result: dict, cfg: ValidateStage, console: Console) -> None:
    """Per submap: keyframes, image size, LiDAR, extent, priors; then the queries."""
    table = Table(title=f"{cfg.map}: {len(result['submaps'])} submaps")
    for col in ("submap", "train / eval keyframes", "image", "LiDAR points", "coloured", "extent (m)", "priors"):
        table.add_column(col, justify="right")
    for s in result["submaps"]:
        table.add_row(
            s["submap"],
            f"{s['train']} / {s['eval']}",
            f"{s['width']}x{s['height']}",
            f"{s['lidar_points']:,}",
            "yes" if s["coloured"] else "no",
            " x ".join(f"{e:.0f}" for e in s["extent_m"]),
            ", ".join(s["priors"]) or "-",
        )
    console.print(table)
    q = result["queries"]
    if q is not None:
        summary = ", ".join(f"{k or 'unlabelled'}: {n}" for k, n in q["by_revisit"].items())
        console.print(
            f"{q['count']} queries ({summary}); {q['hard_negatives']} with no relevant submap (hard negatives)"
        )


def main() -> None:
    cfg = tyro.cli(ValidateStage, description=__doc__)
    console = Console()
    try:
        show(validate(cfg), cfg, console)
    except SubmapFormatError as err:
        console.print(f"[red]invalid map: {err}")
        sys.exit(1)


if __name__ == "__main__":
    main()
