"""MVS priors for one submap, end to end: source views from the poses, scene bounds from the
LiDAR, raw depth per keyframe from a backend, the multi-view consistency filter, hole filling by
local planes, normals, and the priors written and linked in transforms.json (`reloc.mvs.priors`).

Files (under the submap):
- `mvs/raw/<backend>/<kf>.npy`: the backend's unfiltered depth (the cache a rerun skips);
- `mvs/depth|normal|mask/<kf>`: the priors regsplatfacto reads;
- `mvs/mvs.json`: backend, settings, sources per keyframe, timings, and accuracy against
  ground truth when the submap has `gt_depth_file_path` (synthetic worlds).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from reloc.eval.depth import DepthErrors
from reloc.mvs.backend import MVSBackend, View
from reloc.mvs.bounds import bounds_from_lidar
from reloc.mvs.consistency import ConsistencyConfig, filter_depths
from reloc.mvs.fill import FillConfig, fill_holes
from reloc.mvs.priors import normals_of, write_priors
from reloc.mvs.views import ViewSelectionConfig, select_sources
from splatmap.camera import c2w_cv_from_gl
from splatmap.submap import Keyframe, load_submap, read_lidar


@dataclass(frozen=True)
class MVSPipelineConfig:
    views: ViewSelectionConfig = field(default_factory=ViewSelectionConfig)
    consistency: ConsistencyConfig | None = field(default_factory=ConsistencyConfig)
    """None: keep the backend's depth unfiltered."""
    fill: FillConfig | None = field(default_factory=FillConfig)
    """Hole filling by local planes after the filter (`reloc.mvs.fill`); None: no filling."""
    overwrite: bool = False
    """Recompute raw depths already cached for this backend."""


def _view(kf: Keyframe) -> View:
    with Image.open(kf.image_path) as img:
        rgb = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    return View(kf.name, rgb, kf.intrinsics.K(), c2w_cv_from_gl(kf.c2w_gl))


def run_submap(
    root: Path,
    backend: MVSBackend,
    config: MVSPipelineConfig = MVSPipelineConfig(),
    on_frame: Callable[[str], None] = lambda name: None,
) -> dict:
    """Write MVS priors for every keyframe of the submap at `root`; returns the `mvs.json` summary.
    `on_frame(name)` is called after each keyframe's raw depth (progress bars)."""
    root = Path(root)
    submap = load_submap(root)
    kfs = submap.keyframes
    lidar = read_lidar(submap.lidar_path)
    c2w = np.stack([c2w_cv_from_gl(kf.c2w_gl) for kf in kfs])
    sources = select_sources(c2w, config.views, [f"{root.name}/{kf.name}" for kf in kfs])
    raw_dir = root / "mvs" / "raw" / backend.name
    raw_dir.mkdir(parents=True, exist_ok=True)

    views: dict[int, View] = {}
    view = lambda i: views.setdefault(i, _view(kfs[i]))  # noqa: E731  (each image read once)
    raw, seconds, computed = [], {}, 0
    for i, kf in enumerate(kfs):
        path = raw_dir / f"{kf.name}.npy"
        shape = (kf.intrinsics.height, kf.intrinsics.width)
        cached = np.load(path) if path.is_file() and not config.overwrite else None
        if cached is not None and cached.shape == shape:
            raw.append(cached)
        else:
            ref = view(i)
            bounds = bounds_from_lidar(lidar, ref.c2w_cv, ref.K, kf.intrinsics.width, kf.intrinsics.height)
            t0 = time.perf_counter()
            pred = backend.predict(ref, [view(j) for j in sources[i]], bounds)
            seconds[kf.name] = time.perf_counter() - t0
            depth = np.where(pred.valid, pred.depth, 0.0).astype(np.float32)
            np.save(path, depth)
            raw.append(depth)
            computed += 1
        on_frame(kf.name)

    Ks = [kf.intrinsics.K() for kf in kfs]
    final = filter_depths(raw, Ks, list(c2w), sources, config.consistency) if config.consistency else raw
    if config.fill is not None:
        final = [fill_holes(d, config.fill) for d in final]
    priors = {kf.name: (d, normals_of(d, K)) for kf, d, K in zip(kfs, final, Ks, strict=True)}
    write_priors(root, priors)

    frames, errors, raw_errors = {}, DepthErrors(), DepthErrors()
    for i, kf in enumerate(kfs):
        entry = {
            "sources": [kfs[j].name for j in sources[i]],
            "raw_valid": float((raw[i] > 0).mean()),
            "valid": float((final[i] > 0).mean()),
        }
        if kf.name in seconds:
            entry["seconds"] = seconds[kf.name]
        if kf.gt_depth_path is not None:
            gt = np.load(kf.gt_depth_path)
            e = DepthErrors.of(final[i], gt, priors[kf.name][1], normals_of(gt, Ks[i]))
            errors, raw_errors = errors + e, raw_errors + DepthErrors.of(raw[i], gt)
            entry["accuracy"] = e.summary()
        frames[kf.name] = entry
    summary = {
        "submap": root.name,
        "backend": backend.name,
        "keyframes": len(kfs),
        "computed": computed,
        "skipped": len(kfs) - computed,
        "seconds_per_frame": float(np.mean(list(seconds.values()))) if seconds else None,
        "valid": float(np.mean([f["valid"] for f in frames.values()])),
        "settings": {
            "views": dataclasses.asdict(config.views),
            "consistency": dataclasses.asdict(config.consistency) if config.consistency else None,
            "fill": dataclasses.asdict(config.fill) if config.fill else None,
            "backend": dataclasses.asdict(backend.config)
            if dataclasses.is_dataclass(getattr(backend, "config", None))
            else None,
        },
    }
    if errors.gt_pixels:
        summary["accuracy"] = errors.summary()
        summary["accuracy_unfiltered"] = raw_errors.summary()
        summary["accuracy_sums"] = {
            "filtered": dataclasses.asdict(errors),
            "unfiltered": dataclasses.asdict(raw_errors),
        }
    summary["frames"] = frames
    (root / "mvs" / "mvs.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
