"""6DGS pose accuracy and time per query against one submap, in both modes.

    python -m benchmarks.sixdgs_pose --module RUN/sixdgs/effnet_lite0.pt --world WORLD --submap submap_001 \
        --json out.json [--device cuda]

Evaluates the submap's keyframes (the training views: an upper bound) and the world's queries
relevant to the submap (ground truth moved into the submap frame). Times the backbone and the pose
solve separately, per query, after one warm-up query.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from rich.console import Console
from rich.table import Table

from reloc.pose.backbone import make_backbone
from reloc.pose.sixdgs import estimate_pose
from reloc.pose.sixdgs_train import load_sixdgs, views_from_submap
from splatmap.camera import c2w_cv_from_gl, invert_rigid, rotation_angle_deg
from splatmap.mapdata import load_map, load_queries


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def evaluate(module: Path, world: Path, submap: str, device: str) -> dict:
    model = load_sixdgs(module, device)
    backbone = make_backbone(model.cfg.backbone, model.cfg.short_side, device=device)
    entry = {e.name: e for e in load_map(world)}[submap]
    views = views_from_submap(entry.path)
    T_sub_world = invert_rigid(entry.T_world_submap)
    keyframe_c2w = views.c2w_cv.double().numpy()
    sets = {
        "keyframes": [
            (n, img, views.K.numpy(), c2w) for n, img, c2w in zip(views.names, views.images, keyframe_c2w, strict=True)
        ],
        "queries": [
            (
                q.name,
                np.asarray(Image.open(q.image_path).convert("RGB")),
                q.intrinsics.K(),
                c2w_cv_from_gl(T_sub_world @ q.c2w_gl_world),
            )
            for q in load_queries(world)
            if submap in q.relevant_submaps
        ],
    }
    out = {
        "module": str(module),
        "submap": submap,
        "device": device,
        "rays": int(model.ray_origins.shape[0]),
        "config": model.cfg.to_dict(),
        "sets": {},
    }
    centres = keyframe_c2w[:, :3, 3]

    # How far a camera centre lies from the nearest keyframe's: a solve that falls back onto the
    # training trajectory shows as an estimate near it for a query far from it.
    def to_keyframes(c: np.ndarray) -> float:
        return float(np.linalg.norm(centres - c, axis=1).min())

    estimate_pose(model, backbone(sets["keyframes"][0][1][None]), torch.tensor(sets["keyframes"][0][2]))  # warm-up
    for name, items in sets.items():
        rows = {
            m: {"t_err_m": [], "r_err_deg": [], "ok": [], "confidence": [], "ms": [], "est_to_keyframes_m": []}
            for m in ("paper", "improved")
        }
        backbone_ms = []
        for _, img, K, gt in items:
            _sync(device)
            t0 = time.perf_counter()
            patches = backbone(img[None])
            _sync(device)
            backbone_ms.append(1e3 * (time.perf_counter() - t0))
            for mode, r in rows.items():
                t0 = time.perf_counter()
                est = estimate_pose(model, patches, torch.tensor(K, dtype=torch.float64, device=device), mode)
                _sync(device)
                r["ms"].append(1e3 * (time.perf_counter() - t0))
                r["ok"].append(est.ok)
                r["confidence"].append(est.confidence)
                r["t_err_m"].append(float(np.linalg.norm(est.c2w_cv[:3, 3] - gt[:3, 3])) if est.ok else float("inf"))
                r["r_err_deg"].append(float(rotation_angle_deg(est.c2w_cv[:3, :3], gt[:3, :3])) if est.ok else 180.0)
                r["est_to_keyframes_m"].append(to_keyframes(est.c2w_cv[:3, 3]) if est.ok else None)
        summary = {
            "n": len(items),
            "backbone_ms_median": statistics.median(backbone_ms) if items else None,
            "gt_to_keyframes_m": [to_keyframes(gt[:3, 3]) for *_, gt in items],
        }
        for mode, r in rows.items():
            t, ang = np.array(r["t_err_m"]), np.array(r["r_err_deg"])
            summary[mode] = {
                "median_t_m": float(np.median(t)) if len(t) else None,
                "median_r_deg": float(np.median(ang)) if len(t) else None,
                "recall_10m_15deg": float(np.mean((t < 10) & (ang < 15))) if len(t) else None,
                "recall_2m_10deg": float(np.mean((t < 2) & (ang < 10))) if len(t) else None,
                "solve_ms_median": statistics.median(r["ms"]) if len(t) else None,
                **r,
            }
        out["sets"][name] = summary
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--module", type=Path, required=True)
    parser.add_argument("--world", type=Path, required=True)
    parser.add_argument("--submap", required=True)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    res = evaluate(args.module, args.world, args.submap, args.device)
    table = Table(title=f"6DGS on {args.submap} ({res['rays']:,} rays, {args.device})")
    for col in (
        "set",
        "n",
        "mode",
        "median t (m)",
        "median R (deg)",
        "R@10m,15°",
        "R@2m,10°",
        "backbone ms",
        "solve ms",
    ):
        table.add_column(col, justify="right")
    for name, s in res["sets"].items():
        for mode in ("paper", "improved"):
            m = s[mode]
            if not s["n"]:
                continue
            table.add_row(
                name,
                str(s["n"]),
                mode,
                f"{m['median_t_m']:.2f}",
                f"{m['median_r_deg']:.1f}",
                f"{m['recall_10m_15deg']:.2f}",
                f"{m['recall_2m_10deg']:.2f}",
                f"{s['backbone_ms_median']:.1f}",
                f"{m['solve_ms_median']:.1f}",
            )
    Console(width=150).print(table)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
