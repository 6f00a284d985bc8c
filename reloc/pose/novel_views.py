"""Training views rendered from the Gaussians away from the keyframe trajectory, for 6DGS (opt-in).

A module trained on the keyframes alone places every query among the keyframes: on `small` and
`s3li`, estimates for queries metres off the trajectory land within a few metres of a keyframe
centre. The map can render any pose, so views can be added whose cameras are moved sideways (in
the submap frame's horizontal plane), kept at their keyframe's height above the ground, moved a
little up or down, and turned about the vertical, each starting from a random keyframe. A pose
over unmapped ground, or whose render covers less of the image than the less-covered keyframes'
renders do (the camera looks past the reconstructed area; the sky, empty in both, counts the
same), is drawn again. The sky renders black, as regsplatfacto's default background.

Measured (docs/results.md, "6DGS: training on views rendered away from the trajectory"): small
gains on queries near the trajectory, none far from it, and worse training views; so the default
is keyframes only.

Frames: submap frame in metres; cameras in OpenCV axes, `c2w_cv` camera-to-submap; pixel centres
at +0.5. Distances are fractions of the keyframes' extent (`frame_normalisation`'s scale), so one
setting serves submaps of any size.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from regsplatfacto.raster import rasterization
from reloc.pose.scene import GaussianScene
from splatmap.camera import project, w2c_cv_from_c2w_cv


@dataclass(frozen=True)
class NovelViewConfig:
    count: int = 0
    """Rendered views added to the keyframes (0: keyframes only, as the paper trains)."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The submap frame's up direction (against gravity): +z in the synthetic worlds and in
    gravity-aligned odometry frames. Not estimated from the keyframes: their mean y axis leans with
    the camera's pitch and their x axes with the terrain's roll (13-22 degrees off on `small` and
    `s3li`), and turning about a leaning axis rolls the rendered horizon."""
    max_offset: float = 0.5
    """Largest sideways move of a camera from its keyframe, as a fraction of the keyframes' extent
    (uniform over a disc in the horizontal plane)."""
    max_height: float = 0.03
    """Largest move along the vertical, as a fraction of the extent (ground robots stay low)."""
    max_yaw_deg: float = 180.0
    """Turn about the vertical, uniform in +-this (180: any heading, reverse passes included)."""
    max_pitch_deg: float = 5.0
    """Tilt about the camera's x axis, uniform in +-this."""
    min_coverage: float = 0.25
    """A render is kept when its share of pixels with opacity above 0.5 reaches this quantile of
    the keyframe renders' shares (the sky makes the keyframes' own shares vary, 0.3-0.8 on `small`)."""
    render_short_side: int = 256
    """Renders are made at this short side (at most the keyframes'), then resized to the keyframe
    size (the backbone works at ~256 px: a full-size render would be thrown away)."""
    ground_radius: float = 0.1
    """A pose is drawn again when the Gaussians under it are not within this fraction of the extent
    (horizontally): the ground there is not mapped."""
    max_tries: int = 20
    """Poses drawn per wanted view before giving up on the rest."""
    seed: int = 0

    def __post_init__(self):
        if self.count < 0 or self.max_tries < 1:
            raise ValueError(
                f"NovelViewConfig: count must be >= 0 and max_tries >= 1, got {self.count}, {self.max_tries}"
            )
        if not 0.0 <= self.min_coverage <= 1.0:
            raise ValueError(f"NovelViewConfig.min_coverage is a quantile in [0, 1], got {self.min_coverage}")
        if len(self.up) != 3 or not math.isfinite(sum(self.up)) or math.hypot(*self.up) < 1e-6:
            raise ValueError(f"NovelViewConfig.up must be a finite nonzero 3-vector, got {self.up}")

    def to_dict(self) -> dict:
        return asdict(self)


def _axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """Rotation matrices `[V, 3, 3]` about unit `axis [V, 3]` by `angle [V]` radians (Rodrigues)."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(-1, 3, 3)
    s, c = angle.sin()[:, None, None], angle.cos()[:, None, None]
    return torch.eye(3, dtype=axis.dtype) + s * k + (1 - c) * (k @ k)


class GroundHeight:
    """The terrain height under horizontal positions: the median height of the `k` nearest
    Gaussians (opacity above 0.5) in the horizontal plane, NaN where they are not all within `radius`
    (no map there)."""

    def __init__(self, scene: GaussianScene, up: Tensor, radius: float, k: int = 16):
        from scipy.spatial import cKDTree

        self.up, self.k, self.radius = up, k, radius
        helper = torch.tensor([1.0, 0, 0], dtype=torch.float64)
        if abs(float(up[0])) > 0.9:
            helper = torch.tensor([0, 1.0, 0], dtype=torch.float64)
        self.e1 = F.normalize(torch.linalg.cross(up, helper), dim=0)
        self.e2 = torch.linalg.cross(up, self.e1)
        means = scene.means[scene.opacities > 0.5].double()
        self.height = (means @ up).numpy()
        self.tree = cKDTree(self._plane(means))

    def _plane(self, points: Tensor) -> np.ndarray:
        return torch.stack([points @ self.e1, points @ self.e2], dim=-1).numpy()

    def __call__(self, points: Tensor) -> Tensor:
        """`points [V, 3]` submap frame -> `[V]` height along `up` of the ground under each."""
        dist, idx = self.tree.query(self._plane(points.double()), k=self.k, distance_upper_bound=self.radius)
        covered = np.isfinite(dist).all(axis=1)
        out = np.full(len(points), np.nan)
        out[covered] = np.median(self.height[idx[covered]], axis=1)
        return torch.from_numpy(out)


def sample_poses(
    keyframes_c2w_cv: Tensor,
    ground: GroundHeight,
    extent: float,
    count: int,
    cfg: NovelViewConfig,
    generator: torch.Generator,
) -> tuple[Tensor, Tensor]:
    """`count` camera-to-submap poses `[count, 4, 4]` (OpenCV axes), each a random keyframe of
    `keyframes_c2w_cv [C, 4, 4]` moved sideways and turned about `ground.up` as `cfg` says, at the
    keyframe's height above the ground (terrain following: a sideways move on a slope would
    otherwise bury the camera), and `[count]` bool: the ground under the pose is mapped.
    `extent`: the metres the fractions of `cfg` refer to."""
    kf = keyframes_c2w_cv.double()
    up = ground.up
    pick = torch.randint(len(kf), (count,), generator=generator)
    u = lambda: torch.rand(count, generator=generator, dtype=torch.float64)
    phi, radius = 2 * math.pi * u(), cfg.max_offset * extent * u().sqrt()  # uniform over the disc
    sideways = phi.cos()[:, None] * ground.e1 + phi.sin()[:, None] * ground.e2
    centres = kf[pick, :3, 3] + radius[:, None] * sideways
    lift = ground(centres) - ground(kf[pick, :3, 3]) + (2 * u() - 1) * cfg.max_height * extent
    yaw = _axis_angle(up.expand(count, 3), torch.deg2rad((2 * u() - 1) * cfg.max_yaw_deg))
    R = yaw @ kf[pick, :3, :3]
    pitch = _axis_angle(R[:, :, 0], torch.deg2rad((2 * u() - 1) * cfg.max_pitch_deg))  # about the camera x axis
    out = torch.eye(4, dtype=torch.float64).repeat(count, 1, 1)
    out[:, :3, :3] = pitch @ R
    out[:, :3, 3] = centres + torch.nan_to_num(lift)[:, None] * up
    return out.float(), torch.isfinite(lift)


def _scaled_K(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics of the image resized by (sx, sy): with pixel centres at +0.5, coordinates scale."""
    out = K.clone().float()
    out[0] *= sx
    out[1] *= sy
    return out


def cell_coverage(
    points: Tensor, c2w_cv: Tensor, K: Tensor, width: int, height: int, grid: tuple[int, int] = (12, 16)
) -> Tensor:
    """`[V]`: the share of a `grid` (rows, columns) of image cells that some of `points [P, 3]`
    (submap frame) project into, per camera `c2w_cv [V, 4, 4]` (intrinsics `K`, `width x height`):
    a render's coverage without the render (no occlusion; milliseconds)."""
    rows, cols = grid
    out = []
    for c2w in c2w_cv:
        w2c = w2c_cv_from_c2w_cv(c2w.to(points.dtype))
        inside, u, v, _ = project(points, w2c, K.to(points.dtype), width, height)
        cell = (v[inside] * rows // height) * cols + u[inside] * cols // width
        out.append(torch.zeros(rows * cols, dtype=torch.bool).index_fill_(0, cell, True).float().mean())
    return torch.stack(out)


@torch.no_grad()
def render_rgb(
    scene: GaussianScene, c2w_cv: Tensor, K: Tensor, width: int, height: int, device: str = "cpu"
) -> tuple[Tensor, Tensor]:
    """Renders `([V, height, width, 3]` RGB in [0, 1] on black, `[V, height, width]` opacity) of
    `scene` from `c2w_cv [V, 4, 4]` with intrinsics `K [3, 3]`, one camera at a time (the reference
    rasterizer's memory grows with the cameras). gsplat on CUDA, the torch reference elsewhere."""
    sh_degree = None if scene.sigmoid_colours else scene.sh_degree
    colours = torch.sigmoid(scene.sh[:, 0]) if scene.sigmoid_colours else scene.sh
    args = [t.to(device) for t in (scene.means, scene.quats, scene.scales, scene.opacities, colours)]
    rgbs, alphas = [], []
    for c2w in c2w_cv:
        rgb, alpha, _ = rasterization(
            *args, w2c_cv_from_c2w_cv(c2w.to(device))[None], K.to(device)[None], width, height, sh_degree=sh_degree
        )
        rgbs.append(rgb[0].clamp(0, 1).cpu())
        alphas.append(alpha[0, ..., 0].cpu())
    return torch.stack(rgbs), torch.stack(alphas)


def render_novel_views(
    scene: GaussianScene,
    keyframes_c2w_cv: Tensor,
    K: Tensor,
    width: int,
    height: int,
    extent: float,
    cfg: NovelViewConfig,
    device: str = "cpu",
) -> tuple[np.ndarray, Tensor, int]:
    """Up to `cfg.count` rendered views for keyframes of size `width x height` and intrinsics `K`.

    Returns `(images [V, height, width, 3] uint8, c2w_cv [V, 4, 4], tries)`; V < count only when
    `cfg.max_tries * count` poses gave too few renders that pass `cfg.min_coverage` (the caller
    reports it).
    """
    if cfg.count <= 0:
        return np.zeros((0, height, width, 3), np.uint8), torch.zeros(0, 4, 4), 0
    s = min(1.0, cfg.render_short_side / min(width, height))
    w, h = max(1, round(width * s)), max(1, round(height * s))
    K_small = _scaled_K(K, w / width, h / height)
    opaque = scene.means[scene.opacities > 0.5]
    cells_kf = cell_coverage(opaque, keyframes_c2w_cv, K, width, height).quantile(cfg.min_coverage)
    _, alpha_kf = render_rgb(scene, keyframes_c2w_cv, K_small, w, h, device)
    threshold = (alpha_kf > 0.5).float().mean((1, 2)).quantile(cfg.min_coverage)
    up = F.normalize(torch.tensor(cfg.up, dtype=torch.float64), dim=0)
    ground = GroundHeight(scene, up, radius=cfg.ground_radius * extent)
    gen = torch.Generator().manual_seed(cfg.seed)
    kept_img, kept_pose, kept, tries = [], [], 0, 0
    while kept < cfg.count and tries < cfg.max_tries * cfg.count:
        batch = min(cfg.count - kept, cfg.max_tries * cfg.count - tries)
        poses, mapped = sample_poses(keyframes_c2w_cv, ground, extent, batch, cfg, gen)
        tries += batch
        poses = poses[mapped]
        if not len(poses):
            continue
        # Most poses are rejected here, before any render: too few image cells hold a Gaussian.
        poses = poses[cell_coverage(opaque, poses, K, width, height) >= cells_kf]
        if not len(poses):
            continue
        rgb, alpha = render_rgb(scene, poses, K_small, w, h, device)
        ok = (alpha > 0.5).float().mean((1, 2)) >= threshold
        kept += int(ok.sum())
        if ok.any():
            full = F.interpolate(
                rgb[ok].permute(0, 3, 1, 2), size=(height, width), mode="bilinear", align_corners=False
            )
            kept_img.append((full.permute(0, 2, 3, 1) * 255 + 0.5).clamp(0, 255).to(torch.uint8).numpy())
            kept_pose.append(poses[ok])
    if not kept_pose:
        return np.zeros((0, height, width, 3), np.uint8), torch.zeros(0, 4, 4), tries
    return np.concatenate(kept_img), torch.cat(kept_pose), tries
