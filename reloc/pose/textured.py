"""Keyframe-textured renders: a submap's map gives the depth seen from any pose, its keyframes the
colour of every pixel (image-based texturing on the map's geometry).

Gaussians trained on one forward pass render revisit viewpoints with their learnt colours, which
are blurred where the keyframes saw the ground far away or at a grazing angle and invented where
they never saw it; a matcher finds little texture in such a render. The geometry is what the
geometric losses make right, and the keyframes hold the texture at the sensor's resolution. So
`TexturedSubmap.render` draws the wrapped submap's depth at the pose, lifts every pixel to the
submap frame, and takes its colour from the keyframes that see that point unoccluded (their own
rendered depth there agrees within `occlusion_rel`), weighting each by how finely it sampled the
surface: `exp(-sharpness * (footprint / finest - 1))`, footprint = the keyframe pixel's size on the
surface (distance / focal length / |cos| of the incidence angle). Pixels no keyframe sees keep the
map's own colour and depth, or are left empty (`unseen="drop"`: only what the keyframes observed is
matched). Depth stays the map's, so PnP on such a render lifts keypoints exactly as on a plain one,
and the better the map's geometry, the more of the render is the true texture. The depth can also
come from the keyframes alone (`geometry="keyframes"`: their rendered depths as meshes, cast from
the view), for maps that are complete only from the keyframes' viewpoints.

Frames: submap frame in metres; cameras `c2w_cv` camera-to-submap in OpenCV axes; `K` with pixel
centres at +0.5 (the `reloc.pose.estimator.TrainedSubmap` interface this wraps and implements).
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from reloc.mvs.backend import scale_intrinsics
from reloc.world.render import pixel_rays
from splatmap.camera import invert_rigid, normals_from_depth, points_from_depth
from splatmap.submap import load_submap

from .estimator import TrainedSubmap, prepared


@dataclass(frozen=True)
class TextureConfig:
    """Which keyframe pixels colour a render, and how they are blended."""

    occlusion_rel: float = 0.05
    """A keyframe sees a point when its own rendered depth at the point's pixel is within this share
    of the point's distance along its axis (a farther surface in front hides it otherwise)."""
    sharpness: float = 8.0
    """Blend weight `exp(-sharpness * (footprint / finest - 1))`: a keyframe that sampled the surface
    12 % coarser than the finest one counts 0.38 of it (0 would average every keyframe that sees
    the point; large values pick the finest alone, with seams between keyframes)."""
    min_cos: float = 0.1
    """Incidence cosines are clamped here (a ray along the surface would have an infinite footprint)."""
    geometry: Literal["render", "keyframes"] = "render"
    """Where a view's depth comes from. render: the wrapped map rendered at the view's pose.
    keyframes: the map's depth at its keyframes' poses (where it was trained to be right), each
    keyframe's depth grid a triangle mesh (`keyframe_mesh`), cast from the view (open3d's
    RaycastingScene): a map that is complete from its keyframes' viewpoints but not from others
    (few, small Gaussians between the LiDAR's scan lines) still gives the view's ground."""
    unseen: Literal["map", "drop"] = "map"
    """Pixels no keyframe sees: map keeps the map's colour and depth there (what its Gaussians
    learnt beyond the keyframes' views); drop leaves them empty (depth 0: no correspondence comes
    from them), so only what the keyframes observed is matched."""
    mesh_stride: int = 1
    """keyframes: every `stride`-th keyframe pixel along each axis is a vertex (2 or 4 for large
    images on a CPU)."""
    mesh_max_step: float = 0.1
    """keyframes: a triangle whose vertices' depths differ by more than this share of the nearest
    is a depth edge (a boulder before the ground), not a surface, and is left out."""
    neighbours: int = 0
    """The keyframes of up to this many submaps before and after the submap in the map (the same
    variant's maps, where trained) colour its renders too (`TexturedSubmap`'s `neighbours`): the
    ground near a submap's ends was often seen closer from the next one."""
    map_downscale: int = 1
    """render: the map is rendered at 1/this of the view's width and height and its depth (and
    colour) upsampled to the view (`upsample_depth`); the keyframes' colours are sampled at the
    view's own resolution. For a map trained at a fraction of its keyframes' resolution (the `cpu`
    profile's `max_train_side`): the render costs that fraction, and holds no less detail."""

    def __post_init__(self):
        if self.map_downscale < 1:
            raise ValueError(f"TextureConfig.map_downscale must be at least 1, got {self.map_downscale}")
        if self.neighbours < 0:
            raise ValueError(f"TextureConfig.neighbours must be at least 0, got {self.neighbours}")


class TexturedSubmap:
    """`submap` with its renders coloured by its keyframes (module docstring); everything else
    (`reference`, `entry`, `run`, …) is `submap`'s. Keyframe images and their rendered depths are
    loaded on first use and kept (`[J, 3, H, W]` and `[J, 1, H, W]` floats on `device`).

    `neighbours`: other submaps of the same map whose keyframes colour the renders too, posed in
    `submap`'s frame through the map's `T_world_submap` (each keyframe's depth rendered by its own
    submap's map): the ground near a submap's ends was often seen closer by the next one's."""

    def __init__(
        self,
        submap: TrainedSubmap,
        cfg: TextureConfig = TextureConfig(),
        device: str = "cpu",
        neighbours: Sequence[TrainedSubmap] = (),
    ):
        self.base, self.cfg, self.device, self.neighbour_maps = submap, cfg, device, tuple(neighbours)
        self.neighbours = submap.neighbours
        self.entry, self.run, self.pipeline, self.step = submap.entry, submap.run, submap.pipeline, submap.step
        self.prepared: dict[Hashable, Any] = {}
        self.cache_dir: Path | None = submap.cache_dir
        self.render_settings = submap.render_settings
        self._keyframes: tuple[torch.Tensor, ...] | None = None
        self._scene = None

    def reference(self, frame: str):
        return self.base.reference(frame)

    def keyframes(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """`(images [J, 3, H, W] in [0, 1], depths [J, 1, H, W], w2c_cv [J, 4, 4], K [J, 3, 3])` of
        every keyframe of the submap and of its `neighbours` (camera-to-submap poses in this
        submap's frame), depth rendered by each keyframe's own map at its pose."""
        if self._keyframes is None:
            dev = self.device
            refs, poses = [], []
            for sub in (self.base, *self.neighbour_maps):
                T_this_sub = invert_rigid(self.entry.T_world_submap) @ sub.entry.T_world_submap
                for kf in load_submap(sub.entry.path, check_images=False).keyframes:
                    refs.append(sub.reference(kf.name))
                    poses.append(T_this_sub @ refs[-1].c2w_cv)
            # A reference image is uint8 or float in [0, 1] (`reloc.pose.pnp.Reference`).
            scale = lambda image: 1 / 255 if np.asarray(image).dtype == np.uint8 else 1.0
            images = torch.stack([torch.as_tensor(np.asarray(r.image, np.float32) * scale(r.image)) for r in refs])
            c2w = torch.as_tensor(np.stack(poses), dtype=torch.float64)
            self._keyframes = (
                images.permute(0, 3, 1, 2).contiguous().to(dev),
                torch.as_tensor(np.stack([r.depth for r in refs]), dtype=torch.float32)[:, None].to(dev),
                torch.linalg.inv(c2w).to(dev),
                torch.as_tensor(np.stack([r.K for r in refs]), dtype=torch.float64).to(dev),
            )
        return self._keyframes

    @torch.no_grad()
    def render(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """`(rgb [height, width, 3] uint8, depth [height, width])` from camera-to-submap `c2w_cv`:
        the wrapped map's depth, the keyframes' colours where they see the surface, the map's
        colour elsewhere."""
        rgb, depth = self.map_render(c2w_cv, K, width, height)
        if self.cfg.geometry == "keyframes":
            depth = self.keyframes_depth(c2w_cv, K, width, height)
        colour, seen = texture(
            torch.as_tensor(np.asarray(depth), dtype=torch.float32),
            np.asarray(K, np.float64),
            np.asarray(c2w_cv, np.float64),
            *self.keyframes(),
            self.cfg,
        )
        out = np.asarray(rgb).copy()
        seen_np = seen.cpu().numpy()
        out[seen_np] = (colour[seen].cpu().numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)
        if self.cfg.unseen == "drop":
            out[~seen_np] = 0
            depth = np.where(seen_np, depth, 0.0)
        return out, depth

    def map_render(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The wrapped map's `(rgb, depth)` at the view, rendered at 1/`map_downscale` of its size
        and upsampled (`upsample_depth`; colour: nearest)."""
        s = self.cfg.map_downscale
        if s == 1:
            return self.base.render(c2w_cv, K, width, height)
        if width % s or height % s:
            raise ValueError(f"TextureConfig.map_downscale {s} does not divide the view's size {width}x{height}")
        K_small = scale_intrinsics(K, (width, height), (width // s, height // s))
        rgb, depth = self.base.render(c2w_cv, K_small, width // s, height // s)
        return np.repeat(np.repeat(np.asarray(rgb), s, 0), s, 1), upsample_depth(np.asarray(depth), s)

    def keyframes_depth(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """`[height, width]` z-depth at camera-to-submap `c2w_cv` from the keyframes' depths
        (`TextureConfig.geometry`): their meshes' first hits, 0 where the rays hit none."""
        if self._scene is None:
            _, depths, w2c, Ks = self.keyframes()
            self._scene = KeyframeMesh(
                depths[:, 0].cpu(), w2c.cpu(), Ks.cpu(), self.cfg.mesh_stride, self.cfg.mesh_max_step
            )
        return self._scene.depth(c2w_cv, K, width, height)


class KeyframeMesh:
    """Keyframes' z-depth grids as one triangle mesh (`keyframe_mesh`; arguments as there), cast
    from any view with open3d's RaycastingScene."""

    def __init__(
        self, depths: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor, stride: int = 1, max_step: float = 0.1
    ):
        import open3d as o3d  # on first use: the GPU image has no open3d, and geometry="render" needs none

        vertices, triangles = keyframe_mesh(depths, w2c, K, stride, max_step)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))

    def depth(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """`[height, width]` float64 z-depth of the mesh's first hits from camera-to-submap
        `c2w_cv` (OpenCV axes, intrinsics `K`), 0 where a ray hits none."""
        import open3d as o3d

        origins, dirs = pixel_rays(np.asarray(c2w_cv, np.float64), np.asarray(K, np.float64), width, height)
        rays = np.concatenate([origins, dirs], -1).astype(np.float32)  # t_hit is the z-depth
        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(height, width)
        return np.where(np.isfinite(t), t, 0.0).astype(np.float64)


def keyframe_mesh(
    depths: torch.Tensor, w2c: torch.Tensor, K: torch.Tensor, stride: int = 1, max_step: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """`(vertices [V, 3] float32 submap frame, triangles [T, 3] uint32)`: each keyframe's z-depth
    grid `depths [J, H, W]` (0 = none; poses `w2c [J, 4, 4]`, intrinsics `K [J, 3, 3]`) as a mesh:
    every `stride`-th pixel lifted by its depth, two triangles per cell of four valid pixels,
    except across depth edges (depths differing by more than `max_step` of the nearest)."""
    vertices, triangles, offset = [], [], 0
    st = stride
    for d, w2c_j, K_j in zip(depths, w2c, K, strict=True):
        d = d[st // 2 :: st, st // 2 :: st].double()
        h, w = d.shape
        K_s = K_j.clone().double()
        K_s[:2] /= st  # the strided grid's pixel centres are the full grid's st // 2 + 0.5 + st * i
        K_s[:2, 2] -= (st // 2 + 0.5) / st - 0.5
        c2w = torch.linalg.inv(w2c_j.double())
        p = points_from_depth(d[..., None], K_s).reshape(-1, 3) @ c2w[:3, :3].T + c2w[:3, 3]
        idx = torch.arange(h * w).reshape(h, w)
        quads = [idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]]
        flat = d.reshape(-1)
        for tri in ((quads[0], quads[1], quads[2]), (quads[1], quads[3], quads[2])):
            t = torch.stack([q.reshape(-1) for q in tri], -1)
            z = flat[t]
            ok = (z > 0).all(-1) & (z.max(-1).values <= (1 + max_step) * z.min(-1).values)
            triangles.append((t[ok] + offset).numpy())
        vertices.append(p.float().numpy())
        offset += h * w
    return np.concatenate(vertices), np.concatenate(triangles).astype(np.uint32)


def upsample_depth(depth: np.ndarray, factor: int, max_step: float = 0.05) -> np.ndarray:
    """`[H * factor, W * factor]` z-depth from `depth [H, W]` (0 = none): bilinear between pixel
    centres on surfaces, the nearest pixel's where an empty pixel is among the four around a
    sample or where the bilinear depth departs from it by more than `max_step` of it (a depth edge:
    a ridge before far terrain is not blended into a surface between them)."""
    d = torch.as_tensor(np.asarray(depth, np.float64))[None, None]
    size = (depth.shape[0] * factor, depth.shape[1] * factor)
    smooth = F.interpolate(d, size=size, mode="bilinear", align_corners=False)
    nearest = F.interpolate(d, size=size, mode="nearest")
    # A sample is bilinear only where every pixel it weighs is valid: there the mask interpolates to 1.
    valid = F.interpolate((d > 0).double(), size=size, mode="bilinear", align_corners=False) > 1 - 1e-9
    surface = valid & ((smooth - nearest).abs() <= max_step * nearest)
    return torch.where(surface, smooth, nearest)[0, 0].numpy()


def textured(submap: TrainedSubmap, cfg: TextureConfig, device: str = "cpu") -> TexturedSubmap:
    """`submap` as a `TexturedSubmap` for `cfg` on `device`, one per submap (estimators share its
    keyframes), coloured also by its `cfg.neighbours` nearest submaps' keyframes (`submap.neighbours`)."""
    build = lambda: TexturedSubmap(submap, cfg, device, submap.neighbours(cfg.neighbours) if cfg.neighbours else ())
    return prepared(submap, ("textured", cfg, device), build)


def texture(
    depth: torch.Tensor,
    K: np.ndarray,
    c2w_cv: np.ndarray,
    images: torch.Tensor,
    depths: torch.Tensor,
    w2c_kf: torch.Tensor,
    K_kf: torch.Tensor,
    cfg: TextureConfig = TextureConfig(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """`(colour [H, W, 3] in [0, 1], seen [H, W] bool)` of a view with z-depth `depth [H, W]`
    (0 = empty), intrinsics `K [3, 3]` and pose `c2w_cv [4, 4]`, from keyframes `images
    [J, 3, h, w]`, their z-depths `depths [J, 1, h, w]`, poses `w2c_kf [J, 4, 4]` and intrinsics
    `K_kf [J, 3, 3]` (module docstring). `seen`: some keyframe sees the pixel's surface point."""
    dev = images.device
    h, w = depth.shape
    if not (depth > 0).any():
        return torch.zeros(h, w, 3, device=dev), torch.zeros(h, w, dtype=torch.bool, device=dev)
    d = depth.to(dev, torch.float64)[..., None]
    Kt = torch.as_tensor(K, dtype=torch.float64, device=dev)
    c2w = torch.as_tensor(c2w_cv, dtype=torch.float64, device=dev)
    normal_cam, has_normal = normals_from_depth(d, Kt)
    valid = (d[..., 0] > 0).reshape(-1)
    pts = (points_from_depth(d, Kt).reshape(-1, 3) @ c2w[:3, :3].T + c2w[:3, 3])[valid]
    # A pixel without a normal (the render's edge) gets the incidence of its own ray.
    normal = (normal_cam.reshape(-1, 3) @ c2w[:3, :3].T)[valid]
    normal = torch.where(has_normal.reshape(-1, 1)[valid], normal, F.normalize(c2w[:3, 3] - pts, dim=-1))

    J, _, kh, kw = images.shape
    footprint = torch.full((J, len(pts)), torch.inf, dtype=torch.float64, device=dev)
    grids = []
    for j in range(J):
        pc = pts @ w2c_kf[j, :3, :3].T + w2c_kf[j, :3, 3]
        z = pc[:, 2]
        u = K_kf[j, 0, 0] * pc[:, 0] / z.clamp_min(1e-6) + K_kf[j, 0, 2]
        v = K_kf[j, 1, 1] * pc[:, 1] / z.clamp_min(1e-6) + K_kf[j, 1, 2]
        grid = torch.stack([2 * u / kw - 1, 2 * v / kh - 1], dim=-1).to(torch.float32)[None, None]
        grids.append(grid)
        inside = (z > 1e-3) & (u >= 0) & (u < kw) & (v >= 0) & (v < kh)
        kf_depth = F.grid_sample(depths[j : j + 1], grid, mode="nearest", align_corners=False)[0, 0, 0]
        visible = inside & (kf_depth > 0) & ((kf_depth - z).abs() <= cfg.occlusion_rel * z)
        centre = torch.linalg.inv(w2c_kf[j])[:3, 3]
        ray = F.normalize(centre - pts, dim=-1)
        cos = (ray * normal).sum(-1).abs().clamp_min(cfg.min_cos)
        size = torch.linalg.norm(centre - pts, dim=-1) / K_kf[j, 0, 0] / cos
        footprint[j] = torch.where(visible, size, torch.inf)
    finest = footprint.min(0).values
    seen = torch.isfinite(finest)
    weight = torch.exp(-cfg.sharpness * (footprint / finest.clamp_min(1e-12) - 1)).nan_to_num(0.0)
    weight = torch.where(torch.isfinite(footprint), weight, 0.0).to(torch.float32)
    colour = torch.zeros(len(pts), 3, dtype=torch.float32, device=dev)
    for j in range(J):
        if weight[j].max() < 1e-4:
            continue
        # Border padding: within half a pixel of the image's edge, the edge pixel (zeros would
        # darken a seam along every keyframe's border, which the matcher takes for an edge).
        sampled = F.grid_sample(
            images[j : j + 1], grids[j], mode="bilinear", padding_mode="border", align_corners=False
        )[0, :, 0].T
        colour += weight[j, :, None] * sampled
    colour /= weight.sum(0).clamp_min(1e-12)[:, None]
    full = torch.zeros(h * w, 3, dtype=torch.float32, device=dev)
    full[valid] = colour
    seen_full = torch.zeros(h * w, dtype=torch.bool, device=dev)
    seen_full[valid] = seen
    return full.reshape(h, w, 3), seen_full.reshape(h, w)
