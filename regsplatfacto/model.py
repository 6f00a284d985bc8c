"""`RegSplatfactoModel`: splatfacto trained in a submap's metric frame with geometric supervision —
MVS depth L1 and normal-cosine losses, and a scheduled symmetric LiDAR Chamfer loss — from
LiDAR-seeded Gaussians (paper Sec. III-B). One class serves every ablation variant; the variants
differ only in their config (regsplatfacto/method_configs.py).

Renders through `regsplatfacto.raster.rasterization`: gsplat's CUDA kernels on a GPU, the
pure-PyTorch reference on a CPU. What it overrides of splatfacto's internals is in
regsplatfacto/upstream.py (`SplatfactoBase`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Literal

import torch
from nerfstudio.models.splatfacto import SplatfactoModelConfig

from regsplatfacto import losses
from regsplatfacto.fused import FusedSSIM
from regsplatfacto.graphs import GraphCache
from regsplatfacto.raster import rasterization, render_expected_depth
from regsplatfacto.sync_free import PSNR
from regsplatfacto.upstream import SplatfactoBase, SyncFreeDefaultStrategy
from splatmap.lidar import LidarCloud


@dataclass
class RegSplatfactoModelConfig(SplatfactoModelConfig):
    """splatfacto's settings plus the geometric supervision; all overridable from `ns-train`."""

    _target: type = field(default_factory=lambda: RegSplatfactoModel)
    background_color: Literal["random", "black", "white"] = "black"
    """Black: the sky of the planetary-analog worlds is black, and a random background would make
    Gaussians paint it (floaters)."""
    output_depth_during_training: bool = True
    lidar_init: bool = True
    """Seed Gaussians from the submap's LiDAR cloud (coloured from the keyframes); otherwise
    `num_random` Gaussians uniform in the scene box."""
    depth_loss_weight: float = 0.05
    """lambda_MVSD: MVS depth L1 over valid pixels (0 disables; > 0 needs depth priors)."""
    normal_loss_weight: float = 0.1
    """lambda_MVSN: 1 - cosine between normals of the rendered depth and MVS normals (0 disables)."""
    chamfer_weight: float = 5e-5
    """lambda_Ch after the ramp (0 disables)."""
    chamfer_start: int = 2000
    """Step at which the Chamfer weight starts its linear ramp from 0."""
    chamfer_end: int = 8000
    """Step at which the Chamfer weight reaches `chamfer_weight`."""
    completeness_weight: float = 1.0
    """lambda_comp: weight of LiDAR→rendered completeness against rendered→LiDAR accuracy."""
    chamfer_reduction: Literal["sum", "mean"] = "sum"
    """Sum over the sampled points (with 4096 samples lambda_Ch = 5e-5 weighs 1 m of mean distance
    like 0.2 of photometric loss) or mean (then lambda_Ch = 5e-5 makes the term ~1e-3 of the
    photometric loss: no measurable effect)."""
    chamfer_samples: int = 4096
    """Rendered points and in-view LiDAR points sampled per step for the Chamfer terms."""
    min_accumulation: float = 0.5
    """Rendered pixels below this opacity take no part in the geometric losses."""
    densify_gradient: Literal["total", "photometric"] = "total"
    """Screen-space gradient that drives densification. "total": one RGB+ED pass, every loss feeds
    the statistic (the paper's reference code). "photometric": the colour pass's alone; depth is
    rendered in a second pass over the same projection (`raster.render_expected_depth`), so the
    geometric losses still move every Gaussian but add none. Measured (docs/results.md, "Training options"): on
    the CPU no faster and slightly worse at 300 steps; on a GPU the second pass's backward costs
    2-7 ms per step more than it saves, so "total" stays the default."""
    max_gaussians: int = 0
    """Gaussian budget: densification stops growing the count past it, keeping the candidates of
    largest screen-space gradient (`SyncFreeDefaultStrategy.max_gaussians`); 0: no budget, as the
    paper."""
    cuda_graphs: bool = True
    """On a GPU, capture the geometric losses (forward and backward) in CUDA graphs, one per
    resolution of the schedule and set of active terms (regsplatfacto/graphs.py): the same numbers
    without the host launching their ~400 kernels at every step."""
    rasterizer: Literal["auto", "gsplat", "torch"] = "auto"
    """auto: gsplat's CUDA kernels for CUDA tensors, the pure-PyTorch reference otherwise."""
    metric_scale: bool = True
    """Scale splatfacto's absolute thresholds (densify/cull size) and the means learning rate by the
    submap's size (1.1 x the largest camera distance from their mean), as gsplat's own trainer does;
    splatfacto assumes poses normalised to [-1, 1]."""


class RegSplatfactoModel(SplatfactoBase):
    config: RegSplatfactoModelConfig

    def populate_modules(self):
        meta = self.kwargs.get("metadata", {})
        cfg = self.config
        submap = meta.get("submap", "the submap")
        for weight, key, what in (
            (cfg.depth_loss_weight, "depth_filenames", "depth"),
            (cfg.normal_loss_weight, "normal_filenames", "normal"),
        ):
            if weight > 0 and meta.get(key) is None:
                raise ValueError(
                    f"{submap}: this variant needs MVS {what} priors ({what}_file_path in "
                    "transforms.json), and the submap has none; run `reloc-mvs` first or use a "
                    "variant without MVS supervision"
                )
        if cfg.chamfer_weight > 0 and "lidar_xyz" not in meta:
            raise ValueError(f"{submap}: the Chamfer loss needs the LiDAR cloud (metric-submap dataparser)")
        if (
            max(cfg.depth_loss_weight, cfg.normal_loss_weight, cfg.chamfer_weight) > 0
            and not cfg.output_depth_during_training
        ):
            raise ValueError(
                "the MVS and Chamfer losses need the rendered depth: set "
                "--pipeline.model.output-depth-during-training True or turn those losses off"
            )
        if cfg.lidar_init and self.seed_points is not None:
            xyz, colours = self.seed_points
        else:
            lo, hi = self.scene_box.aabb
            xyz, colours = lo + (hi - lo) * torch.rand(cfg.num_random, 3), None
        self.populate_splatfacto(xyz, colours)

        self.lidar = LidarCloud(meta["lidar_xyz"]) if "lidar_xyz" in meta else None
        # The same densification and metrics, without making every training step wait for the GPU,
        # and the same SSIM in fewer kernel launches.
        self.strategy = SyncFreeDefaultStrategy.from_strategy(self.strategy, max_gaussians=cfg.max_gaussians)
        self.psnr = PSNR()
        self.ssim = FusedSSIM(data_range=1.0)
        self.scene_scale = 1.0
        if cfg.metric_scale and meta.get("camera_centres") is not None:
            c = meta["camera_centres"]
            self.scene_scale = max(1.0, 1.1 * float((c - c.mean(0)).norm(dim=-1).max()))
        self.strategy_state = self.strategy.initialize_state(scene_scale=self.scene_scale)
        self._view = None
        self.loss_graphs = GraphCache(enabled=cfg.cuda_graphs)

    def step_cb(self, optimizers, step):
        super().step_cb(optimizers, step)
        if self.config.metric_scale and "means" in optimizers.optimizers:
            # Idempotent (also after resuming): the base lr from the config, times the scene scale.
            base = optimizers.config["means"]["optimizer"].lr * self.scene_scale
            scheduler = optimizers.schedulers.get("means")
            if scheduler is not None:
                scheduler.base_lrs = [base for _ in scheduler.base_lrs]
            if step == 0 or scheduler is None:
                for group in optimizers.optimizers["means"].param_groups:
                    group["lr"] = base

    def render(
        self,
        crop: torch.Tensor | slice,
        colors: torch.Tensor,
        sh_degree: int | None,
        viewmat: torch.Tensor,
        K: torch.Tensor,
        width: int,
        height: int,
        with_depth: bool,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Through the device-neutral dispatch, with depth in a pass of its own for the photometric
        densification statistic, and the view kept for the geometric losses."""
        depth_pass = self.training and with_depth and self.config.densify_gradient == "photometric"
        render_mode = "RGB+ED" if with_depth and not depth_pass else "RGB"
        render, alpha, self.info = rasterization(
            means=self.means[crop],
            quats=self.quats[crop],
            scales=torch.exp(self.scales[crop]),
            opacities=torch.sigmoid(self.opacities[crop]).squeeze(-1),
            colors=colors,
            viewmats=viewmat,
            Ks=K,
            width=width,
            height=height,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode=render_mode,
            sh_degree=sh_degree,
            sparse_grad=False,
            absgrad=self.strategy.absgrad,
            rasterize_mode=self.config.rasterize_mode,
            backend=self.config.rasterizer,
        )
        depth = None
        if depth_pass:
            depth, _, self.info["means2d_depth"] = render_expected_depth(self.info, backend=self.config.rasterizer)
        elif render_mode == "RGB+ED":
            depth = render[..., 3:4]
        # The torch rasterizer's pairs serve only the depth pass; self.info lives until the next step.
        self.info.pop("pairs", None)
        if self.training:
            self.strategy.step_pre_backward(
                self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info
            )
            self._view = (K[0], viewmat[0])  # intrinsics at this resolution, w2c (OpenCV)
        return render[..., :3], alpha, depth

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> dict[str, torch.Tensor]:
        loss = super().get_loss_dict(outputs, batch, metrics_dict)
        if not self.training or self._view is None:
            return loss
        with torch.profiler.record_function("regsplatfacto.geometric_losses"):  # a named range in profiles
            loss.update(self._geometric_losses(outputs, batch))
        return loss

    def _geometric_losses(self, outputs, batch) -> dict[str, torch.Tensor]:
        """This step's MVS and Chamfer terms (`losses.geometric_losses`), through a CUDA graph on a GPU."""
        cfg = self.config
        K, w2c = self._view
        weight = losses.chamfer_weight(self.step, cfg.chamfer_start, cfg.chamfer_end, cfg.chamfer_weight)
        terms = losses.GeometricTerms(
            depth_weight=cfg.depth_loss_weight,
            normal_weight=cfg.normal_loss_weight,
            chamfer=weight > 0,
            factor=self.downscale_factor(),
            chamfer_samples=cfg.chamfer_samples,
            chamfer_reduction=cfg.chamfer_reduction,
            completeness_weight=cfg.completeness_weight,
        )
        if not terms.names:
            return {}
        priors = [
            batch[key].to(self.device)
            for key, on in (("depth_prior", terms.depth_weight > 0), ("normal_prior", terms.normal_weight > 0))
            if on
        ]
        covered = outputs["accumulation"].detach() > cfg.min_accumulation
        values = self.loss_graphs(
            terms,
            functools.partial(losses.geometric_losses, terms, self.lidar),
            outputs["depth"],
            covered,
            K,
            w2c,
            *priors,
        )
        loss = dict(zip(terms.names, values, strict=True))
        if "lidar_chamfer" in loss:
            loss["lidar_chamfer"] = weight * loss["lidar_chamfer"]
        return loss

    def get_metrics_dict(self, outputs, batch) -> dict[str, torch.Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        metrics["scene_scale"] = torch.tensor(self.scene_scale)
        return metrics
