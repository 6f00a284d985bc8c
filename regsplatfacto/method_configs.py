"""The `regsplatfacto` methods for `ns-train` (group `nerfstudio.method_configs`): the full method and
one method per ablation row of the paper's Table I.

| method                        | paper row              | LiDAR init | MVS depth + normals | LiDAR Chamfer | steps  |
|-------------------------------|------------------------|------------|---------------------|---------------|--------|
| `regsplatfacto-photo`         | 3DGS                   |            |                     |               | 30,000 |
| `regsplatfacto-lidar`         | 3DGS + LiDAR           | yes        |                     |               | 20,000 |
| `regsplatfacto-mvsa`          | 3DGS + MVSA            |            | yes                 |               | 20,000 |
| `regsplatfacto-mvsa-lidar`    | 3DGS + MVSA + LiDAR    | yes        | yes                 |               | 20,000 |
| `regsplatfacto-chamfer-lidar` | 3DGS + Chamfer + LiDAR | yes        |                     | yes           | 20,000 |
| `regsplatfacto`               | ours                   | yes        | yes                 | yes           | 20,000 |

All train in the submap's metric frame (the `metric-submap` dataparser) with splatfacto's optimiser
settings; unlike the paper's photometric baseline (nerfstudio's pose normalisation), the baseline
here shares the frame and the metric scale handling, so the rows differ only in supervision.

Built explicitly (no deepcopy of nerfstudio's splatfacto config at import: nerfstudio loads this
module while its method registry is half-built).
"""

from __future__ import annotations

import numpy as np
import torch
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from regsplatfacto.data.dataparser import MetricSubmapDataParserConfig
from regsplatfacto.data.dataset import RegDatamanagerConfig
from regsplatfacto.fused import FusedAdamOptimizerConfig
from regsplatfacto.model import RegSplatfactoModelConfig
from regsplatfacto.upstream import ResumingTrainer

# torch >= 2.6 loads checkpoints with weights_only=True; nerfstudio pickles numpy scalars in its
# optimiser state (nerfstudio#3683), which ns-viewer, ns-export and --load-dir then refuse.
_np_core = np.core if np.lib.NumpyVersion(np.__version__) < "2.0.0" else np._core
torch.serialization.add_safe_globals([_np_core.multiarray.scalar, np.dtype, type(np.dtype(np.float64))])


def _optimizers(steps: int) -> dict:
    """splatfacto's optimiser settings (nerfstudio 1.1.5), with decays over `steps`; torch's fused
    Adam computes the same update in one kernel per parameter (regsplatfacto/fused.py)."""

    def adam(lr):
        return FusedAdamOptimizerConfig(lr=lr, eps=1e-15)

    return {
        "means": {
            "optimizer": adam(1.6e-4),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=steps),
        },
        "features_dc": {"optimizer": adam(0.0025), "scheduler": None},
        "features_rest": {"optimizer": adam(0.0025 / 20), "scheduler": None},
        "opacities": {"optimizer": adam(0.05), "scheduler": None},
        "scales": {"optimizer": adam(0.005), "scheduler": None},
        "quats": {"optimizer": adam(0.001), "scheduler": None},
        "camera_opt": {
            "optimizer": adam(1e-4),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=5e-7, max_steps=steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
        "bilateral_grid": {
            "optimizer": adam(2e-3),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=1e-4, max_steps=steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
    }


def _method(name: str, description: str, steps: int, lidar_init: bool, mvs: bool, chamfer: bool) -> MethodSpecification:
    model = RegSplatfactoModelConfig(
        lidar_init=lidar_init,
        depth_loss_weight=0.05 if mvs else 0.0,
        normal_loss_weight=0.1 if mvs else 0.0,
        chamfer_weight=5e-5 if chamfer else 0.0,
        output_depth_during_training=mvs or chamfer,
    )
    config = TrainerConfig(
        _target=ResumingTrainer,  # resumes as if never stopped; writes progress.json
        method_name=name,
        steps_per_eval_image=100,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=1000,
        max_num_iterations=steps,
        mixed_precision=False,
        pipeline=VanillaPipelineConfig(
            datamanager=RegDatamanagerConfig(dataparser=MetricSubmapDataParserConfig(), cache_images_type="uint8"),
            model=model,
        ),
        optimizers=_optimizers(steps),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
        machine=MachineConfig(device_type="cuda" if torch.cuda.is_available() else "cpu"),
    )
    return MethodSpecification(config=config, description=description)


regsplatfacto = _method(
    "regsplatfacto",
    "Geometry-aware splatfacto: LiDAR init + MVS depth/normals + LiDAR Chamfer",
    20000,
    lidar_init=True,
    mvs=True,
    chamfer=True,
)
regsplatfacto_photo = _method(
    "regsplatfacto-photo",
    "Table I '3DGS': photometric only, random init (metric frame)",
    30000,
    lidar_init=False,
    mvs=False,
    chamfer=False,
)
regsplatfacto_lidar = _method(
    "regsplatfacto-lidar",
    "Table I '3DGS + LiDAR': LiDAR-seeded, photometric",
    20000,
    lidar_init=True,
    mvs=False,
    chamfer=False,
)
regsplatfacto_mvsa = _method(
    "regsplatfacto-mvsa",
    "Table I '3DGS + MVSA': MVS depth/normals, random init",
    20000,
    lidar_init=False,
    mvs=True,
    chamfer=False,
)
regsplatfacto_mvsa_lidar = _method(
    "regsplatfacto-mvsa-lidar", "Table I '3DGS + MVSA + LiDAR'", 20000, lidar_init=True, mvs=True, chamfer=False
)
regsplatfacto_chamfer_lidar = _method(
    "regsplatfacto-chamfer-lidar", "Table I '3DGS + Chamfer + LiDAR'", 20000, lidar_init=True, mvs=False, chamfer=True
)

VARIANTS = {
    spec.config.method_name: spec
    for spec in (
        regsplatfacto_photo,
        regsplatfacto_lidar,
        regsplatfacto_mvsa,
        regsplatfacto_mvsa_lidar,
        regsplatfacto_chamfer_lidar,
        regsplatfacto,
    )
}
