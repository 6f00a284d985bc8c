"""The relocalization evaluation loop behind `reloc-eval`: per query, its retrieved candidate
submaps (a `reloc-retrieve` file), a pose per candidate from each method (6DGS in both modes,
PnP against the candidate's retrieved keyframes with depth rendered from its Gaussians), errors
in the world frame. Records go to `results.jsonl` as they are produced, one line per (variant,
method, query); a rerun skips what is there.

Runs are nerfstudio run folders `.../<submap>/<variant>/<timestamp>/config.yml`; the latest
timestamp of each (submap, variant) is used.
"""

from __future__ import annotations

import functools
import json
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import torch
from PIL import Image
from rich.progress import Progress

from splatmap.camera import c2w_cv_from_gl, c2w_gl_from_cv
from reloc.eval.pose_recall import pose_errors
from splatmap.mapdata import Query, SubmapEntry, load_map, load_queries
from reloc.pose.backbone import make_backbone
from reloc.pose.features import CachingMatcher, make_matcher
from reloc.pose.pnp import PnPConfig, Reference, estimate_pose_pnp
from reloc.pose.refine import RefineConfig, refine_pose
from reloc.pose.scene import GaussianScene
from reloc.pose.sixdgs import SixDGSConfig, estimate_pose
from reloc.pose.sixdgs_train import TrainConfig, load_sixdgs, sixdgs_path, train_sixdgs, views_from_submap

METHODS = ("6dgs-improved", "6dgs-paper", "pnp", "6dgs-improved-refined", "pnp-refined")
"""`6dgs-<mode>`: 6DGS; `pnp`: the paper's baseline against the candidate's retrieved keyframes;
`<method>-refined`: then render-and-compare PnP from that method's pose (reloc.pose.refine)."""
DEFAULT_METHODS = METHODS[:3]
"""The paper's comparison. The refined methods are opt-in: on the CPU demo's maps (160x120, ~20 dB)
few renders match their query (docs/benchmarks.md, "Render-and-compare refinement")."""


@dataclass(frozen=True)
class EvalConfig:
    methods: tuple[str, ...] = DEFAULT_METHODS
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Rounds and acceptance of the `-refined` methods (their matcher and RANSAC: `pnp`'s)."""
    top_k: int = 3
    """Candidate submaps per query (from the retrieval file's ranking)."""
    pnp_references: int = 3
    """PnP: the candidate submap's best-retrieved keyframes matched against the query."""
    pnp: PnPConfig = field(default_factory=PnPConfig)
    sixdgs: SixDGSConfig = field(default_factory=SixDGSConfig)
    """6DGS settings used when a module is missing and --train-missing is given; an existing module keeps its own."""
    sixdgs_train: TrainConfig = field(default_factory=TrainConfig)
    train_missing: bool = False
    """Train missing 6DGS modules (next to the run's checkpoints) instead of failing."""
    min_accumulation: float = 0.5
    """PnP: rendered depth counts where the rendered opacity exceeds this."""
    device: str = "cpu"


def find_runs(folders: list[Path]) -> dict[tuple[str, str], Path]:
    """`{(submap, variant): config.yml}` of the latest run of each, under `folders`."""
    runs: dict[tuple[str, str], Path] = {}
    for folder in folders:
        for cfg in sorted(Path(folder).rglob("config.yml")):
            key = (cfg.parents[2].name, cfg.parents[1].name)
            if key not in runs or cfg.parent.name > runs[key].parent.name:
                runs[key] = cfg
    if not runs:
        raise FileNotFoundError(f"no nerfstudio run (…/<submap>/<variant>/<timestamp>/config.yml) under {folders}")
    return runs


REFERENCES_KEPT = 16
"""Keyframe references (image + rendered depth) kept per trained submap."""


class TrainedSubmap:
    """One trained (submap, variant): the pipeline, its keyframe cameras and the 6DGS module, loaded once."""

    def __init__(self, run: Path, entry: SubmapEntry, cfg: EvalConfig):
        from reloc.checkpoints import load_pipeline

        self.run, self.entry, self.cfg = run, entry, cfg
        _, self.pipeline, self.step = load_pipeline(run)
        self.pipeline.to(cfg.device)
        self._sixdgs = None
        self._references: OrderedDict[str, Reference] = OrderedDict()

    def sixdgs(self):
        if self._sixdgs is None:
            path = sixdgs_path(self.run, self.cfg.sixdgs.backbone)
            if not path.is_file() and not self.cfg.train_missing:
                raise FileNotFoundError(f"{path}: no 6DGS module for {self.run}; run `reloc-6dgs --run {self.run}` "
                                        "or pass --train-missing")  # fmt: skip
            if path.is_file():
                model = load_sixdgs(path, self.cfg.device)
            else:
                scene = GaussianScene.from_model(self.pipeline.model)
                views = views_from_submap(self.entry.path)
                backbone = make_backbone(self.cfg.sixdgs.backbone, self.cfg.sixdgs.short_side, device=self.cfg.device)
                model = train_sixdgs(scene, views, backbone, path, self.cfg.sixdgs, self.cfg.sixdgs_train,
                                     self.cfg.device, source={"run_config": str(self.run), "checkpoint_step": self.step})  # fmt: skip
            self._sixdgs = (model, make_backbone(model.cfg.backbone, model.cfg.short_side, device=self.cfg.device))
        return self._sixdgs

    @torch.no_grad()
    def _render(self, cam) -> tuple[np.ndarray, np.ndarray]:
        """`(rgb [H, W, 3] uint8, depth [H, W] float64)` of one nerfstudio camera; depth is z-depth in
        metres, 0 where the rendered opacity is below `min_accumulation`."""
        out = self.pipeline.model.get_outputs_for_camera(cam.to(self.pipeline.model.device))
        rgb = (out["rgb"].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        depth = out["depth"][..., 0] * (out["accumulation"][..., 0] > self.cfg.min_accumulation)
        return rgb, depth.cpu().numpy().astype(np.float64)

    def render(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The Gaussians from camera-to-submap `c2w_cv [4, 4]` (OpenCV axes) with pixel intrinsics
        `K`: `(rgb [height, width, 3] uint8, depth [height, width])` as `_render` (a
        `reloc.pose.refine.Renderer`)."""
        from nerfstudio.cameras.cameras import Cameras

        c2w_gl = torch.tensor(c2w_gl_from_cv(np.asarray(c2w_cv, np.float64))[:3], dtype=torch.float32)
        cam = Cameras(camera_to_worlds=c2w_gl[None], fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                      cy=float(K[1, 2]), width=int(width), height=int(height))  # fmt: skip
        return self._render(cam)

    def reference(self, frame: str) -> Reference:
        """Keyframe `frame` with the depth rendered from the Gaussians at its pose, read-only. The
        last REFERENCES_KEPT are kept: queries along a pass retrieve the same keyframes, and
        rendering their depth was half of PnP's time per query on the CPU."""
        if frame in self._references:
            self._references.move_to_end(frame)
            return self._references[frame]
        ref = self._references[frame] = self._reference(frame)
        for array in ref:
            array.setflags(write=False)
        if len(self._references) > REFERENCES_KEPT:
            self._references.popitem(last=False)
        return ref

    def _reference(self, frame: str) -> Reference:
        dm = self.pipeline.datamanager
        for dataset in (dm.train_dataset, dm.eval_dataset):
            names = [Path(p).stem for p in dataset.image_filenames]
            if frame in names:
                i = names.index(frame)
                cam = dataset.cameras[i : i + 1]
                _, depth = self._render(cam)
                image = np.asarray(Image.open(dataset.image_filenames[i]).convert("RGB"))
                K = cam.get_intrinsics_matrices()[0].numpy().astype(np.float64)
                c2w_gl = np.eye(4)
                c2w_gl[:3] = cam.camera_to_worlds[0].numpy()
                return Reference(image, K, c2w_cv_from_gl(c2w_gl), depth)
        raise KeyError(f"{self.run}: keyframe {frame!r} is in neither split of the run's data")


class TrainedSubmaps:
    """The runs under some folders, each loaded (`TrainedSubmap`) the first time it is asked for."""

    def __init__(self, map_root: Path, run_folders: list[Path], cfg: EvalConfig):
        self.entries = {e.name: e for e in load_map(map_root)}
        self.runs = find_runs(run_folders)
        self.cfg = cfg
        self._loaded: dict[tuple[str, str], TrainedSubmap] = {}

    @property
    def variants(self) -> list[str]:
        return sorted({v for _, v in self.runs})

    def get(self, name: str, variant: str) -> Optional[TrainedSubmap]:
        """Submap `name` as trained by `variant`, None when there is no such run."""
        if (name, variant) not in self.runs:
            return None
        if (name, variant) not in self._loaded:
            self._loaded[(name, variant)] = TrainedSubmap(self.runs[(name, variant)], self.entries[name], self.cfg)
        return self._loaded[(name, variant)]


def _records(path: Path) -> Iterator[dict]:
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                yield json.loads(line)


def evaluate(map_root: Path, retrieval: Path, run_folders: list[Path], out: Path, cfg: EvalConfig = EvalConfig(),
             queries_file: Optional[Path] = None, variants: Optional[list[str]] = None,
             submaps: Optional[TrainedSubmaps] = None) -> list[dict]:  # fmt: skip
    """Run (or resume) the evaluation; returns every record of `out/results.jsonl`. `submaps`: the
    loaded runs to use (and share with `render_panels`), by default loaded from `run_folders`."""
    out.mkdir(parents=True, exist_ok=True)
    config = json.loads(json.dumps(asdict(cfg), default=str))
    if not any(m.endswith("-refined") for m in cfg.methods):
        del config["refine"]  # unused, so it neither splits evaluations nor refuses ones from before it existed
    settings = {"map": str(Path(map_root).resolve()), "retrieval": str(Path(retrieval).resolve()), "config": config}
    settings_path = out / "eval_config.json"
    if settings_path.is_file() and json.loads(settings_path.read_text()) != settings:
        raise ValueError(f"{out}: holds an evaluation with other settings ({settings_path}); use another --out")
    settings_path.write_text(json.dumps(settings, indent=1))
    unknown = set(cfg.methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; choose from {METHODS}")

    submaps = submaps or TrainedSubmaps(map_root, run_folders, cfg)
    queries = {q.name: q for q in load_queries(map_root, queries_file, list(submaps.entries.values()))}
    ret = json.loads(Path(retrieval).read_text())
    by_query = {r["query"]: r for r in ret["queries"]}
    missing = sorted(set(queries) - set(by_query))
    if missing:
        raise ValueError(f"{retrieval}: has no candidates for queries {missing[:5]}; rerun reloc-retrieve on them")
    variants = variants or submaps.variants
    results_path = out / "results.jsonl"
    # Candidates per (variant, method, query), done or made now: a refined method starts from its base's.
    done = {(r["variant"], r["method"], r["query"]): r["candidates"] for r in _records(results_path)}
    todo = [(v, m, q) for v in variants for m in cfg.methods for q in queries if (v, m, q) not in done]
    # Built once, if used; the keyframes' features are extracted once, not once per query.
    matcher = functools.cache(lambda: CachingMatcher(make_matcher(cfg.pnp.matcher, **cfg.pnp.matcher_kwargs)))
    with open(results_path, "a") as sink, Progress() as bar:
        task = bar.add_task("relocalizing", total=len(todo))
        for variant, method, qname in todo:
            q = queries[qname]
            coarse = done.get((variant, method.removesuffix("-refined"), qname)) if method.endswith("-refined") else None
            candidates = _localize(q, by_query[qname], variant, method, submaps, matcher, cfg, coarse)
            done[(variant, method, qname)] = candidates
            record = {"variant": variant, "method": method, "query": qname, "revisit": q.revisit,
                      "relevant_submaps": list(q.relevant_submaps), "candidates": candidates}  # fmt: skip
            sink.write(json.dumps(record) + "\n")
            sink.flush()
            bar.advance(task)
    return list(_records(results_path))


def _localize(q: Query, retrieved: dict, variant: str, method: str, submaps: TrainedSubmaps, matcher,
              cfg: EvalConfig, coarse: Optional[list[dict]] = None) -> list[dict]:  # fmt: skip
    """One record's candidates. `coarse`: for a `-refined` method, its base method's candidates of
    this query when this evaluation has them; their estimates are refined instead of made again."""
    image = np.asarray(Image.open(q.image_path).convert("RGB"))
    K = q.intrinsics.K()
    gt = c2w_cv_from_gl(q.c2w_gl_world)
    base = method.removesuffix("-refined")
    known = {row["submap"]: row for row in coarse or [] if row["ms"] is not None}
    rows = []
    for cand in retrieved["candidates"][: cfg.top_k]:
        row = {"rank": cand["rank"], "submap": cand["submap"], "relevant": cand["submap"] in q.relevant_submaps,
               "ok": False, "t_err_m": None, "r_err_deg": None, "confidence": 0.0, "ms": None, "failure": "",
               "c2w_cv": None}  # fmt: skip
        sm = submaps.get(cand["submap"], variant)
        if sm is None:
            row["failure"] = f"no {variant} run of {cand['submap']}"
            rows.append(row)
            continue
        start = time.perf_counter()
        if cand["submap"] in known:
            prior = known[cand["submap"]]
            ok, conf, failure, spent_ms = prior["ok"], prior["confidence"], prior["failure"], prior["ms"]
            c2w = np.asarray(prior["c2w_cv"], np.float64) if ok else None
        else:
            ok, c2w, conf, failure = _estimate(image, K, base, cand, retrieved, sm, matcher, cfg)
            spent_ms = 0.0
        if ok and base != method:
            ref = refine_pose(image, K, c2w, sm.render, matcher(), cfg.refine, cfg.pnp)
            # A pose its render verified outranks every unverified one (the methods' confidences are <= 1).
            c2w, conf, row["refine"] = ref.c2w_cv, (1.0 + ref.inlier_share if ref.refined else conf), ref.rounds
        row["ms"] = spent_ms + 1e3 * (time.perf_counter() - start)  # a refined method's time includes its base's
        if ok:
            t, r = pose_errors(c2w, sm.entry.T_world_submap, gt)
            row.update(ok=True, t_err_m=t, r_err_deg=r, confidence=float(conf), c2w_cv=np.asarray(c2w).tolist())
        else:
            row["failure"] = failure
        rows.append(row)
    return rows


def _estimate(image: np.ndarray, K: np.ndarray, method: str, cand: dict, retrieved: dict, sm: TrainedSubmap,
              matcher, cfg: EvalConfig) -> tuple[bool, Optional[np.ndarray], float, str]:  # fmt: skip
    """`(ok, c2w_cv [4, 4] in the candidate submap's frame, confidence, failure)` of one base method."""
    if method.startswith("6dgs"):
        model, backbone = sm.sixdgs()
        est = estimate_pose(model, backbone(image[None]), torch.tensor(K, device=cfg.device), method.split("-")[1])
        return est.ok, est.c2w_cv, est.confidence, est.failure
    frames = [f["frame"] for f in retrieved["top_frames"] if f["submap"] == cand["submap"]][: cfg.pnp_references]
    res = estimate_pose_pnp(image, K, [sm.reference(f) for f in frames or [cand["best_frame"]]], cfg.pnp, matcher())
    conf = res.num_inliers / max(1, res.num_correspondences) if res.ok else 0.0
    return res.ok, res.c2w_cv, conf, res.failure or ""
