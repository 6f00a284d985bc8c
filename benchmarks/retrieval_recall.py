"""Retrieval recall@1 / recall@5 over submaps and time per query, per descriptor and world: each
world's keyframes are indexed (IndexFlatIP, written under --out, never into the world) and its
queries.json retrieved one image at a time, as `reloc-index` + `reloc-retrieve` do.

    python -m benchmarks.retrieval_recall --worlds /tmp/small /tmp/world_s3li --out /tmp/retrieval_bench \
        [--descriptors effnet_gem gist] [--threads 1] [--json docs/results/retrieval_recall.json]

Descriptors whose weights are not on this machine (salad without dino_salad.ckpt) are skipped with
the reason.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from reloc.retrieval.descriptors import DESCRIPTORS, make_descriptor
from reloc.retrieval.index import IndexConfig
from reloc.retrieval.mapindex import index_map
from reloc.retrieval.recall import summarise
from reloc.retrieval.retrieve import retrieve_queries
from reloc.retrieval.weights import MissingWeightsError
from splatmap.mapdata import load_map, load_queries


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=Path, nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True, help="folder for the indexes (OUT/<world>/<descriptor>)")
    parser.add_argument("--descriptors", nargs="+", default=list(DESCRIPTORS), choices=list(DESCRIPTORS))
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    console = Console()
    rows, skipped = [], {}
    for name in args.descriptors:
        try:
            descriptor = make_descriptor(name)
        except MissingWeightsError as err:
            skipped[name] = str(err).splitlines()[0]
            console.print(f"[yellow]skipping {name}: {skipped[name]}")
            continue
        for world in args.worlds:
            index = index_map(world, descriptor, IndexConfig())
            index.save(args.out / world.name / name)
            results = retrieve_queries(index, descriptor, load_queries(world, submaps=load_map(world)))
            summary = summarise(results, index.meta["submaps"])
            rows.append(
                {
                    "world": world.name,
                    "descriptor": name,
                    "dim": descriptor.dim,
                    "image_size": list(descriptor.image_size),
                    "frames": index.meta["frames"],
                    "submaps": index.meta["submaps"],
                    "build_seconds": index.meta["build_seconds"],
                    **{k: v for k, v in summary.items() if k != "recall_note"},
                }
            )
    table = Table(title="Retrieval over submaps (queries with a relevant submap; chance = random ranking)")
    for col in (
        "world",
        "descriptor",
        "frames / submaps",
        "positives",
        "R@1",
        "R@5",
        "chance R@1 / R@5",
        "R@1 reverse / crossing / parallel",
        "top-1 score pos / hard neg",
        "ms / query (median)",
        "index build s",
    ):
        table.add_column(col, justify="right")
    for r in rows:
        by = r["by_revisit"]
        per_kind = " / ".join(
            f"{by[k]['recall@1']:.2f}" if k in by else "-" for k in ("reverse", "crossing", "parallel")
        )
        neg = r["hard_negatives"]["top1_score"]
        table.add_row(
            r["world"],
            r["descriptor"],
            f"{r['frames']} / {r['submaps']}",
            str(r["positive_count"]),
            f"{r['recall@1']:.3f}",
            f"{r['recall@5']:.3f}",
            f"{r['chance_recall@1']:.3f} / {r['chance_recall@5']:.3f}",
            per_kind,
            f"{r['positives_top1_score']['mean']:.3f} / {neg['mean']:.3f}" if neg else "-",
            f"{r['ms_per_query']['median']:.0f}",
            f"{r['build_seconds']:.1f}",
        )
    console.print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        machine = {
            "cpu": platform.processor() or platform.machine(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "date": date.today().isoformat(),
        }
        args.json.write_text(json.dumps({"machine": machine, "skipped": skipped, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
