"""Retrieval recall over submaps, with hard negatives counted apart."""

from __future__ import annotations

from math import comb

import numpy as np

RECALL_NOTE = (
    "recall@K = share of queries with at least one relevant submap whose first K candidates include one. "
    "Queries with no relevant submap (hard negatives) are left out of recall's denominator and summarised "
    "under hard_negatives (their top-1 score; lower is better, compare with positives_top1_score; "
    "hard_negative_auc: the ROC-AUC of telling positives from hard negatives by that score)."
)


def chance_recall(relevant: int, submaps: int, k: int) -> float:
    """Recall@k of a uniformly random ranking of `submaps` submaps of which `relevant` are relevant."""
    return 1.0 - comb(submaps - relevant, k) / comb(submaps, k) if k < submaps else 1.0


def separation_auc(positives: list[float], negatives: list[float]) -> float | None:
    """ROC-AUC of telling positives from hard negatives by their top-1 score: the probability that
    a random positive scores above a random negative (ties count half); None without both."""
    if not positives or not negatives:
        return None
    p, n = np.asarray(positives)[:, None], np.asarray(negatives)[None, :]
    return float(np.mean((p > n) + 0.5 * (p == n)))


def stats(values: list[float]) -> dict:
    return {"mean": float(np.mean(values)), "median": float(np.median(values))} if values else None


def _recall(results: list[dict], k: int) -> float | None:
    found = [r["first_relevant_rank"] is not None and r["first_relevant_rank"] <= k for r in results]
    return float(np.mean(found)) if found else None


def summarise(results: list[dict], submaps: int, ks: tuple[int, ...] = (1, 5)) -> dict:
    """Summary of `retrieve_queries` results for a map of `submaps` submaps: recall@k, chance
    recall@k, per-revisit recall, hard-negative scores, time per query."""
    positives = [r for r in results if r["relevant_submaps"]]
    negatives = [r for r in results if not r["relevant_submaps"]]
    top1 = lambda rs: [r["candidates"][0]["score"] for r in rs if r["candidates"]]
    summary = {f"recall@{k}": _recall(positives, k) for k in ks}
    summary.update(
        {
            f"chance_recall@{k}": float(
                np.mean([chance_recall(len(r["relevant_submaps"]), submaps, k) for r in positives])
            )
            if positives
            else None
            for k in ks
        }
    )
    summary.update(
        {
            "recall_note": RECALL_NOTE,
            "query_count": len(results),
            "positive_count": len(positives),
            "by_revisit": {
                kind: {"positives": len(rs), **{f"recall@{k}": _recall(rs, k) for k in ks}}
                for kind in sorted({r["revisit"] for r in positives})
                for rs in [[r for r in positives if r["revisit"] == kind]]
            },
            "hard_negatives": {"count": len(negatives), "top1_score": stats(top1(negatives))},
            "positives_top1_score": stats(top1(positives)),
            "hard_negative_auc": separation_auc(top1(positives), top1(negatives)),
            "ms_per_query": stats([r["ms"] for r in results]),
        }
    )
    return summary
