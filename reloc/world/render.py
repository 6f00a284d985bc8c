"""CPU ray casting of the terrain with open3d's RaycastingScene: camera images with lunar-Lambert
shading, cast shadows and sensor noise, and exact z-depth.

Frames: world x east, y north, z up (metres); cameras are given as camera-to-world in OpenCV axes.
Pixel (col j, row i) samples the ray through its centre (j + 0.5, i + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from reloc.world.albedo import Albedo
from reloc.world.terrain import HeightField


@dataclass(frozen=True)
class SunConfig:
    elevation_deg: float = 25.0  # low sun: 5-30 degrees
    azimuth_deg: float = 200.0  # compass azimuth of the sun (0 = north, 90 = east)

    def direction(self) -> np.ndarray:
        """Unit vector towards the sun in world axes (x east, y north, z up)."""
        el, az = np.radians(self.elevation_deg), np.radians(self.azimuth_deg)
        return np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])


@dataclass(frozen=True)
class CameraModelConfig:
    """Photometry and sensor of the synthetic camera."""

    lunar_lambert_l: float = 0.5  # McEwen's L: 0 Lambert, 1 Lommel-Seeliger
    ambient: float = 0.04  # fraction of direct sunlight reaching shadows (sky and terrain bounce)
    # Fixed exposure: linear brightness of mean-albedo ground lit at 60 deg incidence, seen at 45 deg.
    exposure: float = 0.3
    gamma: float = 2.2
    blur_px: float = 0.5  # optical point-spread, std-dev in pixels
    read_noise_dn: float = 1.5  # Gaussian read noise, 8-bit digital numbers
    shot_noise_gain: float = 0.05  # shot-noise variance per DN of signal
    sky_dn: float = 0.0  # airless black sky
    shadow_offset: float = 0.03  # metres along the normal before casting the shadow ray
    rock_albedo_gain: float = 1.3  # boulders are brighter than the regolith around them


def _grid_mesh(z: np.ndarray, dx: float, x0: float, y0: float, skip: np.ndarray | None = None):
    """Vertices `[R*C, 3]` and triangles (two per cell, minus cells where `skip [R-1, C-1]`) of a height grid."""
    rows, cols = z.shape
    gx, gy = np.meshgrid(x0 + np.arange(cols) * dx, y0 + np.arange(rows) * dx)
    verts = np.stack([gx.ravel(), gy.ravel(), z.ravel()], -1)
    idx = np.arange(rows * cols).reshape(rows, cols)
    keep = np.ones((rows - 1, cols - 1), bool) if skip is None else ~skip
    a, b, c, d = (v[keep] for v in (idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]))
    return verts, np.concatenate([np.stack([a, b, c], -1), np.stack([b, d, c], -1)])


class TerrainScene:
    """The terrain as a watertight triangle mesh in an open3d ray-casting scene.

    Inside `core` (x_min, x_max, y_min, y_max; where the rover drives and looks closely) the mesh
    has the height field's full resolution; outside it, every `coarse`-th post, so that views reach
    the horizon without millions of distant triangles. The fine border is bent onto the coarse
    edges, so no crack opens between the two. Shading always uses the full-resolution normals.
    """

    def __init__(
        self,
        terrain: HeightField,
        core: tuple[float, float, float, float] | None = None,
        coarse: int = 4,
        rocks: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        self.terrain = terrain
        z, dx = terrain.z.astype(np.float64), terrain.dx
        rows, cols = z.shape
        if core is None:
            verts, tris = _grid_mesh(z, dx, terrain.x0, terrain.y0)
        else:
            # Core bounds snapped outwards to coarse posts.
            c0 = max(0, int(np.floor((core[0] - terrain.x0) / dx / coarse)) * coarse)
            c1 = min((cols - 1) // coarse * coarse, int(np.ceil((core[1] - terrain.x0) / dx / coarse)) * coarse)
            r0 = max(0, int(np.floor((core[2] - terrain.y0) / dx / coarse)) * coarse)
            r1 = min((rows - 1) // coarse * coarse, int(np.ceil((core[3] - terrain.y0) / dx / coarse)) * coarse)
            zc = z[: (rows - 1) // coarse * coarse + 1 : coarse, : (cols - 1) // coarse * coarse + 1 : coarse]
            skip = np.zeros((zc.shape[0] - 1, zc.shape[1] - 1), bool)
            skip[r0 // coarse : r1 // coarse, c0 // coarse : c1 // coarse] = True
            v_coarse, t_coarse = _grid_mesh(zc, dx * coarse, terrain.x0, terrain.y0, skip)
            zf = z[r0 : r1 + 1, c0 : c1 + 1].copy()
            # Border posts between two coarse posts take the coarse edge's linear height.
            for r in (0, -1):
                zf[r] = np.interp(np.arange(zf.shape[1]), np.arange(0, zf.shape[1], coarse), zf[r, ::coarse])
            for c in (0, -1):
                zf[:, c] = np.interp(np.arange(zf.shape[0]), np.arange(0, zf.shape[0], coarse), zf[::coarse, c])
            v_fine, t_fine = _grid_mesh(zf, dx, terrain.x0 + c0 * dx, terrain.y0 + r0 * dx)
            verts = np.concatenate([v_coarse, v_fine])
            tris = np.concatenate([t_coarse, t_fine + len(v_coarse)])
        self.n_triangles = len(tris)
        # open3d on first use, not at import: this module's configs reach stages that never cast a
        # ray (training on a GPU node, where open3d is not installed), and its import takes seconds.
        import open3d as o3d

        self._tensor = o3d.core.Tensor
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
        self.rock_id = None
        if rocks is not None and len(rocks[1]):
            self.rock_id = self.scene.add_triangles(
                o3d.core.Tensor(rocks[0].astype(np.float32)), o3d.core.Tensor(rocks[1].astype(np.uint32))
            )
            self.n_triangles += len(rocks[1])
        gy_, gx_ = np.gradient(z, dx)
        normals = np.stack([-gx_, -gy_, np.ones_like(gx_)], -1)
        self._normals = (normals / np.linalg.norm(normals, axis=-1, keepdims=True)).astype(np.float32)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter `t [M]` of the first hit (`origin + t * dir`), inf on a miss."""
        return self._cast(origins, dirs)["t_hit"].numpy()

    def cast_shaded(
        self, origins: np.ndarray, dirs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`(t [M], hit [M] bool, normals [H, 3] at the hits, facing the ray, rock [H] bool)`:
        terrain hits take the smooth height-field normal, rock hits their face normal."""
        ans = self._cast(origins, dirs)
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        p = origins[hit] + dirs[hit] * t[hit, None]
        n = self.normals_at(p[:, 0], p[:, 1])
        rock = np.zeros(len(p), bool)
        if self.rock_id is not None:
            rock = ans["geometry_ids"].numpy()[hit] == self.rock_id
            face = ans["primitive_normals"].numpy()[hit][rock].astype(np.float64)
            flip = np.einsum("ij,ij->i", face, dirs[hit][rock]) > 0
            face[flip] *= -1.0
            n[rock] = face
        return t, hit, n, rock

    def _cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        rays = np.concatenate([origins, dirs], -1).astype(np.float32)
        return self.scene.cast_rays(self._tensor(rays))

    def occluded(self, points: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Whether the ray from each point `[M, 3]` along `direction [3]` hits the terrain."""
        rays = np.concatenate([points, np.broadcast_to(direction, points.shape)], -1).astype(np.float32)
        return self.scene.test_occlusions(self._tensor(rays)).numpy().astype(bool)

    def normals_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Smooth surface normals `[M, 3]` (bilinear in the DEM gradient field)."""
        t = self.terrain
        coords = [(y - t.y0) / t.dx, (x - t.x0) / t.dx]
        n = np.stack(
            [ndimage.map_coordinates(self._normals[..., k], coords, order=1, mode="nearest") for k in range(3)], -1
        )
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def pixel_rays(c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Origins and directions `[H*W, 3]` (world) through pixel centres; directions have camera
    z = 1, so the hit parameter t is the z-depth."""
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1], np.ones_like(jj)], -1).reshape(-1, 3)
    dirs = d_cam @ c2w_cv[:3, :3].T
    return np.broadcast_to(c2w_cv[:3, 3], dirs.shape), dirs


def lunar_lambert(cos_i: np.ndarray, cos_e: np.ndarray, L: float) -> np.ndarray:
    """McEwen's lunar-Lambert reflectance factor (without albedo), zero where the sun is below the surface."""
    cos_i = np.clip(cos_i, 0.0, None)
    cos_e = np.clip(cos_e, 1e-3, None)
    return (1.0 - L) * cos_i + 2.0 * L * cos_i / (cos_i + cos_e)


def render_camera(
    scene: TerrainScene,
    albedo: Albedo,
    sun: SunConfig,
    cam: CameraModelConfig,
    c2w_cv: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one frame: `(image [H, W] uint8, z-depth [H, W] float32 metres, 0 where no terrain)`."""
    origins, dirs = pixel_rays(c2w_cv, K, width, height)
    t, hit, n, rock = scene.cast_shaded(origins, dirs)
    depth = np.where(hit, t, 0.0).astype(np.float32).reshape(height, width)

    s = sun.direction()
    p = origins[hit] + dirs[hit] * t[hit, None]
    ray_len = np.linalg.norm(dirs[hit], axis=-1)
    view = -dirs[hit] / ray_len[:, None]
    cos_i, cos_e = n @ s, np.einsum("ij,ij->i", n, view)
    lit = ~scene.occluded(p + cam.shadow_offset * n, s) & (cos_i > 0)
    # Ground footprint of one pixel (metres), for the albedo's mip level.
    footprint = t[hit] * ray_len / K[0, 0] / np.clip(cos_e, 0.2, None)
    a = albedo(p[:, 0], p[:, 1], footprint) * np.where(rock, cam.rock_albedo_gain, 1.0)
    reference = float(lunar_lambert(np.array(0.5), np.array(np.sqrt(0.5)), cam.lunar_lambert_l))
    gain = cam.exposure / (albedo.cfg.mean_albedo * reference)
    radiance = a * (lunar_lambert(cos_i, cos_e, cam.lunar_lambert_l) * lit + cam.ambient * reference)

    linear = np.full(height * width, (cam.sky_dn / 255.0) ** cam.gamma)
    linear[hit] = gain * radiance
    linear = ndimage.gaussian_filter(linear.reshape(height, width), cam.blur_px, mode="nearest")
    dn = 255.0 * np.clip(linear, 0.0, 1.0) ** (1.0 / cam.gamma)
    noise = rng.standard_normal(dn.shape) * np.sqrt(cam.read_noise_dn**2 + cam.shot_noise_gain * dn)
    image = np.clip(np.round(dn + noise), 0, 255).astype(np.uint8)
    return image, depth
