"""`reloc-train --map MAP --methods M... --out RUNS`: train every submap of a map with each method
(`ns-train`), then each run's 6DGS module (`reloc-6dgs`), and write RUNS/index.json, which
`reloc-eval --runs RUNS` and `reloc-demo` read.

Resumable: finished runs are skipped, an interrupted one resumes from its latest checkpoint (and ends
as an uninterrupted one would), a failed one is retried (--retries) and then reported with its log's
tail while the others go on; Ctrl-C stops the runs under way and loses no finished one.

--scheduler local (default) runs --jobs runs at once on a CPU, or --jobs-per-gpu runs on each GPU;
--scheduler ray gives each run a Ray task on the cluster at --ray-address (or on a local one):
`pip install '.[ray]'`, and RUNS on storage every node sees. --profile, --steps and --schedule.*
choose the training schedule (reloc/presets.py). Per-run logs: RUNS/logs/.
"""

from __future__ import annotations

import sys
import time

from rich.console import Console
from rich.live import Live
from rich.table import Table

from reloc.cli import config_file
from reloc.train.map import TrainMapStage, train_map
from reloc.train.schedulers import Board
from splatmap.submap import SubmapFormatError


def live_table(board: Board) -> Table:
    """run, node/GPU, stage, step, ms/iter, Gaussians, ETA: one row per run."""
    table = Table(title="reloc-train")
    for col in ("run", "status", "node / device", "stage", "step", "ms/iter", "Gaussians", "ETA"):
        table.add_column(col, justify="left" if col in ("run", "status", "node / device") else "right", no_wrap=True)
    with board.lock:
        rows = {key: dict(row) for key, row in board.live.items()}
    for key, row in rows.items():
        step, steps, ms = row.get("step"), row.get("steps"), row.get("ms_per_iter")
        eta = "" if None in (step, steps, ms) or row["status"] != "running" else f"{(steps - step) * ms / 1000:.0f} s"
        table.add_row(
            key,
            row["status"],
            row.get("node", ""),
            row.get("stage") or "",
            "" if step is None else f"{step}/{steps}",
            "" if ms is None else f"{ms:.1f}",
            "" if row.get("gaussians") is None else f"{row['gaussians']:,}",
            eta,
        )
    return table


def summary_table(index: dict) -> Table:
    """The index's runs: status, Gaussians, timings, attempts, and the first line of any error."""
    table = Table(title=f"reloc-train: {len(index['runs'])} runs ({index['scheduler']}, {index['device']})")
    for col in ("run", "status", "steps", "Gaussians", "train s", "6DGS s", "ms/iter", "attempts", "error"):
        left = col in ("run", "status", "error")
        table.add_column(col, justify="left" if left else "right", no_wrap=col != "error", overflow="ellipsis")
    for key, r in index["runs"].items():
        t = r["timings"]
        table.add_row(
            key,
            r["status"],
            str(r["steps"]),
            "" if r["gaussians"] is None else f"{r['gaussians']:,}",
            f"{t['train_s']:.1f}" if "train_s" in t else "",
            f"{t['sixdgs_s']:.1f}" if "sixdgs_s" in t else "",
            "" if t.get("ms_per_iter") is None else f"{t['ms_per_iter']:.1f}",
            str(r["attempts"]),
            (r["error"] or "").splitlines()[0] if r["error"] else "",
        )
    return table


def main() -> None:
    cfg = config_file.cli(TrainMapStage, __doc__)
    console = Console()
    start = time.perf_counter()
    try:
        with Live(console=console, refresh_per_second=4, transient=False) as live:
            index = train_map(cfg, watch=lambda board: live.update(live_table(board)))
    except KeyboardInterrupt:
        console.print(f"[yellow]reloc-train: stopped; finished runs are kept, the rest resume next time ({cfg.out})")
        sys.exit(130)
    except (SubmapFormatError, ValueError, FileNotFoundError, RuntimeError) as err:
        console.print(f"[red]reloc-train: {err}")
        sys.exit(1)
    console.print(summary_table(index))
    failed = [k for k, r in index["runs"].items() if r["status"] != "done"]
    for key in failed:
        r = index["runs"][key]
        console.print(f"[red]{key}: {r['status']}[/red] (log: {cfg.out / r['log']})\n{r['error']}", highlight=False)
    console.print(f"{time.perf_counter() - start:.0f} s; index → {cfg.out / 'index.json'}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
