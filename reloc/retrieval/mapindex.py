"""Indexing a map: one global descriptor per keyframe of every submap (and per view rendered at
revisit poses, when given), into a `FrameIndex`."""

from __future__ import annotations

import platform
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

import faiss
import numpy as np
import torch
from rich.progress import Progress

from reloc.retrieval.descriptors import GlobalDescriptor
from reloc.retrieval.index import FrameId, FrameIndex, IndexConfig
from splatmap.mapdata import load_map
from splatmap.submap import load_submap

if TYPE_CHECKING:
    from reloc.retrieval.views import SubmapViews


def default_index_dir(map_root: Path, descriptor: str) -> Path:
    return Path(map_root) / "retrieval" / descriptor


def map_keyframes(map_root: Path) -> tuple[list[FrameId], list[Path]]:
    """Every keyframe of every submap in map.json order: (ids, image files)."""
    root = Path(map_root)
    ids, paths = [], []
    for entry in load_map(root):
        for kf in load_submap(entry.path, check_images=False).keyframes:
            ids.append(FrameId(entry.name, kf.name, str(kf.image_path.relative_to(root))))
            paths.append(kf.image_path)
    return ids, paths


def view_entries(map_root: Path, views: list[SubmapViews]) -> tuple[list[FrameId], list[Path]]:
    """The rendered views' index entries and image files, submap after submap."""
    root = Path(map_root).resolve()
    ids, paths = [], []
    for sv in views:
        for name, path, keyframe in zip(sv.names, sv.image_paths(), sv.keyframes, strict=True):
            ids.append(FrameId(sv.submap, name, str(path.resolve().relative_to(root)), keyframe))
            paths.append(path)
    return ids, paths


def index_map(
    map_root: Path,
    descriptor: GlobalDescriptor,
    config: IndexConfig = IndexConfig(),
    batch_size: int = 16,
    views: list[SubmapViews] | None = None,
    descriptors: np.ndarray | None = None,
) -> FrameIndex:
    """Describe all keyframes of the map at `map_root` (then `views`, `reloc.retrieval.views`) and
    index them; meta records how. `descriptors [N, dim]`: theirs already computed by `descriptor`
    (the adapted head's, from its training), in that order."""
    ids, paths = map_keyframes(map_root)
    keyframes = len(ids)
    if views:
        view_ids, view_paths = view_entries(map_root, views)
        ids, paths = ids + view_ids, paths + view_paths
    start = time.perf_counter()
    if descriptors is None:
        with Progress() as progress:
            descriptors = descriptor.describe(paths, batch_size, progress)
    elif descriptors.shape != (len(paths), descriptor.dim):
        raise ValueError(
            f"{len(paths)} index entries need [{len(paths)}, {descriptor.dim}] descriptors, got {descriptors.shape}"
        )
    describe_s = time.perf_counter() - start
    index = FrameIndex.build(
        descriptors,
        ids,
        config,
        {
            **descriptor.settings(),
            "map": str(Path(map_root).resolve()),
            "submaps": len({i.submap for i in ids}),
            "keyframes": keyframes,
            "views": len(ids) - keyframes,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "describe_seconds": round(describe_s, 3),
            "versions": {"faiss": faiss.__version__, "torch": torch.__version__, "python": platform.python_version()},
        },
    )
    index.meta["build_seconds"] = round(time.perf_counter() - start, 3)
    return index
