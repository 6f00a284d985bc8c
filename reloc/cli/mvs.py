"""`reloc-mvs --map DIR --backend {planesweep,mvsanywhere}`: MVS depth, normal and validity priors
for every keyframe of every submap, linked in each transforms.json for the `metric-submap`
dataparser; the filtered depth's holes are filled by local planes (`--no-fill` keeps them). Raw
depths are cached per backend; a rerun skips them unless `--overwrite`.
On synthetic worlds the accuracy against ground truth is printed and saved in `mvs/mvs.json`."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from splatmap.submap import TRANSFORMS, SubmapFormatError
from reloc.cli import config_file
from reloc.eval.depth import DepthErrors
from splatmap.mapdata import load_map
from reloc.mvs.consistency import ConsistencyConfig
from reloc.mvs.fill import FillConfig
from reloc.mvs.pipeline import MVSPipelineConfig, run_submap
from reloc.mvs.planesweep import PlaneSweepBackend, PlaneSweepConfig
from reloc.mvs.views import NotEnoughSourceViews, ViewSelectionConfig


@dataclass
class MVSCommand:
    map: Path
    """A map folder (with map.json) or a single submap folder (with transforms.json)."""
    backend: Literal["planesweep", "mvsanywhere"] = "planesweep"
    """planesweep: ours, no weights, CPU or CUDA. mvsanywhere: the user's MVSAnywhere install and checkpoint."""
    submaps: Optional[list[str]] = None
    """Only these submaps (names in map.json); default all."""
    overwrite: bool = False
    """Recompute raw depths already cached for this backend."""
    consistency: bool = True
    """Apply the multi-view geometric-consistency filter."""
    fill: bool = True
    """Fill holes of the filtered depth by local plane fits (reloc/mvs/fill.py)."""
    views: ViewSelectionConfig = field(default_factory=ViewSelectionConfig)
    filter: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    planes: FillConfig = field(default_factory=FillConfig)
    """Settings of the hole filling."""
    planesweep: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)
    mvsa_checkpoint: Optional[Path] = None
    """MVSAnywhere checkpoint (mvsanywhere_hero.ckpt); default $RELOC_MVSA_CHECKPOINT."""
    mvsa_config: Optional[Path] = None
    """MVSAnywhere model config yaml; default $RELOC_MVSA_CONFIG, then the installed package's hero config."""
    out: Optional[Path] = None
    """Also write the summaries of all submaps to this JSON file."""


def _backend(cmd: MVSCommand):
    if cmd.backend == "planesweep":
        return PlaneSweepBackend(cmd.planesweep)
    from reloc.mvs.mvsanywhere import MVSAnywhereBackend

    return MVSAnywhereBackend(checkpoint=cmd.mvsa_checkpoint, config_file=cmd.mvsa_config)


def _submap_dirs(cmd: MVSCommand) -> list[Path]:
    if (cmd.map / TRANSFORMS).is_file():
        return [cmd.map]
    entries = load_map(cmd.map)
    if cmd.submaps:
        unknown = set(cmd.submaps) - {e.name for e in entries}
        if unknown:
            raise SubmapFormatError(f"{cmd.map / 'map.json'}: no submap named {sorted(unknown)}")
        entries = [e for e in entries if e.name in cmd.submaps]
    return [e.path for e in entries]


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def main() -> None:
    cmd = config_file.cli(MVSCommand, __doc__)
    console = Console(width=max(Console().width, 120))
    try:
        dirs = _submap_dirs(cmd)
        backend = _backend(cmd)
        config = MVSPipelineConfig(cmd.views, cmd.filter if cmd.consistency else None, cmd.planes if cmd.fill else None,
                                   cmd.overwrite)  # fmt: skip
        frames = sum(len(json.loads((d / TRANSFORMS).read_text()).get("frames", [])) for d in dirs)
        summaries = []
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TimeRemainingColumn())  # fmt: skip
        with Progress(*columns, console=console) as progress:
            task = progress.add_task(f"{backend.name} depth", total=frames)
            for d in dirs:
                progress.update(task, description=f"{backend.name} depth: {d.name}")
                summaries.append(run_submap(d, backend, config, on_frame=lambda _: progress.advance(task)))
    except (SubmapFormatError, NotEnoughSourceViews, ValueError, RuntimeError) as err:
        console.print(f"[red]reloc-mvs: {err}")
        sys.exit(1)

    table = Table(title=f"reloc-mvs ({backend.name}) on {cmd.map}")
    for col in ("submap", "keyframes", "computed", "s / frame", "valid", "AbsRel", "RMSE m", "δ<1.25", "complete", "normal °"):
        table.add_column(col, justify="right")
    total = {"filtered": DepthErrors(), "unfiltered": DepthErrors()}
    for s in summaries:
        a = s.get("accuracy", {})
        table.add_row(s["submap"], str(s["keyframes"]), str(s["computed"]), _fmt(s["seconds_per_frame"], ".2f"),
                      f"{s['valid']:.1%}", _fmt(a.get("abs_rel"), ".4f"), _fmt(a.get("rmse_m"), ".3f"),
                      _fmt(a.get("delta1"), ".3f"), _fmt(a.get("completeness"), ".1%"),
                      _fmt(a.get("normal_mean_angle_deg"), ".1f"))  # fmt: skip
        for key in total:
            if "accuracy_sums" in s:
                total[key] = total[key] + DepthErrors(**s["accuracy_sums"][key])
    console.print(table)
    report = {"backend": backend.name, "map": str(cmd.map), "submaps": summaries}
    if total["filtered"].gt_pixels:
        report["accuracy"] = total["filtered"].summary()
        report["accuracy_unfiltered"] = total["unfiltered"].summary()
        a = report["accuracy"]
        console.print(f"all submaps: AbsRel {a['abs_rel']:.4f}, RMSE {a['rmse_m']:.3f} m, δ<1.25 {a['delta1']:.3f}, "
                      f"completeness {a['completeness']:.1%}")  # fmt: skip
    if cmd.out:
        cmd.out.write_text(json.dumps(report, indent=1) + "\n")
        console.print(f"summary written to {cmd.out}")


if __name__ == "__main__":
    main()
