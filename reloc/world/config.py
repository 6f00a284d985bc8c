"""Configuration of a synthetic benchmark world, and the presets `tiny`, `small` and `s3li`."""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

from reloc.world.albedo import AlbedoConfig
from reloc.world.boulders import BoulderConfig
from reloc.world.lidar import LidarConfig
from reloc.world.render import CameraModelConfig, SunConfig
from reloc.world.terrain import DemName, DetailConfig
from reloc.world.trajectory import PathConfig, RevisitConfig, RoverConfig


@dataclass(frozen=True)
class ImageConfig:
    width: int = 160
    height: int = 120
    hfov_deg: float = 61.4  # S3LI's Etna camera: 688x512, fx 579.5 px

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels: square pixels, principal point at the image centre."""
        f = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        return f, f, self.width / 2, self.height / 2


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a world; with the same values and seed, the same files."""

    dem: DemName = "volcano"
    # x, y, width, height (m) from the DEM's south-west corner; mirrored terrain beyond its edges.
    crop: tuple[float, float, float, float] = (110.0, -20.0, 520.0, 520.0)
    grid: float = 0.25  # terrain mesh spacing where the rover drives (metres)
    core_margin: float = 40.0  # metres around the driven paths meshed at `grid`; beyond, every `coarse`-th post
    coarse: int = 4
    jacksboro_post: float = 4.0  # metres per Jacksboro post (its real post is 92.6 m)
    detail: DetailConfig = field(default_factory=DetailConfig)
    boulders: BoulderConfig = field(default_factory=BoulderConfig)
    albedo: AlbedoConfig = field(default_factory=AlbedoConfig)
    sun: SunConfig = field(default_factory=SunConfig)
    camera: CameraModelConfig = field(default_factory=CameraModelConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    path: PathConfig = field(default_factory=PathConfig)
    rover: RoverConfig = field(default_factory=RoverConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    revisits: RevisitConfig = field(default_factory=RevisitConfig)
    submap_length: float = 20.0  # metres of mapping pass per submap (20-50 m)
    overlap_min: float = 0.5  # a submap is relevant to a query when it saw >= this share of the query's ground
    overlap_range: tuple[float, float] = (3.0, 20.0)  # metres: the query ground that counts for overlap
    seed: int = 0


SMALL = WorldConfig(
    crop=(110.0, -20.0, 520.0, 520.0),
    grid=0.25,
    image=ImageConfig(160, 120),
    path=PathConfig(centre=(370.0, 140.0), radius=(100.0, 100.0), start_deg=67.1, length=80.0),
    revisits=RevisitConfig(crossings=2, crossing_length=24.0, query_spacing=3.0, repeat_fraction=1.0),
    submap_length=20.0,
)

PRESETS: dict[str, tuple[str, WorldConfig]] = {
    "tiny": (
        "CI world: 3 submaps x 8 keyframes, 96x72 px; generates in seconds",
        WorldConfig(
            crop=(160.0, 50.0, 400.0, 400.0),
            grid=0.25,
            image=ImageConfig(96, 72),
            path=PathConfig(
                centre=(360.0, 180.0),
                radius=(70.0, 70.0),
                start_deg=75.3,
                length=36.0,
                meander_m=0.8,
                meander_wavelength=20.0,
            ),
            lidar=LidarConfig(lines=30, points_per_line=70),
            rover=RoverConfig(lidar_spacing=1.0),
            revisits=RevisitConfig(crossings=1, crossing_length=16.0, parallel_fraction=0.5, query_spacing=4.0),
            submap_length=12.0,
        ),
    ),
    "small": ("README-demo world: 4 submaps of 20 m, 160x120 px; a few minutes on a 2-core CPU", SMALL),
    # At 160x120 a map of the mapping pass's keyframes holds too little of the revisits' terrain
    # to match: docs/results.md, "What the keyframes observed, by image resolution".
    "demo": (
        "`small` at 320x240 px (`reloc-demo --preset demo`; the cpu profile trains it at 160x120)",
        dataclasses.replace(SMALL, image=ImageConfig(320, 240)),
    ),
    "s3li": (
        "S3LI-like: 688x512 px (Etna intrinsics), a 1.5 km loop around the Maunga Whau cone, 37 submaps of 40 m",
        WorldConfig(
            crop=(-300.0, -300.0, 1460.0, 1200.0),
            grid=0.5,
            image=ImageConfig(688, 512),
            path=PathConfig(
                centre=(580.0, 300.0),
                radius=(270.0, 210.0),
                start_deg=180.0,
                length=1500.0,
                meander_m=4.0,
                meander_wavelength=60.0,
            ),
            detail=DetailConfig(crater_min_diameter=2.0, crater_max_diameter=25.0, crater_density=1.5e-3),
            boulders=BoulderConfig(density=0.01, diameter=(0.5, 2.0)),
            revisits=RevisitConfig(
                reverse_offset=4.0,
                reverse_fraction=0.5,
                crossings=12,
                crossing_length=40.0,
                parallel_offset=20.0,
                parallel_fraction=0.3,
                query_spacing=6.0,
            ),
            submap_length=40.0,
        ),
    ),
}


def to_dict(cfg: WorldConfig) -> dict:
    """JSON-ready dict of a config (for the manifest)."""
    return dataclasses.asdict(cfg)


def _tuples(value):
    """JSON lists back to the tuples the configs hold."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def from_dict(cls: type, data: dict, where: str = "config"):
    """The config `cls` (a dataclass, nested ones included) that `to_dict` wrote as `data`; a key
    the config does not have is an error naming it (`where`: what `data` came from)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: {cls.__name__} has no fields {unknown}; the world was written by another version")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kind = hints[name]
        nested = dataclasses.is_dataclass(kind) and isinstance(value, dict)
        kwargs[name] = from_dict(kind, value, f"{where}.{name}") if nested else _tuples(value)
    return cls(**kwargs)


def world_config(world: Path) -> WorldConfig:
    """The config a generated world was made with (its manifest.json)."""
    path = Path(world) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest; only worlds written by reloc-synth have their config")
    return from_dict(WorldConfig, json.loads(path.read_text())["config"], str(path))
