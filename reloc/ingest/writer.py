"""Writing an imported map in the format of docs/data_format.md, resumably.

A submap is built in `OUT/.partial/<name>/` (keyframe PNGs as they are selected, then its LiDAR
cloud and transforms.json) and moved into place in one rename once finished; after every finished
submap `OUT/import_state.json` records what is done and where in the recording the next submap
starts. An interrupted import (Ctrl-C, a crash, a killed job) keeps its finished submaps and
resumes at the first unfinished one; the files end identical to an uninterrupted import's (as long
as no message near the resume point came later than `--reorder-window-s`: such a message is
counted as dropped by the run that reads it, and a resumed run does not read it). `import.json`
replaces the state file when the import is complete.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from reloc.ingest.errors import IngestError
from reloc.ingest.lidar import VoxelCloud
from reloc.ingest.submaps import SUBMAP_FRAME
from reloc.world.writer import write_json, write_keyframe_timestamps, write_submap
from splatmap.camera import c2w_gl_from_cv, invert_rigid
from splatmap.submap import Intrinsics

STATE = "import_state.json"
RECORD = "import.json"
STAGING = ".partial"


def atomic_json(path: Path, obj) -> None:
    """`write_json` through a temporary file and a rename: a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    write_json(tmp, obj)
    os.replace(tmp, path)


def save_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, optimize=False)


class SubmapBuilder:
    """One submap being collected: its keyframes (written as they come), its LiDAR cloud (in its
    frame `T_world_submap`) and the distance driven since its first keyframe."""

    def __init__(self, staging: Path, index: int, T_world_submap: np.ndarray, intrinsics: Intrinsics, voxel_m: float):
        self.index, self.name = index, f"submap_{index:03d}"
        self.root = staging / self.name
        shutil.rmtree(self.root, ignore_errors=True)
        self.T_world_submap = T_world_submap
        self.T_submap_world = invert_rigid(T_world_submap)
        self.intrinsics = intrinsics
        self.frames: list[dict] = []
        self.stamps_ns: list[int] = []
        self.cloud = VoxelCloud(voxel_m)
        self.scans = 0
        self.driven_m = 0.0

    def add_keyframe(self, t_ns: int, c2w_cv_world: np.ndarray, image: np.ndarray) -> None:
        """Write the keyframe's image (`[H, W, 3]` RGB) and keep its pose (camera-to-world, OpenCV axes)."""
        h, w = image.shape[:2]
        if (w, h) != (self.intrinsics.width, self.intrinsics.height):
            raise IngestError(
                f"an image at {t_ns * 1e-9:.6f} s is {w}x{h}, "
                f"the others {self.intrinsics.width}x{self.intrinsics.height}"
            )
        stem = f"kf_{len(self.frames):04d}"
        save_png(self.root / "images" / f"{stem}.png", image)
        self.frames.append(
            {
                "file_path": f"images/{stem}.png",
                "transform_matrix": c2w_gl_from_cv(self.T_submap_world @ c2w_cv_world).tolist(),
                "timestamp": t_ns * 1e-9,
            }
        )
        self.stamps_ns.append(t_ns)

    def add_scan(self, world_xyz: np.ndarray, intensity: np.ndarray | None) -> None:
        """Add a scan's points `[N, 3]` (world frame) and intensities to the cloud."""
        self.cloud.add(world_xyz @ self.T_submap_world[:3, :3].T + self.T_submap_world[:3, 3], intensity)
        self.scans += 1

    def discard(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def write(self) -> dict:
        """Write `lidar.ply` and `transforms.json`; returns the submap's map.json entry (its path
        as it will be once moved into place)."""
        xyz, intensity = self.cloud.points()
        fields = {} if intensity is None else {"intensity": intensity}
        write_submap(self.root, self.intrinsics, self.frames, xyz.astype(np.float32), SUBMAP_FRAME, **fields)
        return {
            "name": self.name,
            "path": self.name,
            "T_world_submap": self.T_world_submap.tolist(),
            "keyframes": len(self.frames),
            "lidar_points": len(xyz),
            "lidar_scans": self.scans,
            "time_range": [self.frames[0]["timestamp"], self.frames[-1]["timestamp"]],
        }


class MapWriter:
    """The output folder of one import, identified by `fingerprint` (the inputs and settings).

    A folder holding an import of the same fingerprint resumes it (or, complete, is left as it is:
    `done`); one holding anything else is refused."""

    def __init__(self, out: Path, fingerprint: dict):
        self.out, self.fingerprint = Path(out), fingerprint
        self.staging = self.out / STAGING
        self.done = False
        record, state = self.out / RECORD, self.out / STATE
        for path in (record, state):
            if path.is_file():
                previous = json.loads(path.read_text())
                if previous.get("fingerprint") != fingerprint:
                    raise IngestError(
                        f"{self.out} holds an import of other inputs or settings ({path.name}); choose another --out, "
                        "or delete the folder to import again"
                    )
        if record.is_file():
            self.done = True
            self.state = json.loads(record.read_text())
            return
        if state.is_file():
            self.state = json.loads(state.read_text())
        else:
            if self.out.exists() and any(self.out.iterdir()):
                raise IngestError(f"{self.out} exists and is not an import's folder; choose a new --out")
            self.state = {"fingerprint": fingerprint, "submaps": [], "resume": None, "mapping_done": False}
        self.out.mkdir(parents=True, exist_ok=True)
        # What an interrupted run left half-done: staged files, a submap moved in but not recorded.
        shutil.rmtree(self.staging, ignore_errors=True)
        known = {s["name"] for s in self.state["submaps"]}
        for folder in self.out.glob("submap_*"):
            if folder.name not in known:
                shutil.rmtree(folder)
        shutil.rmtree(self.out / "queries", ignore_errors=True)

    def begin(self, index: int, T_world_submap: np.ndarray, intrinsics: Intrinsics, voxel_m: float) -> SubmapBuilder:
        return SubmapBuilder(self.staging, index, T_world_submap, intrinsics, voxel_m)

    def finish(self, submap: SubmapBuilder, extra: dict, progress: dict) -> None:
        """Write `submap`, move it into place and record it (`extra`: its import.json details;
        `progress`: where to resume and the counts so far)."""
        entry = submap.write()
        os.replace(submap.root, self.out / submap.name)
        self.state["submaps"].append({**entry, "_import": extra, "_stamps_ns": submap.stamps_ns})
        self.state.update(progress)
        atomic_json(self.out / STATE, self.state)

    def save(self, progress: dict) -> None:
        self.state.update(progress)
        atomic_json(self.out / STATE, self.state)

    def queries_root(self) -> Path:
        return self.staging / "queries"

    def complete(
        self, map_json: dict, queries_json: dict | None, record: dict, keyframe_rows: list[tuple[float, int, int]]
    ) -> None:
        """Write map.json, queries.json (its images are staged), keyframe_timestamps.csv and
        import.json, and drop the state file."""
        if queries_json is not None:
            os.replace(self.queries_root(), self.out / "queries")
            write_json(self.out / "queries.json", queries_json)
        write_json(self.out / "map.json", map_json)
        write_keyframe_timestamps(self.out / "keyframe_timestamps.csv", keyframe_rows)
        atomic_json(self.out / RECORD, {"fingerprint": self.fingerprint, **record})
        (self.out / STATE).unlink(missing_ok=True)
        shutil.rmtree(self.staging, ignore_errors=True)
        self.done = True
