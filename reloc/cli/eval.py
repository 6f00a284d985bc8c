"""`reloc-eval --map DIR --retrieval FILE --runs DIR... --out OUT`: relocalize every query of the
map against its retrieved candidate submaps with each method (6DGS improved / paper, PnP, and
6DGS improved and PnP refined by rendering at their estimate), for every trained variant found
under --runs, and write OUT/summary.json, per_query.csv, report.md, pose_errors_per_rank.png,
qualitative panels (OUT/panels/) and, with --recon (reloc-recon's JSON), Table I and PSNR vs
Chamfer. Per-query results stream to OUT/results.jsonl; a rerun resumes."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.table import Table

from splatmap.submap import SubmapFormatError
from reloc.cli import config_file
from reloc.eval.localize import EvalConfig, TrainedSubmaps, evaluate
from reloc.eval.panels import render_panels
from reloc.eval.report import write_outputs
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError


@dataclass
class EvalCommand:
    map: Path
    """The map folder (map.json; query image paths are relative to it)."""
    retrieval: Path
    """Candidates per query: the file `reloc-retrieve` wrote."""
    runs: list[Path]
    """Folders holding the trained runs (…/<submap>/<variant>/<timestamp>/config.yml)."""
    out: Path
    queries: Path | None = None
    """queries.json (default: MAP/queries.json)."""
    variants: list[str] | None = None
    """Only these variants (default: every variant found)."""
    recon: Path | None = None
    """reloc-recon's JSON for these runs: adds Table I and PSNR vs Chamfer to the report."""
    panels: int = 4
    """Queries per (variant, method) in the qualitative panels (0: none)."""
    eval: EvalConfig = field(default_factory=EvalConfig)


def main() -> None:
    cmd = config_file.cli(EvalCommand, __doc__)
    console = Console()
    try:
        recon = None
        if cmd.recon is not None:
            if not cmd.recon.is_file():
                raise FileNotFoundError(f"{cmd.recon}: no such reloc-recon file")
            recon = json.loads(cmd.recon.read_text())
        submaps = TrainedSubmaps(cmd.map, cmd.runs, cmd.eval)  # loaded once, for the poses and the panels
        records = evaluate(cmd.map, cmd.retrieval, cmd.runs, cmd.out, cmd.eval, cmd.queries, cmd.variants, submaps)
        panels = render_panels(records, cmd.map, submaps, cmd.out, cmd.queries, cmd.panels) if cmd.panels > 0 else None
        summary = write_outputs(records, cmd.out, cmd.eval.top_k, recon, panels)
    except (SubmapFormatError, MissingWeightsError, WeightsFormatError, ValueError, FileNotFoundError) as err:
        console.print(f"[red]reloc-eval: {err}")
        sys.exit(1)
    keys = list(summary["thresholds"])
    table = Table(title=f"{summary['queries']} queries, top-{summary['top_k']} candidates (recall: confidence pick / best of top-K)")
    for col in ["variant", "method", *(f"R@{k}" for k in keys), "median t m", "median R °"]:
        table.add_column(col, justify="right")
    for variant, methods in summary["recall"].items():
        for method, rec in methods.items():
            best, med = summary["recall_best_of_top_k"][variant][method], summary["median_errors"][variant][method]
            table.add_row(variant, method, *(f"{rec[k]:.3f} / {best[k]:.3f}" for k in keys),
                          "–" if med["t_m"] is None else f"{med['t_m']:.2f}", "–" if med["r_deg"] is None else f"{med['r_deg']:.1f}")
    console.print(table)
    console.print(f"report → {cmd.out / 'report.md'}")


if __name__ == "__main__":
    main()
