"""PnP baseline accuracy and time per matcher: every inner keyframe of each submap is relocalized
from its two neighbours (depth from the world's exact depth maps), with each registered matcher.

    python -m benchmarks.pnp_matchers --world WORLD_OR_SUBMAP [--matchers sift aliked-lightglue] [--json out.json] \
        [--device cuda]

An upper bound of the baseline (neighbouring views, exact depth); `reloc-eval` measures it on the
queries with depth rendered from the Gaussians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from PIL import Image
from rich.console import Console
from rich.table import Table

from reloc.pose.features import Features, Matcher, make_matcher
from reloc.pose.pnp import PnPConfig, Reference, estimate_pose_pnp
from splatmap.camera import c2w_cv_from_gl, rotation_angle_deg
from splatmap.mapdata import load_map
from splatmap.submap import load_submap


def _reference(kf) -> Reference:
    image = np.asarray(Image.open(kf.image_path).convert("RGB"))
    return Reference(image, kf.intrinsics.K(), c2w_cv_from_gl(kf.c2w_gl), np.load(kf.gt_depth_path))


class TimedMatcher:
    """A matcher that adds the seconds its `extract` and `match` calls take to `seconds` (both return
    host arrays, so a GPU matcher's work is done when they return)."""

    def __init__(self, matcher: Matcher):
        self.matcher, self.seconds = matcher, {"extract": 0.0, "match": 0.0}

    def extract(self, image: np.ndarray) -> Features:
        t0 = time.perf_counter()
        out = self.matcher.extract(image)
        self.seconds["extract"] += time.perf_counter() - t0
        return out

    def match(self, a: Features, b: Features) -> np.ndarray:
        t0 = time.perf_counter()
        out = self.matcher.match(a, b)
        self.seconds["match"] += time.perf_counter() - t0
        return out


def evaluate(world: Path, name: str, device: str = "cpu", compile: bool = False) -> dict:
    """Accuracy and per-query time of `name`; the time split into feature extraction (the query and
    its two references: `reloc-eval` caches the keyframes' features, so a query pays one), matching
    (two pairs) and the rest (lifting to 3D and RANSAC PnP)."""
    # SIFT needs the octaves of a 2x image on small renders.
    kwargs = {"upscale": 2.0} if name == "sift" else {"compile": compile}
    matcher = TimedMatcher(make_matcher(name, device, **kwargs))
    t_err, r_err, inliers, ms = [], [], [], []
    stages: dict[str, list[float]] = {"extract": [], "match": [], "solve": []}
    folders = [world] if (world / "transforms.json").is_file() else [e.path for e in load_map(world)]
    for folder in folders:
        refs = [_reference(kf) for kf in load_submap(folder).keyframes]
        for i in range(1, len(refs) - 1):
            matcher.seconds = dict.fromkeys(matcher.seconds, 0.0)
            t0 = time.perf_counter()
            res = estimate_pose_pnp(
                refs[i].image, refs[i].K, [refs[i - 1], refs[i + 1]], PnPConfig(matcher=name), matcher
            )
            ms.append(1e3 * (time.perf_counter() - t0))
            stages["extract"].append(1e3 * matcher.seconds["extract"] / 3)
            stages["match"].append(1e3 * matcher.seconds["match"] / 2)
            stages["solve"].append(ms[-1] - 1e3 * (matcher.seconds["extract"] + matcher.seconds["match"]))
            gt = refs[i].c2w_cv
            t_err.append(float(np.linalg.norm(res.c2w_cv[:3, 3] - gt[:3, 3])) if res.ok else float("inf"))
            r_err.append(float(rotation_angle_deg(res.c2w_cv[:3, :3], gt[:3, :3])) if res.ok else 180.0)
            inliers.append(res.diagnostics["inliers"])
    t, r = np.array(t_err), np.array(r_err)
    return {
        "matcher": name,
        "n": len(t),
        "ok": float(np.mean(np.isfinite(t))),
        "median_t_m": float(np.median(t)),
        "median_r_deg": float(np.median(r)),
        "recall_2m_10deg": float(np.mean((t < 2) & (r < 10))),
        "recall_0.25m_2deg": float(np.mean((t < 0.25) & (r < 2))),
        "median_inliers": statistics.median(inliers),
        "ms_median": statistics.median(ms),
        "ms_first": ms[0],
        "ms_extract_per_image": statistics.median(stages["extract"]),
        "ms_match_per_pair": statistics.median(stages["match"]),
        "ms_solve": statistics.median(stages["solve"]),
        "device": "cpu" if name == "sift" else device,
        "compiled": compile and name != "sift",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", type=Path, required=True)
    parser.add_argument("--matchers", nargs="+", default=["sift", "aliked-lightglue"])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--device", default="cpu", help="where the learned matchers run (SIFT stays on the host)")
    parser.add_argument(
        "--compile", action="store_true", help="LightGlue compiled into CUDA graphs (`LightGlueMatcher`'s `compile`)"
    )
    args = parser.parse_args()
    rows = [evaluate(args.world, m, args.device, args.compile) for m in args.matchers]
    table = Table(title=f"PnP from the two neighbouring keyframes, {args.world.name}")
    columns = ("matcher", "n", "ok", "median t (m)", "median R (°)", "R@2m,10°", "R@0.25m,2°", "inliers", "ms")
    for col in (*columns, "extract ms/image", "match ms/pair", "solve ms"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["matcher"],
            str(r["n"]),
            f"{r['ok']:.2f}",
            f"{r['median_t_m']:.3f}",
            f"{r['median_r_deg']:.2f}",
            f"{r['recall_2m_10deg']:.2f}",
            f"{r['recall_0.25m_2deg']:.2f}",
            f"{r['median_inliers']:.0f}",
            f"{r['ms_median']:.0f}",
            f"{r['ms_extract_per_image']:.0f}",
            f"{r['ms_match_per_pair']:.0f}",
            f"{r['ms_solve']:.0f}",
        )
    Console().print(table)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
