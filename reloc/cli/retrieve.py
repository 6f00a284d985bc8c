"""`reloc-retrieve --map DIR --queries queries.json --out FILE`: for each query image, the ranked
candidate submaps (best-frame similarity) from a `reloc-index` index, and recall@1 / recall@5 over
the queries that have a relevant submap; hard negatives (none relevant) are reported apart."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.table import Table

from splatmap.submap import SubmapFormatError
from reloc.cli import config_file
from splatmap.mapdata import load_map, load_queries
from reloc.retrieval.descriptors import DEFAULT_DESCRIPTOR, DescriptorName, make_descriptor
from reloc.retrieval.index import FrameIndex, IndexFormatError
from reloc.retrieval.mapindex import default_index_dir
from reloc.retrieval.recall import summarise
from reloc.retrieval.retrieve import retrieve_queries
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError


@dataclass
class RetrieveCommand:
    map: Path
    """The map folder (holding map.json); query image paths are relative to it."""
    queries: Path
    """queries.json (docs/data_format.md)."""
    out: Path
    """JSON file to write: the summary at the top level, per-query candidates under "queries"."""
    index: Path | None = None
    """Index folder (default: MAP/retrieval/<descriptor>)."""
    descriptor: DescriptorName = DEFAULT_DESCRIPTOR
    """Which index under MAP/retrieval/ to use when --index is not given."""
    weights: Path | None = None
    """Weights file for the index's descriptor (salad only)."""
    top_frames: int = 20
    """Frames retrieved per query (the search widens if they cover fewer than --top-submaps submaps)."""
    top_submaps: int = 5
    """Candidate submaps kept per query."""
    device: str = "cpu"
    """Torch device for the learned descriptors."""


def summary_table(summary: dict, title: str) -> Table:
    table = Table(title=title)
    table.add_column("")
    table.add_column("value", justify="right")
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    score = lambda s: "n/a" if s is None else f"{s['mean']:.3f}"  # noqa: E731
    negatives = summary["hard_negatives"]
    rows = [
        ("queries (with a relevant submap)", f"{summary['query_count']} ({summary['positive_count']})"),
        ("recall@1 (chance)", f"{fmt(summary['recall@1'])} ({fmt(summary['chance_recall@1'])})"),
        ("recall@5 (chance)", f"{fmt(summary['recall@5'])} ({fmt(summary['chance_recall@5'])})"),
        ("hard negatives", str(negatives["count"])),
        ("mean top-1 score: positives / hard negatives",
         f"{score(summary['positives_top1_score'])} / {score(negatives['top1_score'])}"),
        ("ms per query (median)", f"{summary['ms_per_query']['median']:.1f}" if summary["ms_per_query"] else "n/a"),
    ]  # fmt: skip
    for row in rows:
        table.add_row(*row)
    return table


def main() -> None:
    cmd = config_file.cli(RetrieveCommand, __doc__)
    console = Console()
    folder = cmd.index or default_index_dir(cmd.map, cmd.descriptor)
    try:
        if cmd.top_frames < 1 or cmd.top_submaps < 1:
            raise ValueError("--top-frames and --top-submaps must be at least 1")
        index = FrameIndex.load(folder)
        queries = load_queries(cmd.map, cmd.queries, submaps=load_map(cmd.map))
        descriptor = make_descriptor(index.meta["descriptor"], cmd.weights, cmd.device)
        results = retrieve_queries(index, descriptor, queries, cmd.top_frames, cmd.top_submaps)
    except (SubmapFormatError, IndexFormatError, MissingWeightsError, WeightsFormatError, ValueError) as err:
        console.print(f"[red]reloc-retrieve: {err}")
        sys.exit(1)
    summary = summarise(results, index.meta["submaps"])
    out = {**summary, "descriptor": index.meta["descriptor"], "index": str(folder), "map": str(cmd.map),
           "top_frames": cmd.top_frames, "top_submaps": cmd.top_submaps, "queries": results}  # fmt: skip
    cmd.out.parent.mkdir(parents=True, exist_ok=True)
    cmd.out.write_text(json.dumps(out, indent=1) + "\n")
    console.print(summary_table(summary, f"{index.meta['descriptor']} retrieval on {cmd.map} → {cmd.out}"))


if __name__ == "__main__":
    main()
