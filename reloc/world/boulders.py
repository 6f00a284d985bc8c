"""Boulders as low-poly rock meshes resting on the terrain (synthetic, seeded, labelled).

A height field cannot hold a 0.5 m rock at a 0.25 m grid (it becomes a spike), so boulders are
separate meshes: subdivided icosahedra, squashed and jittered into rocks, sunk into the ground,
placed around the driven paths but kept clear of the wheel tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from reloc.world.terrain import HeightField
from splatmap.camera import yaw_pitch_roll_matrix


@dataclass(frozen=True)
class BoulderConfig:
    density: float = 0.02  # boulders per m^2 inside the finely meshed core region
    diameter: tuple[float, float] = (0.3, 1.5)  # metres, log-uniform
    height_ratio: tuple[float, float] = (0.35, 0.7)  # height / diameter
    jitter: float = 0.15  # relative radial noise of the rock's vertices
    sink: float = 0.25  # share of the rock's height below the ground
    clearance: float = 1.5  # metres kept free around driven paths


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere mesh: 42 vertices, 80 outward-wound triangles."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_loop(1)
    v = np.asarray(mesh.vertices)
    return v / np.linalg.norm(v, axis=1, keepdims=True), np.asarray(mesh.triangles)


def place_boulders(
    terrain: HeightField,
    region: tuple[float, float, float, float],
    paths_xy: np.ndarray,
    cfg: BoulderConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Rock vertices `[V, 3]` and triangles `[T, 3]` in world coordinates inside `region`
    (x_min, x_max, y_min, y_max), none within `clearance` of `paths_xy [S, 2]`; and their count."""
    x0, x1, y0, y1 = region
    n = rng.poisson(cfg.density * (x1 - x0) * (y1 - y0))
    xy = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], -1)
    d_lo, d_hi = cfg.diameter
    diam = d_lo * (d_hi / d_lo) ** rng.random(n)
    height = diam * rng.uniform(*cfg.height_ratio, n)
    squash = rng.uniform(0.6, 1.0, n)  # second horizontal axis / first
    yaw, tilt_x, tilt_y = rng.uniform(0, 2 * np.pi, n), rng.normal(0, 0.15, n), rng.normal(0, 0.15, n)
    base_v, base_t = _icosphere()
    jitter = 1.0 + cfg.jitter * np.clip(rng.standard_normal((n, len(base_v))), -2.0, 2.0)
    far = cKDTree(paths_xy[:: max(1, len(paths_xy) // 20000)]).query(xy)[0] > cfg.clearance + diam / 2
    xy, diam, height, squash, yaw, tilt_x, tilt_y, jitter = (
        a[far] for a in (xy, diam, height, squash, yaw, tilt_x, tilt_y, jitter)
    )
    radii = np.stack([diam / 2, diam / 2 * squash, height / 2], -1)
    local = base_v[None] * jitter[..., None] * radii[:, None, :]
    rots = (
        np.stack([yaw_pitch_roll_matrix(a, b, c) for a, b, c in zip(yaw, tilt_x, tilt_y, strict=True)])
        if len(xy)
        else np.zeros((0, 3, 3))
    )
    ground = terrain.height_at(xy[:, 0], xy[:, 1])
    centre = np.concatenate([xy, (ground + height / 2 * (1 - 2 * cfg.sink))[:, None]], -1)
    verts = np.einsum("bij,bvj->bvi", rots, local) + centre[:, None, :]
    tris = base_t[None] + (np.arange(len(xy)) * len(base_v))[:, None, None]
    return verts.reshape(-1, 3), tris.reshape(-1, 3), len(xy)
