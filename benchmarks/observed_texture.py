"""What a map made from the mapping pass can match at a revisit's own pose: each query against its
submap's ideal render there (the world's renderer, what the ideal map's methods see) and against
the same render coloured by the submap's keyframes with what no keyframe saw left out
(`reloc.pose.textured`, `unseen="drop"`: the observed ideal map), with no pose method involved.

    python -m benchmarks.observed_texture --world WORLD [--queries queries.json] [--submaps submap_000 ...] \
        [--json out.json]

Per query (in its most-overlapping relevant submap among `--submaps`): the matches, the 2D-3D
correspondences and the RANSAC PnP inliers (`reloc.pose.pnp.solve_pooled`, default `PnPConfig`,
ALIKED + LightGlue) of the query against each render, the pose's distance from the truth, and the
share of the view the keyframes saw. Per revisit type: the share of queries with a pose (at least
`PnPConfig.min_inliers` inliers), so a ceiling below a target says whether the terrain the
revisits see was observed at all (the ideal render matches, the observed one does not) or at too
coarse a scale.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image
from rich.console import Console
from rich.progress import track
from rich.table import Table

from reloc.eval.ideal_map import IDEAL, IdealSubmaps
from reloc.pose.features import make_matcher
from reloc.pose.pnp import PnPConfig, Reference, solve_pooled
from reloc.pose.textured import TextureConfig, TexturedSubmap
from splatmap.camera import c2w_cv_from_gl, invert_rigid
from splatmap.mapdata import load_queries

RENDERS = ("ideal", "observed")


def evaluate(world: Path, queries_file: Path | None = None, submaps: list[str] | None = None) -> dict:
    """Per-query rows and per-revisit summaries (module docstring) for `world`'s queries (or
    `queries_file`'s) that have a relevant submap among `submaps` (default: all)."""
    ideal = IdealSubmaps(world)
    names = set(submaps or ideal.entries)
    unknown = sorted(names - set(ideal.entries))
    if unknown:
        raise ValueError(f"{world}: no submaps {unknown}; it has {sorted(ideal.entries)}")
    matcher, pnp = make_matcher("aliked-lightglue"), PnPConfig()
    observed: dict[str, TexturedSubmap] = {}
    queries = [
        q
        for q in load_queries(world, queries_file, list(ideal.entries.values()))
        if any(s in names for s in q.relevant_submaps)
    ]
    rows = []
    for q in track(queries, description="matching queries at their true poses"):
        name = next(s for s in q.relevant_submaps if s in names)  # most overlapping first
        sub = ideal.get(name, IDEAL)
        if name not in observed:
            observed[name] = TexturedSubmap(sub, TextureConfig(unseen="drop"))
        c2w = invert_rigid(sub.entry.T_world_submap) @ c2w_cv_from_gl(q.c2w_gl_world)
        K, (w, h) = q.intrinsics.K(), (q.intrinsics.width, q.intrinsics.height)
        query = matcher.extract(np.asarray(Image.open(q.image_path).convert("RGB")))
        row = {"query": q.name, "revisit": q.revisit, "submap": name}
        for label, renderer in zip(RENDERS, (sub, observed[name]), strict=True):
            rgb, depth = renderer.render(c2w, K, w, h)
            result = solve_pooled(query, [(Reference(rgb, K, c2w, depth), matcher.extract(rgb))], K, pnp, matcher)
            d = result.diagnostics
            row[label] = {
                "matches": d["matches_per_reference"][0],
                "correspondences": d["correspondences"],
                "inliers": d["inliers"],
                "posed": result.ok,
                "t_err_m": float(np.linalg.norm(result.c2w_cv[:3, 3] - c2w[:3, 3])) if result.ok else None,
            }
            if label == "observed":
                row["observed_share"] = float((depth > 0).mean())
        rows.append(row)
    by_revisit = defaultdict(list)
    for row in rows:
        by_revisit[row["revisit"]].append(row)
    summary = {
        kind: {
            "queries": len(group),
            "observed_share": statistics.median(r["observed_share"] for r in group),
            **{
                label: {
                    "posed": float(np.mean([r[label]["posed"] for r in group])),
                    "median_inliers": statistics.median(r[label]["inliers"] for r in group),
                }
                for label in RENDERS
            },
        }
        for kind, group in sorted(by_revisit.items())
    }
    size = {"width": queries[0].intrinsics.width, "height": queries[0].intrinsics.height} if queries else {}
    return {"world": str(world), "image": size, "submaps": sorted(names), "by_revisit": summary, "queries": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, required=True)
    parser.add_argument("--queries", type=Path, default=None, help="queries.json (default: WORLD/queries.json)")
    parser.add_argument("--submaps", nargs="+", default=None, help="submaps a query may be matched in (default: all)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    out = evaluate(args.world, args.queries, args.submaps)
    table = Table(title=f"queries at their true poses, {out['image'].get('width')}x{out['image'].get('height')} px")
    for col in ("revisit", "queries", "seen share", "ideal: posed", "inliers", "observed: posed", "inliers"):
        table.add_column(col, justify="right")
    for kind, s in out["by_revisit"].items():
        table.add_row(
            kind,
            str(s["queries"]),
            f"{s['observed_share']:.2f}",
            f"{s['ideal']['posed']:.2f}",
            f"{s['ideal']['median_inliers']:.0f}",
            f"{s['observed']['posed']:.2f}",
            f"{s['observed']['median_inliers']:.0f}",
        )
    Console().print(table)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
