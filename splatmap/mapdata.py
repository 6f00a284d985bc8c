"""Reading and validating a map folder's `map.json` and `queries.json` (docs/data_format.md)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from splatmap.camera import rotation_error
from splatmap.submap import Intrinsics, SubmapFormatError, parse_intrinsics


@dataclass(frozen=True)
class SubmapEntry:
    name: str
    path: Path  # the submap folder
    T_world_submap: np.ndarray  # [4, 4] submap → world


@dataclass(frozen=True)
class Query:
    name: str
    image_path: Path
    intrinsics: Intrinsics
    c2w_gl_world: np.ndarray  # [4, 4] ground-truth camera-to-world, OpenGL camera axes
    relevant_submaps: tuple[str, ...]
    revisit: str = ""
    timestamp: float | None = None
    gt_depth_path: Path | None = None
    covisible_keyframes: tuple[str, ...] = ()  # "SUBMAP/KEYFRAME": ground-truth covisible keyframes


def _json(path: Path) -> dict:
    if not path.is_file():
        raise SubmapFormatError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SubmapFormatError(f"{path}: invalid JSON ({err})") from err


def _rigid(value, where: str) -> np.ndarray:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise SubmapFormatError(f"{where}: must be a finite 4x4 rigid transform with last row [0, 0, 0, 1]")
    problem = rotation_error(T[:3, :3])
    if problem:
        raise SubmapFormatError(f"{where}: the rotation {problem}")
    return T


def load_map(root: Path) -> list[SubmapEntry]:
    """The submaps listed in `root/map.json`, with their folders checked to exist."""
    root = Path(root)
    path = root / "map.json"
    meta = _json(path)
    entries = []
    for i, s in enumerate(meta.get("submaps", [])):
        where = f"{path} submap {i} ({s.get('name', '?')})"
        if "name" not in s or "T_world_submap" not in s:
            raise SubmapFormatError(f"{where}: needs name and T_world_submap")
        folder = root / s.get("path", s["name"])
        if not (folder / "transforms.json").is_file():
            raise SubmapFormatError(f"{where}: {folder} holds no transforms.json")
        entries.append(SubmapEntry(s["name"], folder, _rigid(s["T_world_submap"], f"{where} T_world_submap")))
    if not entries:
        raise SubmapFormatError(f"{path}: lists no submaps")
    names = [e.name for e in entries]
    if len(set(names)) != len(names):
        raise SubmapFormatError(f"{path}: submap names are not unique")
    return entries


def adjacent_submaps(names: list[str], name: str, count: int) -> list[str]:
    """The `count` submaps before and after `name` in `names` (the map's order, along the mapping
    pass), nearest first, the one before before the one after."""
    i = names.index(name)
    return [names[j] for d in range(1, count + 1) for j in (i - d, i + d) if 0 <= j < len(names)]


def load_queries(root: Path, path: Path | None = None, submaps: list[SubmapEntry] | None = None) -> list[Query]:
    """Queries from `path` (default `root/queries.json`); image paths are relative to `root`.
    With `submaps`, every relevant submap must be one of them."""
    root = Path(root)
    path = Path(path) if path is not None else root / "queries.json"
    meta = _json(path)
    known = {s.name for s in submaps} if submaps is not None else None
    queries = []
    for i, q in enumerate(meta.get("queries", [])):
        where = f"{path} query {i} ({q.get('name', q.get('file_path', '?'))})"
        if "file_path" not in q or "transform_matrix" not in q:
            raise SubmapFormatError(f"{where}: needs file_path and transform_matrix")
        image = root / q["file_path"]
        if not image.is_file():
            raise SubmapFormatError(f"{where}: image {image} does not exist")
        relevant = tuple(q.get("relevant_submaps", []))
        if known is not None and not set(relevant) <= known:
            raise SubmapFormatError(f"{where}: relevant submaps {sorted(set(relevant) - known)} are not in map.json")
        covisible = tuple(q.get("covisible_keyframes", []))
        bad = [k for k in covisible if k.count("/") != 1 or (known is not None and k.split("/")[0] not in known)]
        if bad:
            raise SubmapFormatError(
                f"{where}: covisible_keyframes {bad[:3]} are not SUBMAP/KEYFRAME of map.json's submaps"
            )
        depth = q.get("gt_depth_file_path")
        queries.append(
            Query(
                name=q.get("name", Path(q["file_path"]).stem),
                image_path=image,
                intrinsics=parse_intrinsics(q, None, where),
                c2w_gl_world=_rigid(q["transform_matrix"], f"{where} transform_matrix"),
                relevant_submaps=relevant,
                revisit=q.get("revisit", ""),
                timestamp=q.get("timestamp"),
                gt_depth_path=root / depth if depth else None,
                covisible_keyframes=covisible,
            )
        )
    return queries
