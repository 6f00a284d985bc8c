"""`reloc-6dgs --run RUN/config.yml`: train the 6DGS pose module of one trained submap on its
keyframes and save it next to the run's checkpoints (RUN/sixdgs/BACKBONE.pt, with a .json
summary). Resumes an interrupted run; a finished one is only loaded."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from splatmap.submap import SubmapFormatError
from reloc.cli import config_file
from reloc.pose.backbone import make_backbone
from reloc.pose.scene import GaussianScene
from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig, sixdgs_path, train_sixdgs, views_from_submap
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError


@dataclass
class SixDGSCommand:
    run: Path
    """A trained regsplatfacto run's config.yml (metric-submap dataparser)."""
    model: SixDGSConfig = field(default_factory=SixDGSConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    weights: Path | None = None
    """Backbone weights (dinov2_vits14: dinov2_vits14_pretrain.pth, else $RELOC_DINOV2_WEIGHTS, then the torch
    hub cache; effnet_lite0: the pip package's file by default)."""
    out: Path | None = None
    """Where to save the module (default: next to the run's checkpoints, RUN/sixdgs/BACKBONE.pt)."""
    device: str = "cpu"


def main() -> None:
    cmd = config_file.cli(SixDGSCommand, __doc__)
    console = Console()
    try:
        from reloc.checkpoints import load_pipeline

        config, pipeline, step = load_pipeline(cmd.run)
        data = getattr(config.pipeline.datamanager.dataparser, "data", None)
        if type(config.pipeline.datamanager.dataparser).__name__ != "MetricSubmapDataParserConfig" or data is None:
            raise ValueError(f"{cmd.run}: not a metric-submap run; 6DGS needs the Gaussians in the submap's own frame")
        scene = GaussianScene.from_model(pipeline.model)
        views = views_from_submap(Path(data))
        backbone = make_backbone(cmd.model.backbone, cmd.model.short_side, cmd.weights, cmd.device)
        out = cmd.out or sixdgs_path(cmd.run, cmd.model.backbone)
        model = train_sixdgs(scene, views, backbone, out, cmd.model, cmd.train, cmd.device,
                             source={"run_config": str(Path(cmd.run).resolve()), "checkpoint_step": step})  # fmt: skip
    except (SubmapFormatError, MissingWeightsError, WeightsFormatError, ValueError, FileNotFoundError) as err:
        console.print(f"[red]reloc-6dgs: {err}")
        sys.exit(1)
    console.print(f"6DGS module of {Path(data).name}: {model.ray_origins.shape[0]:,} rays from "
                  f"{int(model.ray_gaussian.unique().numel()):,} Gaussians (of {len(scene):,}), "
                  f"{len(views.names)} keyframes → {out}")  # fmt: skip


if __name__ == "__main__":
    main()
