"""The pose-estimator seam: what every relocalization method returns (`PoseResult`), what it is
given (`QueryImage`, `Candidate`) and what it is (`PoseEstimator`). The registered methods are in
`reloc.pose.estimators`.

Frames: `c2w_cv [4, 4]` is query-camera-to-submap in the candidate submap's frame (metres, OpenCV
axes: x right, y down, z forward); `K` has pixel centres at +0.5.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class PoseResult:
    """One method's answer for one query against one submap.

    `c2w_cv [4, 4]`: the query's camera-to-submap pose, None exactly when the method failed, with
    `failure` saying why. `confidence`: what the method ranks candidate submaps by (0 on failure;
    an unverified estimate's is at most 1, a verified one's above 1). `verified`: the pose was
    checked against the map itself (render-and-compare), not only by the method's own consistency.
    `timings`: milliseconds per part of the estimate. `diagnostics`: the method's evidence, e.g.
    `inliers`, `correspondences` (PnP), `rounds` (render-and-compare: one dict per round, what a
    `reloc-eval` record keeps as `refine`)."""

    c2w_cv: np.ndarray | None
    confidence: float = 0.0
    verified: bool = False
    failure: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if (self.c2w_cv is None) != bool(self.failure):
            raise ValueError(
                f"a PoseResult has a pose or a failure reason, not both nor neither "
                f"(pose: {self.c2w_cv is not None}, failure: {self.failure!r})"
            )

    @property
    def ok(self) -> bool:
        return self.c2w_cv is not None

    @classmethod
    def failed(cls, reason: str, **diagnostics) -> PoseResult:
        return cls(None, failure=reason, diagnostics=diagnostics)


@dataclass(frozen=True)
class QueryImage:
    """The image to localize: `image [H, W, 3]` uint8, pixel intrinsics `K [3, 3]`, its name."""

    name: str
    image: np.ndarray
    K: np.ndarray


class TrainedSubmap(Protocol):
    """What an estimator sees of one trained submap (`reloc.eval.localize.TrainedSubmap`)."""

    run: Path
    """The nerfstudio run's config.yml (its checkpoints and per-run modules lie beside it)."""
    entry: Any
    """Its `splatmap.mapdata.SubmapEntry`: name, folder, `T_world_submap`."""
    pipeline: Any
    """The loaded nerfstudio pipeline."""
    step: int
    """The checkpoint's training step."""
    prepared: dict[Hashable, Any]
    """Estimators' per-submap state (`prepared`), by key."""
    cache_dir: Path | None
    """Where estimators save what they build for this submap (None: kept in memory only)."""
    render_settings: dict
    """What `render` depends on besides the checkpoint (the opacity its depth needs), in the key of
    anything saved from renders: other settings rebuild it."""

    def render(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """`(rgb [height, width, 3] uint8, depth [height, width] z-depth in metres, 0 = untrusted)`
        of the Gaussians from camera-to-submap `c2w_cv` (a `reloc.pose.refine.Renderer`)."""

    def reference(self, frame: str) -> Any:
        """Keyframe `frame` as a read-only `reloc.pose.pnp.Reference`, its depth rendered from the
        Gaussians (the submap keeps the last few: methods share them)."""

    def neighbours(self, count: int) -> list[TrainedSubmap]:
        """The same variant's maps of the `count` submaps before and after this one in the map
        (`splatmap.mapdata.adjacent_submaps`, nearest first), those that have one."""


@dataclass(frozen=True)
class Candidate:
    """A submap retrieval proposed for the query: the trained submap, and the keyframes retrieval
    ranked best for the query in it (`top_frames`, best first; possibly none) and its best one."""

    submap: TrainedSubmap
    top_frames: tuple[str, ...]
    best_frame: str


def prepared(submap: TrainedSubmap, key: Hashable, build: Callable[[], Any]) -> Any:
    """`submap.prepared[key]`, built by `build()` the first time: estimators that share a key (the
    two 6DGS modes, a refined method and its base) share one state, which lives as long as the submap."""
    if key not in submap.prepared:
        submap.prepared[key] = build()
    return submap.prepared[key]


class PoseEstimator(Protocol):
    """A relocalization method: a pose of a query in a candidate submap."""

    config_fields: frozenset[str]
    """The evaluation settings (`reloc.pose.estimators.EstimatorSettings` fields) the method reads."""
    prior_method: str | None
    """The registered method whose result for the same (query, candidate) `estimate` takes as
    `prior` instead of making it (a refined method's base); None: it takes none."""

    def prepare(self, submap: TrainedSubmap) -> Any:
        """The method's state for `submap` (a module, references), built once (`prepared`)."""

    def estimate(self, query: QueryImage, candidate: Candidate, prior: PoseResult | None = None) -> PoseResult:
        """The query's pose in `candidate.submap`. A method that finds none returns a failed result;
        missing inputs (an untrained module) raise."""
