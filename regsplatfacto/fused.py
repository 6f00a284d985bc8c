"""Fused stand-ins for pieces of splatfacto's training step: the same numbers in fewer kernel launches.

On a GPU the training step is host-bound (a photometric step profiled on an H200
keeps it busy ~5 of its ~15 ms): the host's time per launched op is the cost, so
the step gets faster with fewer ops, not with faster kernels.

- `FusedSSIM`: pytorch_msssim's `SSIM` (as splatfacto builds it) filters its five maps one by one,
  ten grouped convolutions per call; here the five maps are stacked and filtered in two.
- `FusedAdamOptimizerConfig`: nerfstudio's Adam config with `fused=True` (torch's one-kernel Adam on
  CUDA and CPU) instead of the default multi-tensor path of six kernels per parameter.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from torch import Tensor


class FusedSSIM(torch.nn.Module):
    """Mean SSIM of two image batches `[B, C, H, W]` in `[0, data_range]`: pytorch_msssim's
    `SSIM(data_range, size_average=True, channel=C)` (11-tap Gaussian window, sigma 1.5, valid
    convolution, K = (0.01, 0.03)), with the five filtered maps computed in one stacked pass."""

    def __init__(
        self, data_range: float = 1.0, win_size: int = 11, win_sigma: float = 1.5, k: tuple[float, float] = (0.01, 0.03)
    ):
        super().__init__()
        coords = torch.arange(win_size, dtype=torch.float) - win_size // 2
        g = torch.exp(-(coords**2) / (2 * win_sigma**2))
        self.register_buffer("win", (g / g.sum()).reshape(1, 1, 1, win_size), persistent=False)
        self.c1, self.c2 = (k[0] * data_range) ** 2, (k[1] * data_range) ** 2

    def _filter(self, x: Tensor) -> Tensor:
        """Separable Gaussian filter of each channel of `x [B, C, H, W]` (valid: shrinks by win - 1);
        an axis shorter than the window is left unfiltered, as pytorch_msssim does."""
        c, w = x.shape[1], self.win.to(x.dtype)
        if x.shape[2] >= w.shape[-1]:
            x = F.conv2d(x, w.transpose(2, 3).expand(c, 1, -1, 1), groups=c)
        if x.shape[3] >= w.shape[-1]:
            x = F.conv2d(x, w.expand(c, 1, 1, -1), groups=c)
        return x

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        if x.shape != y.shape or x.dim() != 4:
            raise ValueError(
                f"SSIM needs two [B, C, H, W] batches of one shape, got {tuple(x.shape)} and {tuple(y.shape)}"
            )
        mu_x, mu_y, xx, yy, xy = self._filter(torch.cat([x, y, x * x, y * y, x * y], dim=1)).chunk(5, dim=1)
        mu_xx, mu_yy, mu_xy = mu_x.pow(2), mu_y.pow(2), mu_x * mu_y
        cs = (2 * (xy - mu_xy) + self.c2) / ((xx - mu_xx) + (yy - mu_yy) + self.c2)
        ssim_map = ((2 * mu_xy + self.c1) / (mu_xx + mu_yy + self.c1)) * cs
        return torch.flatten(ssim_map, 2).mean(-1).mean()


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """nerfstudio's `AdamOptimizerConfig` building torch's fused Adam (same update, one kernel)."""

    fused: bool | None = True
    """True: torch's fused implementation; None: torch's default (multi-tensor on CUDA)."""
