"""`reloc-retrieve --map DIR --queries queries.json --out FILE`: for each query image, the ranked
candidate submaps (best-frame similarity) from a `reloc-index` index, and recall@1 / recall@5 over
the queries that have a relevant submap; hard negatives (none relevant) are reported apart."""

from __future__ import annotations

import sys

from rich.console import Console
from rich.table import Table

from reloc.cli import config_file
from reloc.pipeline import RetrieveStage, retrieve
from reloc.retrieval.index import IndexFormatError
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError
from splatmap.submap import SubmapFormatError


def summary_table(summary: dict, title: str) -> Table:
    table = Table(title=title)
    table.add_column("")
    table.add_column("value", justify="right")
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"
    score = lambda s: "n/a" if s is None else f"{s['mean']:.3f}"
    negatives = summary["hard_negatives"]
    rows = [
        ("queries (with a relevant submap)", f"{summary['query_count']} ({summary['positive_count']})"),
        ("recall@1 (chance)", f"{fmt(summary['recall@1'])} ({fmt(summary['chance_recall@1'])})"),
        ("recall@5 (chance)", f"{fmt(summary['recall@5'])} ({fmt(summary['chance_recall@5'])})"),
        ("hard negatives", str(negatives["count"])),
        (
            "mean top-1 score: positives / hard negatives",
            f"{score(summary['positives_top1_score'])} / {score(negatives['top1_score'])}",
        ),
        ("ROC-AUC, positives against hard negatives by that score", fmt(summary.get("hard_negative_auc"))),
        ("ms per query (median)", f"{summary['ms_per_query']['median']:.1f}" if summary["ms_per_query"] else "n/a"),
    ]
    for row in rows:
        table.add_row(*row)
    return table


def show(out: dict, cfg: RetrieveStage, console: Console) -> None:
    console.print(summary_table(out, f"{out['descriptor']} retrieval on {cfg.map} → {cfg.out}"))


def main() -> None:
    cfg = config_file.cli(RetrieveStage, __doc__)
    console = Console()
    try:
        out = retrieve(cfg)
    except (SubmapFormatError, IndexFormatError, MissingWeightsError, WeightsFormatError, ValueError) as err:
        console.print(f"[red]reloc-retrieve: {err}")
        sys.exit(1)
    show(out, cfg, console)


if __name__ == "__main__":
    main()
