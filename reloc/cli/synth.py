"""`reloc-synth PRESET --out DIR [options]`: write a synthetic planetary-analog benchmark world.

Presets: tiny (CI, seconds), small (the README demo), s3li (S3LI-like, 688x512, ~1.5 km).
Every field of the world can be overridden, e.g. `--dem jacksboro --sun.elevation-deg 10
--image.width 320 --image.height 240 --path.length 120 --submap-length 30 --seed 3`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro
from rich.console import Console
from rich.table import Table

from reloc.world.config import PRESETS, WorldConfig
from reloc.world.generate import generate_world


@dataclass
class SynthCommand:
    out: Path
    """Folder to write the world to (created; must not hold files yet)."""
    world: Annotated[WorldConfig, tyro.conf.arg(name="")]
    preset: tyro.conf.Suppress[str] = "custom"


def main() -> None:
    commands = {
        name: (desc, SynthCommand(out=tyro.MISSING, world=cfg, preset=name)) for name, (desc, cfg) in PRESETS.items()
    }
    cmd = tyro.extras.overridable_config_cli(commands, description=__doc__)
    manifest = generate_world(cmd.world, cmd.out, preset=cmd.preset)
    counts = manifest["counts"]
    table = Table(title=f"{cmd.preset} world written to {cmd.out}")
    table.add_column("what")
    table.add_column("value", justify="right")
    table.add_row("submaps", str(counts["submaps"]))
    table.add_row("keyframes", str(counts["keyframes"]))
    table.add_row("mapping pass", f"{counts['mapping_length_m']:.0f} m")
    for kind, n in counts["queries_by_revisit"].items():
        table.add_row(f"queries: {kind}", f"{n} ({counts['queries_without_relevant_submap'][kind]} hard negatives)")
    table.add_row("terrain triangles", f"{manifest['terrain']['triangles']:,}")
    table.add_row("time", f"{manifest['timings_s']['total']:.1f} s")
    Console().print(table)


if __name__ == "__main__":
    main()
