"""The ideal map (`reloc-eval --eval.map ideal`): each submap of a generated world drawn by the
world's own renderer (`reloc.world.terrain_view`) instead of by trained Gaussians. The methods that
match against renders (PnP's keyframe depth, refinement, the novel-view references) then see the
exact terrain, so their recall there is the pose method's ceiling on that world, and the gap to a
trained map's is what the map loses. Boulders are left out of the renders (the terrain renderer
draws the ground only); the queries still show them.

Frames: submap frame in metres, cameras `c2w_cv` camera-to-submap in OpenCV axes (the
`reloc.pose.estimator.TrainedSubmap` interface this implements).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from reloc.pose.pnp import Reference
from reloc.world.config import WorldConfig, world_config
from reloc.world.terrain_view import terrain_renderer
from splatmap.camera import c2w_cv_from_gl
from splatmap.mapdata import SubmapEntry, adjacent_submaps, load_map
from splatmap.submap import load_submap

IDEAL = "ideal"
"""The variant name an ideal map's records carry."""
RADIUS_M = 60.0
"""The terrain is meshed at full resolution this far around the submap's keyframes (coarser beyond):
further than a revisit query sees on the generated worlds' 20-40 m submaps."""


class IdealSubmap:
    """One submap drawn by its world's renderer; the `TrainedSubmap` interface without Gaussians
    (`pipeline` is None, so 6DGS cannot run on it)."""

    pipeline = None
    step = 0
    cache_dir: Path | None = None
    """Nothing is saved: the ideal map renders in milliseconds."""

    def __init__(
        self, entry: SubmapEntry, world: WorldConfig, neighbours: Callable[[int], list[IdealSubmap]] = lambda n: []
    ):
        self.entry, self.run, self.neighbours = entry, entry.path / "transforms.json", neighbours
        self.prepared: dict[Hashable, Any] = {}
        self.render_settings: dict = {}  # the terrain's render has none
        self._keyframes = {kf.name: kf for kf in load_submap(entry.path, check_images=False).keyframes}
        centres = [(entry.T_world_submap @ kf.c2w_gl)[:2, 3] for kf in self._keyframes.values()]
        self._render = terrain_renderer(world, np.mean(centres, axis=0), RADIUS_M)

    def render(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """`(rgb [height, width, 3] uint8, depth [height, width])` of the terrain from camera-to-submap
        `c2w_cv`; z-depth does not depend on the frame, so the world's is the submap's."""
        return self._render(self.entry.T_world_submap @ np.asarray(c2w_cv, np.float64), K, int(width), int(height))

    def reference(self, frame: str) -> Reference:
        """Keyframe `frame`'s image with the terrain's depth at its pose."""
        if frame not in self._keyframes:
            raise KeyError(f"{self.entry.path}: no keyframe {frame!r}")
        kf = self._keyframes[frame]
        K, c2w_cv = kf.intrinsics.K(), c2w_cv_from_gl(kf.c2w_gl)
        image = np.asarray(Image.open(kf.image_path).convert("RGB"))
        _, depth = self.render(c2w_cv, K, image.shape[1], image.shape[0])
        return Reference(image, K, c2w_cv, depth)


class IdealSubmaps:
    """Every submap of a generated world as an `IdealSubmap` (variant `IDEAL`), built on first use;
    the interface of `reloc.eval.localize.TrainedSubmaps`."""

    variants = [IDEAL]

    def __init__(self, map_root: Path):
        self.entries = {e.name: e for e in load_map(map_root)}
        self.world = world_config(map_root)
        self._loaded: dict[str, IdealSubmap] = {}

    def get(self, name: str, variant: str) -> IdealSubmap | None:
        if variant != IDEAL or name not in self.entries:
            return None
        if name not in self._loaded:
            self._loaded[name] = IdealSubmap(self.entries[name], self.world, lambda n: self.neighbours(name, n))
        return self._loaded[name]

    def neighbours(self, name: str, count: int) -> list[IdealSubmap]:
        """The ideal maps of the `count` submaps before and after `name` (`adjacent_submaps`)."""
        return [self.get(n, IDEAL) for n in adjacent_submaps(list(self.entries), name, count)]
