"""The ray set of a submap for 6DGS: which Gaussians cast rays, the Ellicell rays they cast, and
which of those rays can meet a camera.

Differences from the published 6DGS code:
- casting Gaussians are chosen by opacity and by how many keyframes see them, with one per voxel
  for spatial coverage (`select_casting_gaussians`), not 1000 uniformly random ones;
- Ellicell cells lie on each Gaussian's own axes and are equal in area (`ellicell`);
- the kNN-normal hemisphere test (whose sign is arbitrary) is replaced by a test against the
  keyframes: a ray is kept when it points within `max_angle_deg` of the direction from its
  origin to a keyframe centre that sees the Gaussian;
- the ray set is built once and saved with the trained module, so training and inference use
  the same rays.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from reloc.pose.ellicell import ellicell_rays, frustum_view_counts, select_casting_gaussians
from reloc.pose.scene import GaussianScene


@dataclass(frozen=True)
class RayConfig:
    cells: int = 50
    """Ellicell cells (rays) per casting Gaussian, before the keyframe-direction test (paper: 50)."""
    max_gaussians: int = 2000
    """Casting Gaussians (paper: 2000 per training iteration; its code: 1000)."""
    min_opacity: float = 0.3
    min_views: int = 2
    """A casting Gaussian lies inside the frustum of at least this many keyframes."""
    max_aspect: float = 10.0
    """Needles (largest / middle scale above this) cast no rays."""
    voxel_fraction: float = 0.01
    """Voxel size for one Gaussian per voxel, as a fraction of the keyframes' extent (0: off)."""
    max_angle_deg: float = 75.0
    """A ray is kept when it points within this angle of some seeing keyframe's centre."""
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


class RaySet(NamedTuple):
    """`N` rays in the submap frame (metres)."""

    origins: Tensor  # [N, 3] cell centres on the Gaussians' 1-sigma surfaces
    directions: Tensor  # [N, 3] unit, outwards (towards where a camera that sees them would be)
    colours: Tensor  # [N, 3] the Gaussian's colour seen from along the ray, in [0, 1]
    gaussian: Tensor  # [N] long, index of the casting Gaussian in the scene
    means: Tensor  # [N, 3] the casting Gaussian's centre (the pixel correspondence of the ray)

    def to(self, device) -> RaySet:
        return RaySet(*(t.to(device) for t in self))


def _seen_by(means: Tensor, c2w_cv: Tensor, K: Tensor, width: int, height: int) -> Tensor:
    """`[P, C]` bool: Gaussian p's mean projects into keyframe c (frustum test, no occlusion)."""
    cols = [frustum_view_counts(means, c2w_cv[c : c + 1], K, width, height) > 0 for c in range(c2w_cv.shape[0])]
    return torch.stack(cols, dim=1)


def cast_rays(
    scene: GaussianScene, c2w_cv: Tensor, K: Tensor, width: int, height: int, config: RayConfig = RayConfig()
) -> RaySet:
    """The ray set of `scene` given its keyframes.

    Args:
        scene: the submap's Gaussians.
        c2w_cv: `[C, 4, 4]` keyframe camera-to-submap poses, OpenCV axes.
        K: `[3, 3]` keyframe intrinsics (pixels, centres at +0.5); width, height: keyframe size.
    Raises:
        ValueError: no Gaussian is eligible, or no ray points towards a keyframe.
    """
    c2w_cv = c2w_cv.to(scene.means.dtype)
    centres = c2w_cv[:, :3, 3]
    counts = frustum_view_counts(scene.means, c2w_cv, K, width, height)
    extent = float((centres - centres.mean(0)).norm(dim=-1).max().clamp_min(1.0))
    voxel = config.voxel_fraction * extent if config.voxel_fraction > 0 else None
    g = torch.Generator().manual_seed(config.seed)
    idx = select_casting_gaussians(
        scene.opacities,
        scene.scales,
        counts,
        means=scene.means,
        quats=scene.quats,
        min_opacity=config.min_opacity,
        min_views=config.min_views,
        max_aspect=config.max_aspect,
        voxel_size=voxel,
        max_count=config.max_gaussians,
        generator=g,
    )
    origins, dirs = ellicell_rays(scene.means[idx], scene.quats[idx], scene.scales[idx], config.cells)  # [P, R, 3]
    seen = _seen_by(scene.means[idx], c2w_cv, K, width, height)  # [P, C]
    to_cam = torch.nn.functional.normalize(centres[None, None] - origins[:, :, None], dim=-1)  # [P, R, C, 3]
    cos = (to_cam * dirs[:, :, None]).sum(-1)  # [P, R, C]
    cos = torch.where(seen[:, None, :], cos, torch.full_like(cos, -2.0))
    keep = cos.amax(-1) >= torch.cos(torch.deg2rad(torch.tensor(config.max_angle_deg))).item()  # [P, R]
    if not bool(keep.any()):
        raise ValueError("no Ellicell ray points towards a keyframe that sees its Gaussian")
    gid = idx[:, None].expand_as(keep)[keep]
    o, d = origins[keep], dirs[keep]
    return RaySet(origins=o, directions=d, colours=scene.colours(gid, -d), gaussian=gid, means=scene.means[gid])


def restrict(rays: RaySet, keep: Tensor | None) -> RaySet:
    """The rays where `keep [N]` (bool or indices) is set."""
    return rays if keep is None else RaySet(*(t[keep] for t in rays))
