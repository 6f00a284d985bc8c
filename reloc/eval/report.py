"""`reloc-eval`'s outputs from its records: `summary.json`, `per_query.csv`, `report.md`, the
per-rank pose-error plot and, given `reloc-recon`'s JSON, Table I (`table_i.png`) and PSNR against
Chamfer (`psnr_vs_chamfer.png`).

summary.json:
    {"queries": N (with a relevant submap), "hard_negatives": queries with none (not in recall),
     "thresholds": {"10m_15deg": [10, 15], ...}, "top_k": K,
     "recall": {VARIANT: {METHOD: {"10m_15deg": r, ...}}},          the method's own pick by confidence
     "recall_best_of_top_k": {VARIANT: {METHOD: {...}}},            any of the top-K candidates
     "per_rank": {VARIANT: {METHOD: {"1": {...}, "2": ...}}},       the candidate of that rank alone
     "failures": {VARIANT: {METHOD: fraction of query-candidates without an estimate}},
     "median_errors": {VARIANT: {METHOD: {"t_m": ..., "r_deg": ...}}},  of the confidence pick (recalled or not)
     "by_revisit": {VARIANT: {METHOD: {REVISIT: {"queries": n, "10m_15deg": r, ..., "t_m", "r_deg"}}}},
                                                                    recall and median errors of the confidence
                                                                    pick per revisit type (repeat, reverse,
                                                                    crossing; "unlabelled" for queries without)
     "hard_negatives_accepted": {VARIANT: {METHOD: {"any": share, "verified": share}}},
                                                                    of the queries without a relevant submap, the
                                                                    share given a pose (any) and given one the
                                                                    map verified (confidence above 1, the
                                                                    `PoseResult` convention); None without any
     "ms_per_candidate": {VARIANT: {METHOD: median}},
     "view_quality": {VARIANT: {REVISIT: {"queries", "unrendered", "psnr", "ssim", "lpips", "coverage",
                                          "depth_rel_err", "depth_ok"}}},
                                                                    the map rendered at the queries' true poses
                                                                    (`reloc.eval.view_quality`), when computed
     "table_i": [{"method", "label", "submaps", "chamfer", "psnr", "ssim", "lpips", "gaussians"}, ...]
                                                                    only given reloc-recon's JSON
     "panels": {VARIANT: {METHOD: [png file names]}}}               only when panels were rendered
Recall is a fraction in [0, 1].
"""

from __future__ import annotations

import csv
import json
import statistics
from collections import defaultdict
from pathlib import Path

import numpy as np

from reloc.eval.pose_recall import DEFAULT_THRESHOLDS, pick, recall, recall_best_of, select, threshold_key
from reloc.eval.table_i import plot_psnr_vs_chamfer, plot_table_i, table_i_rows

UNLABELLED = "unlabelled"
"""The revisit type of queries that carry none (queries.json without `revisit`)."""


def median_errors(picks: list[tuple[float | None, float | None]]) -> dict[str, float | None]:
    """`{"t_m", "r_deg"}`: the median errors of the queries' picks that have an estimate (None if none)."""
    errs = [(t, a) for t, a in picks if t is not None]
    return {
        "t_m": statistics.median(e[0] for e in errs) if errs else None,
        "r_deg": statistics.median(e[1] for e in errs) if errs else None,
    }


def summarise(records: list[dict], top_k: int, thresholds=DEFAULT_THRESHOLDS) -> dict:
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["variant"], r["method"])].append(r)
    keys = {threshold_key(t, a): [t, a] for t, a in thresholds}
    out = {
        "queries": 0,
        "hard_negatives": 0,
        "thresholds": keys,
        "top_k": top_k,
        "recall": {},
        "recall_best_of_top_k": {},
        "per_rank": {},
        "failures": {},
        "median_errors": {},
        "by_revisit": {},
        "hard_negatives_accepted": {},
        "ms_per_candidate": {},
    }
    recalls = lambda picks: {k: recall(picks, t, a) for k, (t, a) in keys.items()}
    for (variant, method), recs in sorted(groups.items()):
        pos = [r for r in recs if r["relevant_submaps"]]
        out["queries"] = max(out["queries"], len(pos))
        out["hard_negatives"] = max(out["hard_negatives"], len(recs) - len(pos))
        cands = [r["candidates"] for r in pos]
        picks = [select(c, "confidence") for c in cands]
        negatives = [pick(r["candidates"], "confidence") for r in recs if not r["relevant_submaps"]]
        flat = [c for cs in cands for c in cs]
        by_revisit: dict[str, list[tuple[float | None, float | None]]] = defaultdict(list)
        for r, p in zip(pos, picks, strict=True):
            by_revisit[r.get("revisit") or UNLABELLED].append(p)
        ms = [c["ms"] for c in flat if c["ms"] is not None]
        stats = {
            "recall": recalls(picks),
            "recall_best_of_top_k": {k: recall_best_of(cands, top_k, t, a) for k, (t, a) in keys.items()},
            "per_rank": {str(k): recalls([select(c, "rank", k) for c in cands]) for k in range(1, top_k + 1)},
            "failures": sum(not c["ok"] for c in flat) / max(1, len(flat)),
            "median_errors": median_errors(picks),
            "by_revisit": {
                kind: {"queries": len(ps), **recalls(ps), **median_errors(ps)}
                for kind, ps in sorted(by_revisit.items())
            },
            "hard_negatives_accepted": {
                "any": sum(c is not None for c in negatives) / len(negatives),
                "verified": sum(c is not None and c["confidence"] > 1.0 for c in negatives) / len(negatives),
            }
            if negatives
            else None,
            "ms_per_candidate": statistics.median(ms) if ms else None,
        }
        for name, value in stats.items():
            out[name].setdefault(variant, {})[method] = value
    return out


def write_csv(records: list[dict], path: Path) -> None:
    """One row per (variant, method, query, candidate)."""
    cols = [
        "variant",
        "method",
        "query",
        "revisit",
        "rank",
        "submap",
        "relevant",
        "ok",
        "t_err_m",
        "r_err_deg",
        "confidence",
        "ms",
        "failure",
    ]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in records:
            for c in r["candidates"]:
                w.writerow(
                    {**{k: r[k] for k in ("variant", "method", "query", "revisit")}, **{k: c[k] for k in cols[4:]}}
                )


def plot_per_rank(records: list[dict], top_k: int, path: Path) -> None:
    """Pose-error distributions per candidate rank (like the paper's pose-error figure): one row
    per (variant, revisit type), translation and rotation error per method and rank, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    positives = [r for r in records if r["relevant_submaps"]]
    rows = sorted({(r["variant"], r.get("revisit") or UNLABELLED) for r in positives})
    methods = sorted({r["method"] for r in records})
    fig, axes = plt.subplots(max(1, len(rows)), 2, figsize=(11, 3.2 * max(1, len(rows))), squeeze=False)
    for row, (variant, kind) in enumerate(rows):
        group = [r for r in positives if r["variant"] == variant and (r.get("revisit") or UNLABELLED) == kind]
        for col, (key, label) in enumerate(
            (("t_err_m", "translation error (m)"), ("r_err_deg", "rotation error (deg)"))
        ):
            ax = axes[row, col]
            data, ticks = [], []
            for m in methods:
                for k in range(1, top_k + 1):
                    vals = [
                        c[key] for r in group if r["method"] == m for c in r["candidates"] if c["rank"] == k and c["ok"]
                    ]
                    data.append(np.maximum(vals, 1e-3) if vals else [np.nan])
                    ticks.append(f"{m}\nrank {k}")
            ax.boxplot(data, showfliers=True)
            ax.set_xticks(range(1, len(ticks) + 1), ticks, fontsize=7)
            ax.set_yscale("log")
            ax.set_ylabel(label)
            ax.set_title(f"{variant}: {kind} ({len(group) // max(1, len(methods))} queries)", fontsize=9)
            for t, a in DEFAULT_THRESHOLDS:
                ax.axhline(t if key == "t_err_m" else a, color="grey", lw=0.6, ls="--")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _table_header(columns: list[str]) -> list[str]:
    """A markdown table's header and rule rows."""
    return ["| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]


def write_markdown(summary: dict, path: Path) -> None:
    keys = list(summary["thresholds"])
    lines = [
        f"# Relocalization: {summary['queries']} queries with a relevant submap "
        f"({summary['hard_negatives']} without), top-{summary['top_k']} candidates",
        "",
        "Recall of the candidate each method picks by its confidence (best of the top-K in brackets).",
        "",
        *_table_header(
            ["variant", "method", *(f"R@{k}" for k in keys), "median t (m)", "median R (°)", "failures", "ms/candidate"]
        ),
    ]
    fmt = lambda v, spec: "–" if v is None else format(v, spec)
    for variant, methods in summary["recall"].items():
        for method, rec in methods.items():
            best = summary["recall_best_of_top_k"][variant][method]
            med = summary["median_errors"][variant][method]
            lines.append(
                f"| {variant} | {method} | "
                + " | ".join(f"{rec[k]:.3f} ({best[k]:.3f})" for k in keys)
                + f" | {fmt(med['t_m'], '.2f')} | {fmt(med['r_deg'], '.1f')} | "
                f"{summary['failures'][variant][method]:.2f} | "
                f"{fmt(summary['ms_per_candidate'][variant][method], '.1f')} |"
            )
    lines += [
        "",
        "## By revisit type",
        "",
        "Recall and median errors of the confidence pick, per revisit type of the queries.",
        "",
        *_table_header(
            ["variant", "method", "revisit", "queries", *(f"R@{k}" for k in keys), "median t (m)", "median R (°)"]
        ),
    ]
    for variant, methods in summary["by_revisit"].items():
        for method, kinds in methods.items():
            for kind, row in kinds.items():
                lines.append(
                    f"| {variant} | {method} | {kind} | {row['queries']} | "
                    + " | ".join(f"{row[k]:.3f}" for k in keys)
                    + f" | {fmt(row['t_m'], '.2f')} | {fmt(row['r_deg'], '.1f')} |"
                )
    accepted = [(v, m, a) for v, ms in summary["hard_negatives_accepted"].items() for m, a in ms.items() if a]
    if accepted:
        lines += [
            "",
            f"## Hard negatives ({summary['hard_negatives']} queries without a relevant submap)",
            "",
            "The share of them each method gives a pose, and a pose the map verified (confidence above 1).",
            "",
            *_table_header(["variant", "method", "given a pose", "verified"]),
            *(f"| {v} | {m} | {a['any']:.3f} | {a['verified']:.3f} |" for v, m, a in accepted),
        ]
    if summary.get("view_quality"):
        from reloc.eval.view_quality import DEPTH_TOLERANCE  # it imports this module

        lines += [
            "",
            "## Novel-view quality at the queries' poses",
            "",
            "The map rendered at each query's true pose in its most overlapping trained submap, against the",
            "query image: PSNR and SSIM over the query's ground pixels, LPIPS over the image, coverage = the",
            "share of ground pixels the render covers; with the query's true depth, depth error = the median",
            "relative error of the covered pixels' depth, depth ok = the share of ground pixels covered with a",
            f"depth within {DEPTH_TOLERANCE:.0%} of the truth (means over the queries; no pose estimator involved).",
            "",
            *_table_header(
                [
                    "variant",
                    "revisit",
                    "queries",
                    "PSNR ↑",
                    "SSIM ↑",
                    "LPIPS ↓",
                    "coverage ↑",
                    "depth error ↓",
                    "depth ok ↑",
                ]
            ),
        ]
        for variant, kinds in summary["view_quality"].items():
            for kind, row in kinds.items():
                rendered = row["queries"] - row["unrendered"]
                lines.append(
                    f"| {variant} | {kind} | {rendered}/{row['queries']} | {fmt(row['psnr'], '.2f')} | "
                    f"{fmt(row['ssim'], '.3f')} | {fmt(row['lpips'], '.3f')} | {fmt(row['coverage'], '.3f')} | "
                    f"{fmt(row.get('depth_rel_err'), '.3f')} | {fmt(row.get('depth_ok'), '.3f')} |"
                )
    lines += ["", "![pose errors per rank](pose_errors_per_rank.png)", ""]
    if summary.get("table_i"):
        lines += [
            "## Table I: reconstruction quality (mean over submaps)",
            "",
            *_table_header(["variant", "submaps", "Chamfer (m) ↓", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "Gaussians"]),
        ]
        for r in summary["table_i"]:
            lpips = "n/a" if r["lpips"] is None else f"{r['lpips']:.3f}"
            lines.append(
                f"| {r['label']} | {r['submaps']} | {r['chamfer']:.3f} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
                f"{lpips} | {r['gaussians']:,.0f} |"
            )
        lines += ["", "![Table I](table_i.png)", "", "![PSNR vs Chamfer](psnr_vs_chamfer.png)", ""]
    for variant, methods in summary.get("panels", {}).items():
        for method, files in methods.items():
            lines += [
                f"## Qualitative: {variant}, {method} (query | render at ground truth | render at the estimate)",
                "",
            ]
            lines += [f"![{f}](panels/{f})" for f in files] + [""]
    path.write_text("\n".join(lines))


def write_outputs(
    records: list[dict],
    out: Path,
    top_k: int,
    recon: dict | None = None,
    panels: dict | None = None,
    view_quality: dict | None = None,
) -> dict:
    """Every output file; `recon`: reloc-recon's JSON (adds Table I and PSNR vs Chamfer);
    `panels`: `{variant: {method: [file names under out/panels]}}` from `render_panels`;
    `view_quality`: `reloc.eval.view_quality.summarise_view_quality`'s summary."""
    summary = summarise(records, top_k)
    if view_quality:
        summary["view_quality"] = view_quality
    if recon:
        summary["table_i"] = table_i_rows(recon)
        plot_table_i(summary["table_i"], out / "table_i.png")
        plot_psnr_vs_chamfer(recon, out / "psnr_vs_chamfer.png")
    if panels:
        summary["panels"] = panels
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    write_csv(records, out / "per_query.csv")
    plot_per_rank(records, top_k, out / "pose_errors_per_rank.png")
    write_markdown(summary, out / "report.md")
    return summary
