"""The Gaussians of one trained submap, as plain tensors for pose estimation (submap frame, metres)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from regsplatfacto.raster.sh import sh_to_rgb


@dataclass(frozen=True)
class GaussianScene:
    """Activated Gaussian parameters of a submap, submap frame (metres), no gradient.

    means `[N, 3]`; quats `[N, 4]` wxyz local->submap (any norm); scales `[N, 3]` 1-sigma semi-axes
    (exp of the log-scales); opacities `[N]` in [0, 1] (sigmoid of the logits); sh `[N, K, 3]`
    coefficients (DC first). With `sh_degree = 0` and `sigmoid_colours`, the colour is
    sigmoid(DC), as splatfacto renders when trained without SH.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    sh: Tensor
    sh_degree: int
    sigmoid_colours: bool = False

    def __post_init__(self):
        n = self.means.shape[0]
        shapes = {"means": (n, 3), "quats": (n, 4), "scales": (n, 3), "opacities": (n,)}
        for name, shape in shapes.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"GaussianScene.{name} must be {shape}, got {tuple(getattr(self, name).shape)}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"GaussianScene.sh must be [N, K, 3], got {tuple(self.sh.shape)}")
        if n == 0:
            raise ValueError("GaussianScene has no Gaussians")

    def __len__(self) -> int:
        return self.means.shape[0]

    @classmethod
    def from_model(cls, model) -> GaussianScene:
        """From a nerfstudio `SplatfactoModel` (or `RegSplatfactoModel`): its `gauss_params`."""
        p = {k: v.detach().float().cpu() for k, v in model.gauss_params.items()}
        degree = int(model.config.sh_degree)
        sh = torch.cat([p["features_dc"][:, None, :], p["features_rest"]], dim=1)
        return cls(
            means=p["means"],
            quats=p["quats"],
            scales=p["scales"].exp(),
            opacities=torch.sigmoid(p["opacities"]).reshape(-1),
            sh=sh,
            sh_degree=degree,
            sigmoid_colours=degree == 0,
        )

    @classmethod
    def from_points(cls, xyz: Tensor, rgb: Tensor, opacity: float = 0.9, neighbours: int = 3) -> GaussianScene:
        """Isotropic Gaussians on a coloured point cloud (`xyz [N, 3]` submap frame, `rgb [N, 3]` in
        [0, 1]), sized by the mean distance to their `neighbours` nearest points, as splatfacto seeds
        them: a Gaussian map without training (tests, and a map before its first training run)."""
        from scipy.spatial import cKDTree

        pts = xyz.detach().double().cpu().numpy()
        dist, _ = cKDTree(pts).query(pts, k=neighbours + 1)
        s = torch.from_numpy(dist[:, 1:].mean(1)).float().clamp_min(1e-4)
        n = len(pts)
        sh = ((rgb.float() - 0.5) / 0.28209479177387814)[:, None, :]  # DC coefficient of colour rgb
        return cls(
            means=xyz.float(),
            quats=torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4).clone(),
            scales=s[:, None].expand(n, 3).clone(),
            opacities=torch.full((n,), opacity),
            sh=sh,
            sh_degree=0,
        )

    def colours(self, index: Tensor, view_dirs: Tensor) -> Tensor:
        """RGB `[M, 3]` of Gaussians `index [M]` seen along `view_dirs [M, 3]` (from a camera
        towards the Gaussian), as the rasterizer colours them (no compositing)."""
        if self.sigmoid_colours:
            return torch.sigmoid(self.sh[index, 0])
        return sh_to_rgb(self.sh_degree, view_dirs, self.sh[index]).clamp(0.0, 1.0)
