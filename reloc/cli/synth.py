"""`reloc-synth PRESET --out DIR [options]`: write a synthetic planetary-analog benchmark world.

Presets: tiny (CI, seconds), small (the README demo), demo (small at 320x240: `reloc-demo --preset
demo`), s3li (S3LI-like, 688x512, ~1.5 km).
Every field of the world can be overridden, e.g. `--dem jacksboro --sun.elevation-deg 10
--image.width 320 --image.height 240 --path.length 120 --submap-length 30 --seed 3`.
"""

from __future__ import annotations

import tyro
from rich.console import Console
from rich.table import Table

from reloc.pipeline import SynthStage, synth
from reloc.world.config import PRESETS


def show(manifest: dict, cfg: SynthStage, console: Console) -> None:
    """The world's counts."""
    counts = manifest["counts"]
    table = Table(title=f"{cfg.preset} world written to {cfg.out}")
    table.add_column("what")
    table.add_column("value", justify="right")
    table.add_row("submaps", str(counts["submaps"]))
    table.add_row("keyframes", str(counts["keyframes"]))
    table.add_row("mapping pass", f"{counts['mapping_length_m']:.0f} m")
    for kind, n in counts["queries_by_revisit"].items():
        table.add_row(f"queries: {kind}", f"{n} ({counts['queries_without_relevant_submap'][kind]} hard negatives)")
    table.add_row("terrain triangles", f"{manifest['terrain']['triangles']:,}")
    table.add_row("time", f"{manifest['timings_s']['total']:.1f} s")
    console.print(table)


def main() -> None:
    commands = {
        name: (desc, SynthStage(out=tyro.MISSING, world=cfg, preset=name)) for name, (desc, cfg) in PRESETS.items()
    }
    cfg = tyro.extras.overridable_config_cli(commands, description=__doc__)
    show(synth(cfg), cfg, Console())


if __name__ == "__main__":
    main()
