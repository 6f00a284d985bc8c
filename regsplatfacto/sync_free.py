"""Sync-free stand-ins for the pieces of splatfacto's training step that make the host wait for the GPU.

A host sync in every step (a data-dependent shape, a tensor read back) stalls the host until the
GPU has caught up, so it cannot queue the rest of the step and the next one meanwhile; on a GPU
the step then costs host time plus GPU time instead of about the larger of the two. Each stand-in
computes the same numbers as the original with fixed shapes:

- `SyncFreeDefaultStrategy`: gsplat 1.4's `DefaultStrategy._update_state` selects the visible
  Gaussians with `torch.where`; here the same sums are masked. When depth was rendered in a pass
  of its own (`raster.render_expected_depth`), that pass's gradient is taken out of the statistic.
  It can also cap the Gaussian count (`max_gaussians`), which bounds the cost of a step.
  Its screen-size rules measure each Gaussian's own footprint (`footprint_radius`), not gsplat's
  radius, which includes the rasterizer's anti-aliasing blur.
- `PSNR`: torchmetrics' `PeakSignalNoiseRatio` (as splatfacto calls it in `get_metrics_dict`)
  syncs its state at every call; here it is one tensor expression.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Dict

import torch
from gsplat.strategy import DefaultStrategy

from .raster.projection import EPS2D


@dataclass
class SyncFreeDefaultStrategy(DefaultStrategy):
    """`DefaultStrategy` whose running statistics (screen-space gradient norm, view count and the
    largest normalised 2D radius of every Gaussian) are masked sums rather than index_add over the
    visible set, for unpacked rasterization (`packed=False`, as regsplatfacto renders).

    The radius is the Gaussian's own 3-sigma radius (`footprint_radius`), without the `eps2d` blur
    that gsplat's `radii` include. That blur puts a floor of 2 px under every radius, and gsplat
    splits (before `refine_scale2d_stop_iter`) every Gaussian whose radius exceeds `grow_scale2d`
    (5 %) of the image's long side: at splatfacto's quarter resolution of a 96-px-wide image
    (24 px), that is every Gaussian in view, at every refinement, and the count doubles each time
    however small the Gaussians get (107 k at step 1,000, 1.3 M at step 1,400 on `tiny`).

    If `info` holds `depth_pass_key` (the `means2d_depth` of `raster.render_expected_depth`), the
    statistic takes that pass's retained gradient out of `means2d.grad`, so it measures the colour
    pass alone; `absgrad` needs no correction (the depth pass does not write `means2d.absgrad`)."""

    depth_pass_key: str = "means2d_depth"
    eps2d: float = EPS2D
    """The blur the rasterizer adds to every 2D covariance (gsplat's and `raster.rasterization`'s
    default, which regsplatfacto renders with); the footprint radius leaves it out."""
    max_gaussians: int = 0
    """A budget: at each refinement only the candidates with the largest mean gradient grow
    (duplicate or split) that keep the count within it; 0: no budget (gsplat's behaviour)."""

    @classmethod
    def from_strategy(cls, strategy: DefaultStrategy, **changes) -> "SyncFreeDefaultStrategy":
        return cls(**{f.name: getattr(strategy, f.name) for f in fields(DefaultStrategy)}, **changes)

    @torch.no_grad()
    def _grow_gs(self, params, optimizers, state: Dict[str, Any], step: int):
        if self.max_gaussians > 0:
            self._hold_to_budget(params, state, step)
        return super()._grow_gs(params, optimizers, state, step)

    def _hold_to_budget(self, params, state: Dict[str, Any], step: int) -> None:
        """Clear the running statistics of the growth candidates that would take the count past
        `max_gaussians`, lowest mean gradient first, so that gsplat's `_grow_gs` (which reads them
        and has them reset after the refinement) passes them over. A duplicate adds one Gaussian,
        a split one (two replace one); a Gaussian can be both."""
        grads = state["grad2d"] / state["count"].clamp_min(1)
        high = grads > self.grow_grad2d
        small = torch.exp(params["scales"]).max(dim=-1).values <= self.grow_scale3d * state["scene_scale"]
        split = high & ~small
        if step < self.refine_scale2d_stop_iter:
            split = split | (state["radii"] > self.grow_scale2d)
        cost = (high & small).long() + split.long()  # Gaussians each candidate adds
        order = torch.argsort(torch.where(cost > 0, grads, -1.0), descending=True)
        room = max(self.max_gaussians - len(grads), 0)
        over = order[torch.cumsum(cost[order], 0) > room]
        state["grad2d"][over] = 0.0
        if step < self.refine_scale2d_stop_iter:
            state["radii"][over] = 0.0

    def _update_state(self, params, state: Dict[str, Any], info: Dict[str, Any], packed: bool = False):
        if packed:
            raise NotImplementedError("SyncFreeDefaultStrategy takes the statistics of packed=False rasterization")
        depth_pass = info.get(self.depth_pass_key)
        grad = info[self.key_for_gradient].absgrad if self.absgrad else info[self.key_for_gradient].grad  # [C, N, 2]
        if not self.absgrad and depth_pass is not None and depth_pass.grad is not None:
            grad = grad - depth_pass.grad  # the colour pass's share (gradients of the two passes add up)
        radii = info["radii"]  # [C, N]
        if radii.dim() != 2:
            raise ValueError(f"expected radii [C, N] (gsplat 1.4), got {tuple(radii.shape)}")
        n = len(params["means"])
        for key in ("grad2d", "count") + (("radii",) if self.refine_scale2d_stop_iter > 0 else ()):
            if state[key] is None:
                state[key] = torch.zeros(n, device=grad.device)
        seen = radii > 0  # [C, N]
        # gsplat's normalisation to [-1, 1] screen space, per axis
        norm = torch.hypot(grad[..., 0] * (info["width"] / 2.0 * info["n_cameras"]),
                           grad[..., 1] * (info["height"] / 2.0 * info["n_cameras"]))  # fmt: skip
        state["grad2d"] += (norm * seen).sum(0)
        state["count"] += seen.sum(0)
        if self.refine_scale2d_stop_iter > 0:  # unseen Gaussians count as radius 0: no effect on the max
            own = torch.where(seen, footprint_radius(info["conics"].detach(), self.eps2d), 0.0)
            largest = own.amax(0).to(state["radii"].dtype) / float(max(info["width"], info["height"]))
            torch.maximum(state["radii"], largest, out=state["radii"])


def footprint_radius(conics: torch.Tensor, eps2d: float) -> torch.Tensor:
    """The 3-sigma radius in pixels `[...]` of 2D Gaussians whose blurred covariance `S + eps2d I`
    has the inverse `conics [..., 3]` (upper triangle a, b, c, as gsplat returns it): 3 sqrt of the
    largest eigenvalue of S. Adding `eps2d I` shifts both eigenvalues by `eps2d`, so this is exact;
    it is not rounded up to whole pixels as gsplat's `radii` are. Entries whose conic is singular
    (culled Gaussians, whose conics gsplat leaves unset) give non-finite values: mask them."""
    a, b, c = conics.unbind(-1)
    det = 1.0 / (a * c - b * b)  # the blurred covariance is det * [[c, -b], [-b, a]]
    # its largest eigenvalue, in the form without cancellation between near-equal eigenvalues
    largest = det * (0.5 * (a + c) + torch.hypot(0.5 * (a - c), b))
    return 3.0 * torch.sqrt(torch.clamp(largest - eps2d, min=0.0))


class PSNR(torch.nn.Module):
    """10 log10(1 / MSE) over all elements of two images in [0, 1] (any equal shapes): torchmetrics'
    `PeakSignalNoiseRatio(data_range=1.0)` as splatfacto uses it, returned as a 0-d tensor."""

    def forward(self, preds: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return -10.0 * torch.log10((preds - target).square().mean())
