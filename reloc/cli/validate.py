"""`reloc-validate MAP_DIR`: check a map folder (map.json, every submap through the `metric-submap`
dataparser, queries.json) and print what it holds. Exits 1 with the first problem found."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import tyro
from rich.console import Console
from rich.table import Table

from regsplatfacto.data.dataparser import MetricSubmapDataParserConfig
from splatmap.submap import SubmapFormatError
from splatmap.mapdata import load_map, load_queries


@dataclass
class ValidateCommand:
    map: tyro.conf.Positional[Path]
    """The map folder (holding map.json)."""


def main() -> None:
    cmd = tyro.cli(ValidateCommand, description=__doc__)
    console = Console()
    try:
        submaps = load_map(cmd.map)
        table = Table(title=f"{cmd.map}: {len(submaps)} submaps")
        for col in ("submap", "train / eval keyframes", "image", "LiDAR points", "coloured", "extent (m)", "priors"):
            table.add_column(col, justify="right")
        for s in submaps:
            parser = MetricSubmapDataParserConfig(data=s.path).setup()
            train, val = parser.get_dataparser_outputs("train"), parser.get_dataparser_outputs("val")
            cams = train.cameras
            rgb = train.metadata["points3D_rgb"]
            extent = (train.scene_box.aabb[1] - train.scene_box.aabb[0]).tolist()
            priors = [k for k in ("depth", "normal", "gt_depth") if train.metadata[f"{k}_filenames"] is not None]
            table.add_row(s.name, f"{len(cams)} / {len(val.cameras)}", f"{int(cams.width[0])}x{int(cams.height[0])}",
                          f"{len(train.metadata['points3D_xyz']):,}", "yes" if len(rgb) else "no",
                          " x ".join(f"{e:.0f}" for e in extent), ", ".join(priors) or "-")  # fmt: skip
        console.print(table)
        if (cmd.map / "queries.json").is_file():
            queries = load_queries(cmd.map, submaps=submaps)
            kinds = sorted({q.revisit for q in queries})
            summary = ", ".join(f"{k or 'unlabelled'}: {sum(q.revisit == k for q in queries)}" for k in kinds)
            negatives = sum(not q.relevant_submaps for q in queries)
            console.print(f"{len(queries)} queries ({summary}); {negatives} with no relevant submap (hard negatives)")
    except SubmapFormatError as err:
        console.print(f"[red]invalid map: {err}")
        sys.exit(1)


if __name__ == "__main__":
    main()
