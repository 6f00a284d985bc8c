"""Qualitative panels of a `reloc-eval` run: for a few queries per (variant, method), the query
image, the Gaussians rendered at the ground-truth pose and rendered at the estimate, in the
submap the method picked by its confidence (when it picked none, the first relevant submap with a
trained run).

One PNG per (variant, method) under `OUT/panels/`, a row per query; the estimate column says
why there is none when the method failed.
"""

from __future__ import annotations

import textwrap
from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image
from rich.progress import track

from reloc.eval.localize import TrainedSubmaps
from reloc.eval.pose_recall import pick
from splatmap.camera import c2w_cv_from_gl, invert_rigid
from splatmap.mapdata import load_queries


def render_panels(
    records: list[dict],
    map_root: Path,
    submaps: TrainedSubmaps,
    out: Path,
    queries_file: Path | None = None,
    count: int = 4,
) -> dict:
    """Render the panels of the first `count` queries (by name) with a relevant submap, per
    (variant, method) in `records`, from `submaps` (those `evaluate` used); returns
    `{variant: {method: [file names under out/panels]}}`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = submaps.entries
    queries = {q.name: q for q in load_queries(map_root, queries_file, list(entries.values()))}
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in records:
        if r["relevant_submaps"]:
            groups[(r["variant"], r["method"])].append(r)
    (out / "panels").mkdir(parents=True, exist_ok=True)
    panels: dict = {}
    for (variant, method), recs in track(sorted(groups.items()), description="rendering panels"):
        rows = []
        for r in sorted(recs, key=lambda r: r["query"])[:count]:
            q, c = queries[r["query"]], pick(r["candidates"], "confidence")
            trained = [s for s in r["relevant_submaps"] if submaps.get(s, variant) is not None]
            name = c["submap"] if c is not None else (trained[0] if trained else None)
            if name is None:
                continue
            sm = submaps.get(name, variant)
            K, w, h = q.intrinsics.K(), q.intrinsics.width, q.intrinsics.height
            gt_cv = c2w_cv_from_gl(invert_rigid(entries[name].T_world_submap) @ q.c2w_gl_world)
            estimate = None if c is None or c.get("c2w_cv") is None else sm.render(np.array(c["c2w_cv"]), K, w, h)[0]
            if c is None:
                why = "; ".join(sorted({x["failure"] for x in r["candidates"] if x["failure"]}))
                caption = "\n".join(textwrap.wrap("no estimate: " + why, 48)[:2])
            else:
                caption = f"estimate: {c['t_err_m']:.2f} m, {c['r_err_deg']:.1f}° (rank {c['rank']})"
            rows.append(
                (
                    f"{q.name} ({q.revisit or 'query'})",
                    np.asarray(Image.open(q.image_path).convert("RGB")),
                    f"ground truth in {name}",
                    sm.render(gt_cv, K, w, h)[0],
                    caption,
                    estimate,
                )
            )
        if not rows:
            continue
        fig, axes = plt.subplots(len(rows), 3, figsize=(10, 2.6 * len(rows)), squeeze=False)
        for ax_row, (q_title, q_img, gt_title, gt_img, est_title, est_img) in zip(axes, rows, strict=True):
            for ax, title, img in zip(ax_row, (q_title, gt_title, est_title), (q_img, gt_img, est_img), strict=True):
                ax.imshow(img if img is not None else np.zeros_like(q_img))
                ax.set_title(title, fontsize=8)
                ax.axis("off")
        fig.suptitle(f"{variant}, {method}: query | render at ground truth | render at the estimate", fontsize=9)
        fig.tight_layout()
        file = f"{variant}__{method}.png"
        fig.savefig(out / "panels" / file, dpi=110)
        plt.close(fig)
        panels.setdefault(variant, {})[method] = [file]
    return panels
