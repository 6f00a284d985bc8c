"""Does training 6DGS on views rendered away from the trajectory help? One module per count of
rendered views, each evaluated with `benchmarks.sixdgs_pose` on the submap's keyframes and queries.

    python -m benchmarks.sixdgs_novel_views --run RUN/config.yml --world WORLD --submap submap_000 \
        --counts 0 100 --out OUT [--width 128 --cells 20 --max-gaussians 800 --short-side 192 --steps 200 --batch 4]

Modules go to OUT/novel_<count>.pt (a rerun loads finished ones); OUT/summary.json holds every
evaluation. Count 0 is the keyframes-only module (the paper's training).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from benchmarks.sixdgs_pose import evaluate
from reloc.checkpoints import load_pipeline
from reloc.pose.backbone import make_backbone
from reloc.pose.novel_views import NovelViewConfig
from reloc.pose.rays import RayConfig
from reloc.pose.scene import GaussianScene
from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig, train_sixdgs, views_from_submap
from splatmap.mapdata import load_map


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--world", type=Path, required=True)
    p.add_argument("--submap", required=True)
    p.add_argument("--counts", type=int, nargs="+", default=[0, 100])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--width", type=int, default=SixDGSConfig.width)
    p.add_argument("--cells", type=int, default=RayConfig.cells)
    p.add_argument("--max-gaussians", type=int, default=RayConfig.max_gaussians)
    p.add_argument("--short-side", type=int, default=SixDGSConfig.short_side)
    p.add_argument("--steps", type=int, default=TrainConfig.steps)
    p.add_argument("--batch", type=int, default=TrainConfig.batch)
    p.add_argument("--max-offset", type=float, default=NovelViewConfig.max_offset)
    p.add_argument("--max-yaw-deg", type=float, default=NovelViewConfig.max_yaw_deg)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()

    _, pipeline, step = load_pipeline(args.run)
    scene = GaussianScene.from_model(pipeline.model)
    entry = {e.name: e for e in load_map(args.world)}[args.submap]
    views = views_from_submap(entry.path)
    cfg = SixDGSConfig(
        width=args.width, short_side=args.short_side, rays=RayConfig(cells=args.cells, max_gaussians=args.max_gaussians)
    )
    backbone = make_backbone(cfg.backbone, cfg.short_side, device=args.device)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for count in args.counts:
        novel = NovelViewConfig(count=count, max_offset=args.max_offset, max_yaw_deg=args.max_yaw_deg)
        tcfg = TrainConfig(steps=args.steps, batch=args.batch, novel=novel)
        module = args.out / f"novel_{count}.pt"
        train_sixdgs(
            scene,
            views,
            backbone,
            module,
            cfg,
            tcfg,
            args.device,
            source={"run_config": str(Path(args.run).resolve()), "checkpoint_step": step},
        )
        results[count] = {"train": tcfg.to_dict(), **evaluate(module, args.world, args.submap, args.device)}
    (args.out / "summary.json").write_text(json.dumps(results, indent=1))

    table = Table(title=f"6DGS on {args.submap}: keyframes only vs with rendered views ({args.device})")
    for col in (
        "rendered views",
        "set",
        "mode",
        "median t (m)",
        "median R (deg)",
        "R@10m,15°",
        "R@2m,10°",
        "median est→keyframe (m)",
        "median true→keyframe (m)",
    ):
        table.add_column(col, justify="right")
    for count, res in results.items():
        for name, s in res["sets"].items():
            for mode in ("paper", "improved"):
                m = s[mode]
                if not s["n"]:
                    continue
                est = [d for d in m["est_to_keyframes_m"] if d is not None]
                gt = np.median(s["gt_to_keyframes_m"])
                table.add_row(
                    str(count),
                    f"{name} ({s['n']})",
                    mode,
                    f"{m['median_t_m']:.2f}",
                    f"{m['median_r_deg']:.1f}",
                    f"{m['recall_10m_15deg']:.2f}",
                    f"{m['recall_2m_10deg']:.2f}",
                    f"{np.median(est):.2f}" if est else "-",
                    f"{gt:.2f}",
                )
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
