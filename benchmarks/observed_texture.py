"""What a map made from the mapping pass can match at a revisit's own pose: each query against its
submap's ideal render there (the world's renderer, what the ideal map's methods see) and against
the same render coloured by the submap's keyframes with what no keyframe saw left out
(`reloc.pose.textured`, `unseen="drop"`: the observed ideal map), with no pose method involved.

    python -m benchmarks.observed_texture --world WORLD [--queries queries.json] [--submaps submap_000 ...] \
        [--neighbours] [--json out.json]

Per query (in its most-overlapping relevant submap among `--submaps`): the matches, the 2D-3D
correspondences and the RANSAC PnP inliers (`reloc.pose.pnp.solve_pooled`, default `PnPConfig`,
ALIKED + LightGlue) of the query against each render, the pose's distance from the truth, and the
share of the view the keyframes saw. Per revisit type: the share of queries with a pose (at least
`PnPConfig.min_inliers` inliers), so a ceiling below a target says whether the terrain the
revisits see was observed at all (the ideal render matches, the observed one does not) or at too
coarse a scale. `--neighbours` adds a third render: the observed one coloured by the keyframes of
the submap and of the submaps before and after it in the map (`TexturedSubmap`'s `neighbours`).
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


def evaluate(
    world: Path, queries_file: Path | None = None, submaps: list[str] | None = None, neighbours: bool = False
) -> dict:
    """Per-query rows and per-revisit summaries (module docstring) for `world`'s queries (or
    `queries_file`'s) that have a relevant submap among `submaps` (default: all)."""
    renders = ("ideal", "observed", "neighbours") if neighbours else ("ideal", "observed")
    ideal = IdealSubmaps(world)
    names = set(submaps or ideal.entries)
    unknown = sorted(names - set(ideal.entries))
    if unknown:
        raise ValueError(f"{world}: no submaps {unknown}; it has {sorted(ideal.entries)}")
    matcher, pnp = make_matcher("aliked-lightglue"), PnPConfig()
    observed: dict[str, tuple[TexturedSubmap, ...]] = {}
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
            drop = TextureConfig(unseen="drop")
            with_neighbours = (TexturedSubmap(sub, drop, neighbours=sub.neighbours(1)),) if neighbours else ()
            observed[name] = (TexturedSubmap(sub, drop), *with_neighbours)
        c2w = invert_rigid(sub.entry.T_world_submap) @ c2w_cv_from_gl(q.c2w_gl_world)
        K, (w, h) = q.intrinsics.K(), (q.intrinsics.width, q.intrinsics.height)
        query = matcher.extract(np.asarray(Image.open(q.image_path).convert("RGB")))
        row = {"query": q.name, "revisit": q.revisit, "submap": name}
        for label, renderer in zip(renders, (sub, *observed[name]), strict=True):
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
            if label != "ideal":
                row[f"{label}_share"] = float((depth > 0).mean())
        rows.append(row)
    by_revisit = defaultdict(list)
    for row in rows:
        by_revisit[row["revisit"]].append(row)
    summary = {
        kind: {
            "queries": len(group),
            **{f"{label}_share": statistics.median(r[f"{label}_share"] for r in group) for label in renders[1:]},
            **{
                label: {
                    "posed": float(np.mean([r[label]["posed"] for r in group])),
                    "median_inliers": statistics.median(r[label]["inliers"] for r in group),
                }
                for label in renders
            },
        }
        for kind, group in sorted(by_revisit.items())
    }
    size = {"width": queries[0].intrinsics.width, "height": queries[0].intrinsics.height} if queries else {}
    return {
        "world": str(world),
        "image": size,
        "submaps": sorted(names),
        "renders": list(renders),
        "by_revisit": summary,
        "queries": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, required=True)
    parser.add_argument("--queries", type=Path, default=None, help="queries.json (default: WORLD/queries.json)")
    parser.add_argument("--submaps", nargs="+", default=None, help="submaps a query may be matched in (default: all)")
    parser.add_argument(
        "--neighbours", action="store_true", help="also colour by the keyframes of the submaps before and after"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    out = evaluate(args.world, args.queries, args.submaps, args.neighbours)
    renders = out["renders"]
    table = Table(title=f"queries at their true poses, {out['image'].get('width')}x{out['image'].get('height')} px")
    table.add_column("revisit")
    table.add_column("queries", justify="right")
    for label in renders:
        table.add_column(f"{label}: posed", justify="right")
        table.add_column("inliers", justify="right")
        if label != "ideal":
            table.add_column("seen share", justify="right")
    for kind, s in out["by_revisit"].items():
        cells = [kind, str(s["queries"])]
        for label in renders:
            cells += [f"{s[label]['posed']:.2f}", f"{s[label]['median_inliers']:.0f}"]
            if label != "ideal":
                cells.append(f"{s[f'{label}_share']:.2f}")
        table.add_row(*cells)
    Console().print(table)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
