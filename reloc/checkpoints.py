"""Trained submaps from their nerfstudio run folders (`.../<submap>/<method>/<timestamp>/config.yml`)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import Pipeline


def load_pipeline(
    config_path: Path, test_mode: Literal["val", "test", "inference"] = "val"
) -> tuple[TrainerConfig, Pipeline, int]:
    """`(config, pipeline, step)` of a trained run, in eval mode, from wherever the run folder now is
    (nerfstudio looks for checkpoints relative to the directory training ran in)."""
    from nerfstudio.utils.eval_utils import eval_setup

    import regsplatfacto.method_configs  # noqa: F401  (registers the methods and torch.load's allow-list)

    config_path = Path(config_path).resolve()
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: no such run config (expected .../<method>/<timestamp>/config.yml)")

    def relocate(config: TrainerConfig) -> TrainerConfig:
        config.output_dir = config_path.parents[3]
        config.experiment_name = config_path.parents[2].name
        config.timestamp = config_path.parent.name
        return config

    config, pipeline, _, step = eval_setup(config_path, test_mode=test_mode, update_config_callback=relocate)
    return config, pipeline, step
