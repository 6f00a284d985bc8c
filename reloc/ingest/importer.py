"""`import_map`: a recording (`reloc.ingest.sources`) into a map folder of docs/data_format.md.

Stages, streaming (one pass over the recording; memory holds one submap's voxels, the events of the
reorder window, and nothing of earlier submaps):
1. the source is opened: calibration, camera-to-world poses (a pose topic or file, optionally
   aligned to GNSS in local ENU), the LiDAR's mounting;
2. mapping: events in stamp order (`TimeOrder`); each posed image goes to the keyframe trigger
   (`reloc.ingest.keyframes`), keyframes to the current submap (cut by driven distance:
   `reloc.ingest.submaps`), each scan, de-skewed into the world, to the current submap's cloud
   (`reloc.ingest.lidar`); a finished submap is written and recorded (`reloc.ingest.writer`);
3. queries (`--queries-from`: a span of the recording or a second one): an image every
   `queries.spacing_m`, its ground truth the pose, its relevant submaps by the overlap rule on
   LiDAR depth (`reloc.ingest.queries`);
4. map.json, queries.json, keyframe_timestamps.csv, import.json; then the map is validated
   through the `metric-submap` dataparser (`reloc-validate`).
"""

from __future__ import annotations

import dataclasses
import heapq
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from reloc.ingest.decode import CorruptMessage
from reloc.ingest.errors import Dropped, IngestError
from reloc.ingest.keyframes import TRIGGERS, KeyframeConfig
from reloc.ingest.lidar import LidarConfig, to_world, usable
from reloc.ingest.queries import QueryConfig, keyframe_views, lidar_depth, relevance_record, scaled_camera
from reloc.ingest.recording import Event, Frame, Recording, TimeSpan, parse_span, queries_from
from reloc.ingest.submaps import SUBMAP_FRAME, SubmapConfig, submap_frame
from reloc.ingest.trajectory import time_range_text
from reloc.ingest.writer import MapWriter, SubmapBuilder, save_png
from reloc.retrieval.mining import View, ViewStack, relevance
from splatmap.camera import c2w_gl_from_cv, project_points
from splatmap.mapdata import SubmapEntry

FORMAT = "reloc-import/1"


@dataclass(kw_only=True)
class ImportConfig:
    """What every `reloc-import` source shares: the output and the pipeline's settings."""

    out: Path
    """The map folder to write (created; an interrupted import there resumes)."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    submaps: SubmapConfig = field(default_factory=SubmapConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    queries: QueryConfig = field(default_factory=QueryConfig)
    max_corrupt: int = 10
    """Corrupt messages skipped per stream before the import stops."""
    reorder_window_s: float = 0.5
    """Messages are processed in stamp order; one stamped this much before one already read is
    dropped (counted) rather than processed out of order."""
    validate: bool = True
    """Load the written map through the metric-submap dataparser (reloc-validate) at the end."""


class Source(Protocol):
    """A kind of input (`reloc.ingest.sources.SOURCES`): it opens the recording to map and, when
    `queries_from` names one, the recording the queries come from."""

    kind: ClassVar[str]
    queries_from: str | None

    def inputs(self) -> list[Path]:
        """The input files (their sizes identify an import to resume)."""
        ...

    def open(self, dropped: Dropped, origin: tuple[float, float, float] | None = None) -> Recording:
        """The recording to map (`origin`: a fixed ENU origin for GNSS, or the source's own)."""
        ...

    def open_queries(self, path: Path, dropped: Dropped, origin: tuple[float, float, float] | None) -> Recording:
        """A second recording for the queries, in the first's world frame (`origin` its ENU origin)."""
        ...


class TimeOrder:
    """A recording's events in stamp order (`Event.key`), from recording order: each is held until
    one stamped `window_ns` later has been read. `pending_position()` is the earliest recording
    position among those held (where to re-read from to see them again)."""

    def __init__(self, events: Iterable[Event], window_ns: int, dropped: Dropped, stream: Callable[[Event], str]):
        self.events, self.window_ns, self.dropped, self.stream = events, window_ns, dropped, stream
        self.heap: list = []

    def __iter__(self) -> Iterator[Event]:
        newest = last = None
        for n, ev in enumerate(self.events):
            if last is not None and ev.key < last:
                self.dropped.add(self.stream(ev), f"stamped > {self.window_ns * 1e-9:g} s before messages read earlier")
                continue
            heapq.heappush(self.heap, (ev.key, n, ev))
            newest = ev.t_ns if newest is None else max(newest, ev.t_ns)
            while self.heap and self.heap[0][0][0] < newest - self.window_ns:
                last = self.heap[0][0]
                yield heapq.heappop(self.heap)[2]
        while self.heap:
            yield heapq.heappop(self.heap)[2]

    def pending_position(self) -> int | None:
        return min((item[0][2] for item in self.heap), default=None)


def _stage_progress(console: Console | None) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        disable=console is None,
    )


def _load(ev: Event, stream: str, dropped: Dropped):
    """The event's data, or None for a corrupt message (counted)."""
    try:
        return ev.load()
    except CorruptMessage as err:
        dropped.corrupt(stream, str(err))
        return None


@dataclass
class StreamStats:
    """Stamps seen on a stream, for messages about streams that never meet."""

    count: int = 0
    posed: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    def see(self, t_ns: int) -> None:
        self.count += 1
        self.first_ns = t_ns if self.first_ns is None else min(self.first_ns, t_ns)
        self.last_ns = t_ns if self.last_ns is None else max(self.last_ns, t_ns)

    def range_text(self) -> str:
        return "none" if self.first_ns is None else time_range_text(self.first_ns, self.last_ns)


def _never_meet(rec: Recording, stream: str, stats: StreamStats) -> IngestError:
    return IngestError(
        f"none of the {stats.count} messages of {stream} (stamps {stats.range_text()}) falls inside the poses "
        f"{rec.poses.name} ({rec.poses.range_text()}): the two streams never overlap in time. Check the clocks "
        "(bag vs. sensor time, GNSS time vs. UTC, a trajectory written relative to its start) or the pose source"
    )


def _scan_in_world(ev: Event, rec: Recording, lidar: LidarConfig, dropped: Dropped):
    """`(world points [M, 3], intensities [M] or None)` of a scan event, filtered and de-skewed, or
    None for a corrupt message; what is left out is counted."""
    points = _load(ev, rec.lidar_stream, dropped)
    if points is None:
        return None
    keep = usable(points, lidar, rec.lidar_stream, dropped)
    kept = dataclasses.replace(
        points,
        xyz=points.xyz[keep],
        intensity=None if points.intensity is None else points.intensity[keep],
        offset_s=None if points.offset_s is None else points.offset_s[keep],
    )
    world, has_pose = to_world(kept, ev.t_ns, rec.poses, rec.T_cam_lidar, lidar, ev.where)
    dropped.add(rec.lidar_stream, "points without a pose at their time", int((~has_pose).sum()))
    return world, None if kept.intensity is None else kept.intensity[has_pose]


def _lidar_in_view(builder: SubmapBuilder, sample: int = 20000) -> float:
    """The share of the submap's cloud that projects into at least one of its keyframes (a wrong
    --T-cam-lidar shows as a small share)."""
    xyz, _ = builder.cloud.points()
    if not len(xyz):
        return 0.0
    xyz = xyz[:: max(1, len(xyz) // sample)]
    seen = np.zeros(len(xyz), bool)
    K, intr = builder.intrinsics.K(), builder.intrinsics
    for frame in builder.frames:
        c2w_cv = np.asarray(frame["transform_matrix"]) @ np.diag([1.0, -1.0, -1.0, 1.0])
        seen |= project_points(xyz, c2w_cv, K, intr.width, intr.height)[0]
    return float(seen.mean())


def map_recording(
    rec: Recording,
    cfg: ImportConfig,
    writer: MapWriter,
    dropped: Dropped,
    exclude: TimeSpan | None,
    progress: Progress,
    on_keyframe: Callable[[str, int], None],
) -> None:
    """Stage 2: the recording's keyframes and scans (outside `exclude`) into submaps, resuming
    after the submaps `writer` already holds."""
    resume = writer.state["resume"]
    resume_key = tuple(resume["key"]) if resume else None
    events = rec.events(resume["position"] if resume else None)
    events = (
        e for e in events if (resume_key is None or e.key >= resume_key) and (exclude is None or e.t_ns not in exclude)
    )
    stream = lambda e: rec.image_stream if isinstance(e, Frame) else rec.lidar_stream
    order = TimeOrder(events, round(cfg.reorder_window_s * 1e9), dropped, stream)
    trigger = TRIGGERS[cfg.keyframes.trigger](cfg.keyframes)
    images, scans = StreamStats(), StreamStats()
    task = progress.add_task("mapping", total=round((rec.end_ns - rec.start_ns) * 1e-9), info="")
    current: SubmapBuilder | None = None
    last_position = None
    index = len(writer.state["submaps"])
    for n, ev in enumerate(order):
        if n % 50 == 0:
            info = f"{index + (current is not None)} submaps" + (
                f", {len(current.frames)} keyframes" if current else ""
            )
            progress.update(task, completed=max(0, round((ev.t_ns - rec.start_ns) * 1e-9)), info=info)
        if isinstance(ev, Frame):
            images.see(ev.t_ns)
            T, ok = rec.poses.at([ev.t_ns])
            if not ok[0]:
                dropped.add(rec.image_stream, "no pose at its time")
                if images.posed == 0 and ev.t_ns > rec.poses.end_ns:
                    raise _never_meet(rec, rec.image_stream, images)
                continue
            images.posed += 1
            c2w = T[0]
            if current is not None:
                current.driven_m += float(np.linalg.norm(c2w[:3, 3] - last_position))
            last_position = c2w[:3, 3]
            image = _load(ev, rec.image_stream, dropped) if trigger.needs_image else None
            if trigger.needs_image and image is None:
                continue
            if not trigger.check(c2w, image):
                continue
            if image is None and (image := _load(ev, rec.image_stream, dropped)) is None:
                continue
            trigger.accept(c2w, image)
            if current is None or current.driven_m >= cfg.submaps.length_m:
                if current is not None:
                    _finish(current, writer, dropped, rec, ev, order, scans)
                    index += 1
                current = writer.begin(index, submap_frame(c2w), rec.intrinsics, cfg.lidar.voxel_m)
            current.add_keyframe(ev.t_ns, c2w, image)
            on_keyframe(current.name, len(current.frames))
        else:
            scans.see(ev.t_ns)
            if current is None:
                dropped.add(rec.lidar_stream, "scans before the first keyframe")
                continue
            scan = _scan_in_world(ev, rec, cfg.lidar, dropped)
            if scan is not None:
                current.add_scan(*scan)
    if current is None and not writer.state["submaps"]:
        if images.count == 0:
            raise IngestError(f"{rec.name}: no image on {rec.image_stream}")
        raise _never_meet(rec, rec.image_stream, images)
    if current is not None and len(current.frames) < cfg.submaps.min_keyframes and writer.state["submaps"]:
        # The recording ended just after a cut: too few keyframes to train a submap on.
        dropped.add(
            rec.image_stream, f"keyframes of a last submap of < {cfg.submaps.min_keyframes}", len(current.frames)
        )
        current.discard()
    elif current is not None:
        _finish(current, writer, dropped, rec, None, order, scans)
    writer.save({"mapping_done": True, "resume": None, "dropped": dropped.to_json()})
    progress.update(
        task, completed=round((rec.end_ns - rec.start_ns) * 1e-9), info=f"{len(writer.state['submaps'])} submaps"
    )


def _finish(
    current: SubmapBuilder,
    writer: MapWriter,
    dropped: Dropped,
    rec: Recording,
    next_frame: Frame | None,
    order: TimeOrder,
    scans: StreamStats,
) -> None:
    """Write and record `current`; the next submap starts at `next_frame` (None: the end)."""
    if not len(current.cloud):
        raise IngestError(
            f"{current.name} (keyframes {time_range_text(current.stamps_ns[0], current.stamps_ns[-1])}) got no LiDAR "
            f"points from {rec.lidar_stream} ({scans.count} scans so far, stamps {scans.range_text()}); the poses "
            f"cover {rec.poses.range_text()}. Check --lidar-topic, the LiDAR's clock, and the range and intensity "
            "filters (--lidar.*)"
        )
    resume = None
    if next_frame is not None:
        held = order.pending_position()
        position = next_frame.key[2] if held is None else min(held, next_frame.key[2])
        resume = {"key": list(next_frame.key), "position": position}
    extra = {"driven_m": round(current.driven_m, 3), "lidar_in_view": round(_lidar_in_view(current), 4)}
    writer.finish(current, extra, {"resume": resume, "dropped": dropped.to_json()})


def query_recording(
    rec: Recording,
    span: TimeSpan | None,
    views: list[View],
    cfg: ImportConfig,
    root: Path,
    dropped: Dropped,
    progress: Progress,
) -> list[dict]:
    """Stage 3: the queries of `rec` (within `span`), their images written under `root/images/`."""
    qcfg = cfg.queries
    window = round(qcfg.scan_window_s * 1e9)
    K, w, h = scaled_camera(rec.intrinsics, qcfg.depth_width)
    seek = None if span is None else max(rec.start_ns, span.start_ns - 10 * 10**9)
    stream = lambda e: rec.image_stream if isinstance(e, Frame) else rec.lidar_stream
    events = (e for e in rec.events(seek) if span is None or span.start_ns - window <= e.t_ns < span.end_ns + window)
    order = TimeOrder(events, round(cfg.reorder_window_s * 1e9), dropped, stream)
    task = progress.add_task("queries", total=None, info="")
    pending: deque[tuple[int, np.ndarray, np.ndarray]] = deque()  # (t_ns, c2w_cv, image)
    recent: deque[tuple[int, np.ndarray]] = deque()  # (t_ns, world points)
    records: list[dict] = []
    stack = ViewStack(views)  # the keyframes stacked once for every query
    last_query = None
    images = StreamStats()

    def emit(t_ns: int, c2w: np.ndarray, image: np.ndarray) -> None:
        near = [p for t, p in recent if abs(t - t_ns) <= window]
        pts = np.concatenate(near) if near else np.zeros((0, 3))
        depth = lidar_depth(pts, c2w, K, w, h)
        if not depth.any():
            dropped.add(rec.lidar_stream, "queries: no LiDAR depth (kept, relevant to no submap)")
        overlaps, covisible = relevance(View("", "", c2w, K, depth), views, qcfg.overlap, stack)
        name = f"img{t_ns // 10**9}.{t_ns % 10**9:09d}"[:-3]
        save_png(root / "images" / f"{name}.png", image)
        records.append(
            {
                "name": name,
                "file_path": f"queries/images/{name}.png",
                **rec.intrinsics.to_json(),
                "transform_matrix": c2w_gl_from_cv(c2w).tolist(),
                "timestamp": t_ns * 1e-9,
                **relevance_record(overlaps, [v for v, c in zip(views, covisible, strict=True) if c], qcfg.overlap_min),
            }
        )
        progress.update(
            task, completed=len(records), info=f"{sum(bool(r['relevant_submaps']) for r in records)} relevant"
        )

    for ev in order:
        if isinstance(ev, Frame):
            if span is not None and ev.t_ns not in span:
                continue
            images.see(ev.t_ns)
            T, ok = rec.poses.at([ev.t_ns])
            if not ok[0]:
                dropped.add(rec.image_stream, "queries: no pose at its time")
                continue
            images.posed += 1
            c2w = T[0]
            if last_query is not None and np.linalg.norm(c2w[:3, 3] - last_query) < qcfg.spacing_m:
                continue
            image = _load(ev, rec.image_stream, dropped)
            if image is None:
                continue
            last_query = c2w[:3, 3]
            pending.append((ev.t_ns, c2w, image))
        else:
            scan = _scan_in_world(ev, rec, cfg.lidar, dropped)
            if scan is not None:
                recent.append((ev.t_ns, scan[0]))
        while pending and pending[0][0] + window < ev.t_ns:
            emit(*pending.popleft())
        oldest = pending[0][0] if pending else ev.t_ns
        while recent and recent[0][0] < oldest - window:
            recent.popleft()
    while pending:
        emit(*pending.popleft())
    if images.count and not images.posed:
        raise _never_meet(rec, rec.image_stream, images)
    return records


def fingerprint(source: Source, cfg: ImportConfig) -> dict:
    """What identifies an import: the source kind, its settings and input files (with sizes), and
    the pipeline settings (not where it is written, nor whether it is validated)."""
    settings = dataclasses.asdict(cfg)
    for key in ("out", "validate"):
        settings.pop(key)
    files = {str(p.resolve()): _size(p) for p in source.inputs()}
    return json_ready({"format": FORMAT, "source": source.kind, "settings": settings, "inputs": files})


def _size(path: Path) -> int | None:
    """Bytes in a file, or in the files under a folder (a ROS 2 bag)."""
    if path.is_file():
        return path.stat().st_size
    if path.is_dir():
        return sum(p.stat().st_size for p in sorted(path.rglob("*")) if p.is_file())
    return None


def json_ready(value):
    """Paths as strings, tuples as lists: what JSON round-trips unchanged."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def import_map(
    source: Source,
    console: Console | None = None,
    on_keyframe: Callable[[str, int], None] = lambda submap, keyframes: None,
) -> dict:
    """Import `source` (a `Source` that is also an `ImportConfig`: the `reloc-import` commands'
    configs) into `source.out`, or resume an interrupted import there (a finished one is left as it
    is). Returns the summary: `out/import.json`, with `already_imported`, `resumed_submaps`,
    `validated` and `seconds` added. `on_keyframe(submap, n)` is called after each keyframe is
    written."""
    cfg: ImportConfig = source  # type: ignore[assignment]
    start = time.perf_counter()
    writer = MapWriter(cfg.out, fingerprint(source, cfg))
    if writer.done:
        summary = {k: v for k, v in writer.state.items() if k != "fingerprint"}
        return {**summary, "already_imported": True, "resumed_submaps": 0, "seconds": time.perf_counter() - start}
    resumed = len(writer.state["submaps"])
    # Counts of the recording's streams, kept across a resume; those of opening it (the pose
    # topic) are counted anew by every run.
    dropped = Dropped.from_json(writer.state.get("dropped", {}), cfg.max_corrupt)
    opening = Dropped(cfg.max_corrupt)
    query_spec = queries_from(source.queries_from)
    with _stage_progress(console) as progress:
        rec = source.open(opening)
        try:
            span = parse_span(query_spec, rec.start_ns, rec.end_ns) if isinstance(query_spec, str) else None
            if not writer.state["mapping_done"]:
                map_recording(rec, cfg, writer, dropped, span, progress, on_keyframe)
            entries = [
                SubmapEntry(s["name"], cfg.out / s["path"], np.asarray(s["T_world_submap"]))
                for s in writer.state["submaps"]
            ]
            queries = None
            if query_spec is not None:
                views = keyframe_views(entries, cfg.queries)
                if span is not None:
                    queries = query_recording(rec, span, views, cfg, writer.queries_root(), dropped, progress)
                else:
                    origin = tuple(rec.geo["origin"]) if rec.geo else None
                    qrec = source.open_queries(query_spec, opening, origin)
                    try:
                        queries = query_recording(qrec, None, views, cfg, writer.queries_root(), dropped, progress)
                    finally:
                        qrec.close()
        finally:
            rec.close()
    submaps = writer.state["submaps"]
    map_json = {
        "frame": _world_frame(rec),
        "submap_frame": SUBMAP_FRAME,
        **({"geo": rec.geo} if rec.geo else {}),
        "submaps": [{k: v for k, v in s.items() if not k.startswith("_")} for s in submaps],
    }
    queries_json = None
    if queries is not None:
        queries_json = {
            "frame": _world_frame(rec),
            "pose": "transform_matrix = camera-to-world, OpenGL camera axes (as transforms.json)",
            "relevance": f"a submap is relevant when its keyframes saw >= {cfg.queries.overlap_min} of the query's "
            f"ground {cfg.queries.overlap.near}-{cfg.queries.overlap.far} m away (LiDAR depth, z-buffered); covisible "
            f"keyframes saw >= {cfg.queries.overlap.covisible_min} of it with a view-angle difference <= "
            f"{cfg.queries.overlap.max_angle_deg} deg; queries relevant to no submap are hard negatives",
            "queries": queries,
        }
    rows = [(t * 1e-9, i, k) for i, s in enumerate(submaps) for k, t in enumerate(s["_stamps_ns"])]
    record = {
        "format": FORMAT,
        "source": source.kind,
        "recording": rec.name,
        "submaps": len(submaps),
        "keyframes": sum(s["keyframes"] for s in submaps),
        "lidar_points": sum(s["lidar_points"] for s in submaps),
        "lidar_scans": sum(s["lidar_scans"] for s in submaps),
        "per_submap": {
            s["name"]: {"keyframes": s["keyframes"], "lidar_points": s["lidar_points"], **s["_import"]} for s in submaps
        },
        "queries": None if queries is None else len(queries),
        "queries_with_relevant_submaps": None if queries is None else sum(bool(q["relevant_submaps"]) for q in queries),
        "alignment": rec.alignment,
        "geo": rec.geo,
        "dropped": opening.merged(dropped).to_json(),
        "notes": rec.notes + _notes(submaps),
    }
    writer.complete(map_json, queries_json, record, rows)
    validated = False
    if cfg.validate:
        validate_map(cfg.out, console)
        validated = True
    seconds = time.perf_counter() - start
    return {**record, "already_imported": False, "resumed_submaps": resumed, "validated": validated, "seconds": seconds}


def _notes(submaps: list[dict]) -> list[str]:
    return [
        f"{s['name']}: only {s['_import']['lidar_in_view']:.0%} of its LiDAR points project into its keyframes; "
        "check --T-cam-lidar (its direction: LiDAR to camera)"
        for s in submaps
        if s["_import"]["lidar_in_view"] < 0.2
    ]


def _world_frame(rec: Recording) -> str:
    if rec.geo:
        lat, lon, h = rec.geo["origin"]
        return (
            f"world frame: metres, local east-north-up (x east, y north, z up) at WGS84 {lat:.9f}, {lon:.9f}, {h:.3f} m"
        )
    return f"world frame: metres, the frame of the poses {rec.poses.name}"


def validate_map(out: Path, console: Console | None) -> None:
    """Load the written map through the `metric-submap` dataparser (`reloc-validate`); a failure is
    the importer's bug, reported as such."""
    from reloc.pipeline import ValidateStage, validate
    from splatmap.submap import SubmapFormatError

    if console is not None:
        console.print("validating through the metric-submap dataparser ...")
    try:
        validate(ValidateStage(map=out))
    except SubmapFormatError as err:
        raise IngestError(f"the written map fails validation (a reloc-import bug; please report it): {err}") from err
