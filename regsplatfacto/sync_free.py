"""Sync-free stand-ins for the pieces of splatfacto's training step that make the host wait for the GPU.

A host sync in every step (a data-dependent shape, a tensor read back) stalls the host until the
GPU has caught up, so it cannot queue the rest of the step and the next one meanwhile; on a GPU
the step then costs host time plus GPU time instead of about the larger of the two. Each stand-in
computes the same numbers as the original with fixed shapes:

- `SyncFreeDefaultStrategy` (in regsplatfacto/upstream.py, with the other overrides of upstream
  internals): gsplat 1.4's `DefaultStrategy._update_state` selects the visible
  Gaussians with `torch.where`; here the same sums are masked. When depth was rendered in a pass
  of its own (`raster.render_expected_depth`), that pass's gradient is taken out of the statistic.
  It can also cap the Gaussian count (`max_gaussians`), which bounds the cost of a step.
  Its screen-size rules measure each Gaussian's own footprint (`footprint_radius`), not gsplat's
  radius, which includes the rasterizer's anti-aliasing blur.
- `PSNR`: torchmetrics' `PeakSignalNoiseRatio` (as splatfacto calls it in `get_metrics_dict`)
  syncs its state at every call; here it is one tensor expression.
"""

from __future__ import annotations

import torch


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
