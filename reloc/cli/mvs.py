"""`reloc-mvs --map DIR --backend {planesweep,mvsanywhere}`: MVS depth, normal and validity priors
for every keyframe of every submap, linked in each transforms.json for the `metric-submap`
dataparser; the filtered depth's holes are filled by local planes (`--no-fill` keeps them). Raw
depths are cached per backend; a rerun skips them unless `--overwrite`.
On synthetic worlds the accuracy against ground truth is printed and saved in `mvs/mvs.json`."""

from __future__ import annotations

import json
import sys

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from reloc.cli import config_file
from reloc.mvs.views import NotEnoughSourceViews
from reloc.pipeline import MVSStage, mvs, mvs_submaps
from splatmap.submap import TRANSFORMS, SubmapFormatError


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def run_with_progress(cfg: MVSStage, console: Console) -> dict:
    """`mvs(cfg)` with a progress bar over the keyframes."""
    frames = sum(len(json.loads((d / TRANSFORMS).read_text()).get("frames", [])) for d in mvs_submaps(cfg))
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console) as progress:
        task = progress.add_task(f"{cfg.backend} depth", total=frames)
        return mvs(
            cfg, on_frame=lambda d, _: progress.update(task, advance=1, description=f"{cfg.backend} depth: {d.name}")
        )


def show(report: dict, console: Console) -> None:
    """Per submap: timing, validity and (synthetic worlds) accuracy; then all submaps'."""
    table = Table(title=f"reloc-mvs ({report['backend']}) on {report['map']}")
    for col in (
        "submap",
        "keyframes",
        "computed",
        "s / frame",
        "valid",
        "AbsRel",
        "RMSE m",
        "δ<1.25",
        "complete",
        "normal °",
    ):
        table.add_column(col, justify="right")
    for s in report["submaps"]:
        a = s.get("accuracy", {})
        table.add_row(
            s["submap"],
            str(s["keyframes"]),
            str(s["computed"]),
            _fmt(s["seconds_per_frame"], ".2f"),
            f"{s['valid']:.1%}",
            _fmt(a.get("abs_rel"), ".4f"),
            _fmt(a.get("rmse_m"), ".3f"),
            _fmt(a.get("delta1"), ".3f"),
            _fmt(a.get("completeness"), ".1%"),
            _fmt(a.get("normal_mean_angle_deg"), ".1f"),
        )
    console.print(table)
    if "accuracy" in report:
        a = report["accuracy"]
        console.print(
            f"all submaps: AbsRel {a['abs_rel']:.4f}, RMSE {a['rmse_m']:.3f} m, δ<1.25 {a['delta1']:.3f}, "
            f"completeness {a['completeness']:.1%}"
        )


def main() -> None:
    cfg = config_file.cli(MVSStage, __doc__)
    console = Console(width=max(Console().width, 120))
    try:
        report = run_with_progress(cfg, console)
    except (SubmapFormatError, NotEnoughSourceViews, ValueError, RuntimeError) as err:
        console.print(f"[red]reloc-mvs: {err}")
        sys.exit(1)
    show(report, console)
    if cfg.out:
        console.print(f"summary written to {cfg.out}")


if __name__ == "__main__":
    main()
