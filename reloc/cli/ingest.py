"""`reloc-import {s3li,rosbag,folder} ... --out MAP`: a rover recording (a DLR S3LI sequence, any
ROS 1 / ROS 2 bag, or a folder of images, scans and poses) into a map of metric submaps
(docs/data_format.md): keyframes by co-visibility (or distance), submaps cut every
--submaps.length-m metres driven, each with its LiDAR aggregated in its own frame, and with
--queries-from, query images with ground-truth poses and relevant submaps. The map is validated
through the metric-submap dataparser at the end.

    reloc-import s3li --bag Bagfiles/s3li_crater.bag --gt GT/s3li_crater/global_lle.pos \\
        --trajectory traj.txt --calib cfg/cam0_pinhole.yaml --queries-from 900: --out maps/crater
    reloc-import rosbag --bag run.bag --image-topic /cam/image_raw --lidar-topic /points \\
        --pose-source topic:/odom --out maps/run
    reloc-import folder --data recording/ --out maps/rec

Resumable: rerun the same command after an interruption; finished submaps are kept and the result
is the same as an uninterrupted import's. A summary lists keyframes, submaps, LiDAR points, the
GNSS alignment's residuals and every message left out, by reason.
"""

from __future__ import annotations

import sys

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from reloc.cli import config_file
from reloc.ingest.errors import IngestError
from reloc.ingest.importer import import_map
from reloc.ingest.sources import SOURCES


def summary_table(summary: dict, out) -> Table:
    """Submaps, keyframes, LiDAR, queries, the GNSS alignment, and what was left out."""
    table = Table(title=escape(f"reloc-import {summary['source']}: {summary['recording']} → {out}"))
    table.add_column("what")
    table.add_column("value", justify="right")
    resumed = summary["resumed_submaps"]
    table.add_row("submaps", f"{summary['submaps']}" + (f" ({resumed} kept from before)" if resumed else ""))
    table.add_row("keyframes", f"{summary['keyframes']:,}")
    table.add_row("LiDAR points (scans)", f"{summary['lidar_points']:,} ({summary['lidar_scans']:,})")
    if summary["queries"] is not None:
        table.add_row(
            "queries (with a relevant submap)", f"{summary['queries']} ({summary['queries_with_relevant_submaps']})"
        )
    a = summary["alignment"]
    if a is not None:
        table.add_row(
            "GNSS alignment residual",
            f"rms {a['rms_m']:.3g} m, median {a['median_m']:.3g} m, max {a['max_m']:.3g} m ({a['fixes']} fixes)",
        )
    for stream, reasons in summary["dropped"].items():
        for reason, n in reasons.items():
            table.add_row(escape(f"dropped: {stream}: {reason}"), f"{n:,}")
    table.add_row("time", f"{summary['seconds']:.1f} s")
    return table


def main() -> None:
    cfg = config_file.subcommand_cli(SOURCES, __doc__)
    console = Console()
    try:
        summary = import_map(cfg, console)
    except KeyboardInterrupt:
        console.print(
            f"reloc-import: interrupted; finished submaps are kept in {cfg.out}: rerun to resume",
            style="yellow",
            markup=False,
        )
        sys.exit(130)
    except IngestError as err:
        console.print(f"reloc-import: {err}", style="red", markup=False, highlight=False)
        sys.exit(1)
    if summary["already_imported"]:
        console.print(f"{cfg.out} holds this import already; nothing to do", markup=False)
    console.print(summary_table(summary, cfg.out))
    for note in summary["notes"]:
        console.print(f"note: {note}", style="yellow", markup=False, highlight=False)


if __name__ == "__main__":
    main()
