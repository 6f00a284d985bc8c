"""The world's terrain drawn by the generator's own renderer from any camera: the ideal map, for
testing and benchmarking what works on renders (render-and-compare refinement) without a trained
model's blur in the way. Boulders are left out (they are placed along the driven paths); the ground
is the world's exactly. Frames: world frame in metres, cameras `c2w_cv` in OpenCV axes."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from reloc.world.albedo import Albedo
from reloc.world.config import WorldConfig
from reloc.world.generate import build_terrain, world_rngs
from reloc.world.render import TerrainScene, render_camera
from splatmap.camera import c2w_cv_from_gl

TerrainRenderer = Callable[..., tuple[np.ndarray, np.ndarray]]
"""`(c2w_cv [4, 4], K [3, 3], width, height, seed=0) -> (rgb [H, W, 3] uint8, depth [H, W] float64)`:
z-depth in metres, 0 where no terrain; `seed` draws the sensor noise."""


def terrain_renderer(cfg: WorldConfig, centre_xy: np.ndarray, radius: float = 60.0) -> TerrainRenderer:
    """The terrain of world `cfg`, meshed at full resolution within `radius` metres of `centre_xy`
    (world x, y) and coarser beyond, rendered with the world's sun, albedo and camera model."""
    terrain = build_terrain(cfg, world_rngs(cfg)["detail"])[0]
    x, y = np.asarray(centre_xy, np.float64)
    scene = TerrainScene(terrain, core=(x - radius, x + radius, y - radius, y + radius), coarse=cfg.coarse)
    albedo = Albedo(cfg.albedo)

    def render(c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int, seed: int = 0):
        gray, depth = render_camera(
            scene,
            albedo,
            cfg.sun,
            cfg.camera,
            np.asarray(c2w_cv, np.float64),
            K,
            width,
            height,
            np.random.default_rng(seed),
        )
        return np.repeat(gray[..., None], 3, -1), depth.astype(np.float64)

    return render


def keyframe_in_world(
    world: Path,
    submap: int = 0,
    frame: int | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """`(c2w_cv [4, 4] camera-to-world, K [3, 3], (width, height))` of keyframe `frame` (default:
    the middle one) of the `submap`-th submap of a generated world."""
    entry = json.loads((Path(world) / "map.json").read_text())["submaps"][submap]
    meta = json.loads((Path(world) / entry["name"] / "transforms.json").read_text())
    f = meta["frames"][len(meta["frames"]) // 2 if frame is None else frame]
    c2w = np.asarray(entry["T_world_submap"]) @ c2w_cv_from_gl(np.asarray(f["transform_matrix"]))
    K = np.array([[meta["fl_x"], 0.0, meta["cx"]], [0.0, meta["fl_y"], meta["cy"]], [0.0, 0.0, 1.0]])
    return c2w, K, (int(meta["w"]), int(meta["h"]))
