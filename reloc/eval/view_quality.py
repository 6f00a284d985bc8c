"""Novel-view quality at the queries' poses: each query's relevant submap rendered at the query's
ground-truth pose and compared with the query image, per variant, without any pose estimator.

This tests the map itself where relocalization needs it: a revisit sees the submap from a viewpoint
its keyframes did not have (beside, across or against the mapping pass), and every method that
matches against renders (PnP's keyframe depth, refinement, the novel-view references) can do no
better than the map draws there. Geometry-aware Gaussians should render these viewpoints better
than photometric ones.

Per (variant, query with a relevant submap), in the first relevant submap (the most overlapping)
that the variant has a run of: PSNR and SSIM over the query's ground pixels (its ground-truth depth
> 0; every pixel when the query has none), LPIPS over the image (None without the cached AlexNet
weights, `regsplatfacto.lpips`), `coverage`: the share of the ground pixels where the render is
opaque (its depth is trusted: accumulation above the evaluation's `min_accumulation`). Where the
query has ground-truth depth (generated worlds), the render's depth is checked too, since depth is
what the pose methods lift matches with: `depth_rel_err`, the median of |depth - true| / true over
the covered ground pixels, and `depth_ok`, the share of all ground pixels covered with a depth
within `DEPTH_TOLERANCE` of the truth (a map can cover the view with wrong geometry). Records
stream to `OUT/view_quality.jsonl` (a rerun resumes); a query none of whose relevant submaps is
trained gets a record with `submap` None, counted as `unrendered`.

Frames: the query's camera-to-submap `c2w_cv = inv(T_world_submap) @ c2w_cv_world`, OpenCV axes.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from rich.progress import Progress

from reloc.eval.report import UNLABELLED
from splatmap.camera import c2w_cv_from_gl, invert_rigid
from splatmap.mapdata import Query

METRICS = ("psnr", "ssim", "lpips", "coverage", "depth_rel_err", "depth_ok")
DEPTH_TOLERANCE = 0.05
"""`depth_ok`: a pixel's depth is right within this share of the true depth (0.5 m at 10 m)."""
TEXTURED = "+keyframe-texture"
"""Suffix of a variant rendered with its keyframes' colours on its map's depth (`TexturedMaps`)."""


class TexturedMaps:
    """`submaps` (a `TrainedSubmaps` or `IdealSubmaps`) whose variant `V + TEXTURED` is variant `V`
    rendered by `reloc.pose.textured` (depth and coverage are `V`'s; colours the keyframes')."""

    def __init__(self, submaps, cfg, device: str = "cpu"):
        self.submaps, self.cfg, self.device = submaps, cfg, device

    def get(self, name: str, variant: str):
        from reloc.pose.textured import textured

        if not variant.endswith(TEXTURED):
            return None
        sm = self.submaps.get(name, variant.removesuffix(TEXTURED))
        return None if sm is None else textured(sm, self.cfg, self.device)


def masked_psnr(render: np.ndarray, image: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 1) of `render` against `image` (`[H, W, 3]` uint8) over the pixels of `mask [H, W]`."""
    diff = (render.astype(np.float64) - image.astype(np.float64)) / 255.0
    mse = float((diff[mask] ** 2).mean()) if mask.any() else float("nan")
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))


def masked_ssim(render: np.ndarray, image: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM (11-px Gaussian window, torchmetrics') of `render` against `image` over `mask`."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    to = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None].double() / 255.0
    _, full = structural_similarity_index_measure(to(render), to(image), data_range=1.0, return_full_image=True)
    return float(full[0].mean(0).numpy()[mask].mean()) if mask.any() else float("nan")


class _LPIPS:
    """LPIPS of two uint8 images, None without the cached weights."""

    def __init__(self):
        from regsplatfacto.lpips import OfflineLPIPS

        self.metric = OfflineLPIPS()

    def __call__(self, render: np.ndarray, image: np.ndarray) -> float | None:
        to = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255.0
        value = float(self.metric(to(render), to(image)))
        return None if math.isnan(value) else value


def depth_accuracy(depth: np.ndarray, true: np.ndarray) -> dict[str, float | None]:
    """`{"depth_rel_err", "depth_ok"}` of a rendered z-depth `depth [H, W]` (0 = uncovered) against
    the true one `true [H, W]` (0 = no ground, sky) over the ground pixels, as the module says;
    None where there is no ground, or (`depth_rel_err`) no covered ground."""
    ground = true > 0
    if not ground.any():
        return {"depth_rel_err": None, "depth_ok": None}
    rel = np.abs(depth - true)[ground] / true[ground]
    covered = depth[ground] > 0
    return {
        "depth_rel_err": float(np.median(rel[covered])) if covered.any() else None,
        "depth_ok": float((covered & (rel <= DEPTH_TOLERANCE)).mean()),
    }


def _record(variant: str, q: Query, submap: str | None) -> dict:
    return {"variant": variant, "query": q.name, "revisit": q.revisit, "submap": submap} | dict.fromkeys(METRICS)


def view_quality(queries: Iterable[Query], submaps, variants: list[str], out: Path) -> list[dict]:
    """The records of `out/view_quality.jsonl`, made for every (variant, query with a relevant
    submap) not there yet; `submaps`: a `TrainedSubmaps` or `IdealSubmaps` (their `render`)."""
    path = out / "view_quality.jsonl"
    done = {(r["variant"], r["query"]) for r in _read(path)}
    todo = [(v, q) for v in variants for q in queries if q.relevant_submaps and (v, q.name) not in done]
    lpips = _LPIPS()
    with open(path, "a") as sink, Progress() as bar:
        task = bar.add_task("rendering at the queries' poses", total=len(todo))
        for variant, q in todo:
            sm = next((m for s in q.relevant_submaps if (m := submaps.get(s, variant)) is not None), None)
            row = _record(variant, q, None if sm is None else sm.entry.name)
            if sm is not None:
                image = np.asarray(Image.open(q.image_path).convert("RGB"))
                c2w_cv = invert_rigid(sm.entry.T_world_submap) @ c2w_cv_from_gl(q.c2w_gl_world)
                h, w = image.shape[:2]
                rgb, depth = sm.render(c2w_cv, q.intrinsics.K(), w, h)
                true = np.load(q.gt_depth_path) if q.gt_depth_path is not None else None
                ground = true > 0 if true is not None else np.ones((h, w), bool)
                row.update(
                    psnr=masked_psnr(rgb, image, ground),
                    ssim=masked_ssim(rgb, image, ground),
                    lpips=lpips(rgb, image),
                    coverage=float((depth[ground] > 0).mean()) if ground.any() else None,
                )
                if true is not None:
                    row.update(depth_accuracy(np.asarray(depth), true))
            sink.write(json.dumps(row) + "\n")
            sink.flush()
            bar.advance(task)
    return list(_read(path))


def _read(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def summarise_view_quality(records: list[dict]) -> dict:
    """`{VARIANT: {REVISIT: {"queries": n, "unrendered": m, METRIC: mean}}}` for each of `METRICS`:
    means over the rendered queries (None where none has the metric; records written before a
    metric existed have none)."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["variant"], r["revisit"] or UNLABELLED)].append(r)
    out: dict = {}
    for (variant, kind), recs in sorted(groups.items()):
        rendered = [r for r in recs if r["submap"] is not None]
        row = {"queries": len(recs), "unrendered": len(recs) - len(rendered)}
        for m in METRICS:
            values = [r[m] for r in rendered if r.get(m) is not None]
            row[m] = float(np.mean(values)) if values else None
        out.setdefault(variant, {})[kind] = row
    return out
