"""`reloc-eval --map DIR --retrieval FILE --runs DIR... --out OUT`: relocalize every query of the
map against its retrieved candidate submaps with each method (6DGS improved / paper, PnP against
the keyframes, PnP against views rendered at revisit poses (`novel-pnp`), and their refinement by
rendering at the estimate), for every trained variant found under --runs, and write
OUT/summary.json, per_query.csv, report.md, pose_errors_per_rank.png (by revisit type),
qualitative panels (OUT/panels/) and, with --recon (reloc-recon's JSON), Table I and PSNR vs
Chamfer. Per-query results stream to OUT/results.jsonl; a rerun resumes.

The ladder that says where a query is lost: `--eval.retrieval oracle` (no --retrieval) tries each
query against its relevant submaps only (retrieval taken out); `--eval.map ideal` (generated
worlds; no --runs) draws what the methods match against with the world's own renderer instead of
Gaussians (the pose method's ceiling); and each variant's map is rendered at every query's true
pose and compared with the query (PSNR, SSIM, LPIPS, coverage, depth against the query's true
depth where it has one, per revisit type: the map's quality where the revisits look, with no pose
method involved; `--no-view-quality` skips it)."""

from __future__ import annotations

import sys

from rich.console import Console
from rich.table import Table

from reloc.cli import config_file
from reloc.pipeline import EvalStage, evaluate
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError
from splatmap.submap import SubmapFormatError


def recall_table(summary: dict) -> Table:
    """Per (variant, method): recall by the confidence pick / the best of the top-K, median errors."""
    keys = list(summary["thresholds"])
    table = Table(
        title=f"{summary['queries']} queries, top-{summary['top_k']} candidates "
        "(recall: confidence pick / best of top-K)"
    )
    for col in ["variant", "method", *(f"R@{k}" for k in keys), "median t m", "median R °"]:
        table.add_column(col, justify="right")
    for variant, methods in summary["recall"].items():
        for method, rec in methods.items():
            best, med = summary["recall_best_of_top_k"][variant][method], summary["median_errors"][variant][method]
            table.add_row(
                variant,
                method,
                *(f"{rec[k]:.3f} / {best[k]:.3f}" for k in keys),
                "–" if med["t_m"] is None else f"{med['t_m']:.2f}",
                "–" if med["r_deg"] is None else f"{med['r_deg']:.1f}",
            )
    return table


def show(summary: dict, cfg: EvalStage, console: Console) -> None:
    console.print(recall_table(summary))
    console.print(f"report → {cfg.out / 'report.md'}")


def main() -> None:
    cfg = config_file.cli(EvalStage, __doc__)
    console = Console()
    try:
        summary = evaluate(cfg)
    except (SubmapFormatError, MissingWeightsError, WeightsFormatError, ValueError, FileNotFoundError) as err:
        console.print(f"[red]reloc-eval: {err}")
        sys.exit(1)
    show(summary, cfg, console)


if __name__ == "__main__":
    main()
