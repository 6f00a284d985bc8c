"""Geometric verification of retrieved candidates: the first `top_k` candidate submaps of a query
re-ranked by how many local matches between the query and the candidate's best-retrieved
keyframes agree with one epipolar geometry (a fundamental matrix fitted by RANSAC).

A global descriptor scores a whole image; on self-similar terrain a far-away place can score as
high as the right one. Two views of the same ground share local features whose positions obey one
epipolar geometry, and views of different places do not, so the verified inliers separate
candidates the descriptor cannot. Candidates with at least `min_inliers` come first, by inliers;
the others keep their retrieval order after them. This is the re-ranking stage of hloc-style
pipelines, with the PnP baseline's matcher (`reloc.pose.features`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rich.progress import track

from reloc.pose.features import Features, Matcher, make_matcher
from reloc.retrieval.descriptors import read_rgb
from splatmap.mapdata import load_map
from splatmap.submap import load_submap


@dataclass(frozen=True)
class VerifyConfig:
    top_k: int = 0
    """Candidates re-ranked per query (0: no verification)."""
    frames: int = 2
    """Of each candidate, its best-retrieved keyframes matched with the query (its `best_frame`
    first); the candidate's inliers are the best of theirs."""
    matcher: str = "aliked-lightglue"
    """A `reloc.pose.features` matcher."""
    ransac_px: float = 3.0
    """Distance to the epipolar line under which a match is an inlier (pixels)."""
    min_inliers: int = 15
    """A candidate with fewer inliers is not verified."""
    max_side: int = 0
    """Images are matched shrunk to at most this many pixels on their longer side (0: as they
    are); `ransac_px` is in those pixels."""

    def __post_init__(self):
        if self.top_k < 0 or self.frames < 1 or self.min_inliers < 8:
            raise ValueError(
                f"VerifyConfig: top_k >= 0, frames >= 1 and min_inliers >= 8 (a fundamental matrix) are needed, "
                f"got {self.top_k}, {self.frames}, {self.min_inliers}"
            )


def epipolar_inliers(a: np.ndarray, b: np.ndarray, ransac_px: float) -> int:
    """Matches of keypoints `a [M, 2]` to `b [M, 2]` consistent with one fundamental matrix
    (OpenCV's RANSAC; its USAC variants assert on degenerate samples), 0 when fewer than 8."""
    if len(a) < 8:
        return 0
    _, mask = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, ransac_px, 0.999, 2000)
    return 0 if mask is None else int(mask.sum())


def verify_candidates(
    results: list[dict], map_root: Path, cfg: VerifyConfig, matcher: Matcher | None = None
) -> list[dict]:
    """`reloc.retrieval.retrieve.retrieve_queries`'s results with each query's first `cfg.top_k`
    candidates re-ranked (module docstring). Each verified candidate gains `inliers`, the frame
    they came from (`verified_frame`) and its `retrieval_rank`; `first_relevant_rank` follows the
    new order; `verify_ms` is the query's verification time."""
    if cfg.top_k == 0:
        return results
    matcher = matcher or make_matcher(cfg.matcher)
    images = {
        (entry.name, kf.name): kf.image_path
        for entry in load_map(map_root)
        for kf in load_submap(entry.path, check_images=False).keyframes
    }
    keyframe_features: dict[tuple[str, str], Features] = {}  # queries of one place retrieve the same keyframes
    out = []
    for r in track(results, description="verifying candidates"):
        start = time.perf_counter()
        query = matcher.extract(read_rgb(Path(r["image"]), max_side=cfg.max_side))
        head = [dict(c) for c in r["candidates"][: cfg.top_k]]
        for c in head:
            frames = [c["best_frame"]] + [
                f["frame"] for f in r["top_frames"] if f["submap"] == c["submap"] and f["frame"] != c["best_frame"]
            ]
            best, best_frame = 0, None
            for frame in frames[: cfg.frames]:
                if (c["submap"], frame) not in images:
                    raise KeyError(f"{map_root}: no keyframe {frame!r} in {c['submap']} (retrieved for {r['query']})")
                key = (c["submap"], frame)
                if key not in keyframe_features:
                    keyframe_features[key] = matcher.extract(read_rgb(images[key], max_side=cfg.max_side))
                ref = keyframe_features[key]
                pairs = matcher.match(query, ref)
                n = epipolar_inliers(query.keypoints[pairs[:, 0]], ref.keypoints[pairs[:, 1]], cfg.ransac_px)
                if n > best:
                    best, best_frame = n, frame
            c.update(inliers=best, verified_frame=best_frame, retrieval_rank=c["rank"])
        verified = sorted((c for c in head if c["inliers"] >= cfg.min_inliers), key=lambda c: -c["inliers"])
        ordered = verified + [c for c in head if c["inliers"] < cfg.min_inliers] + r["candidates"][cfg.top_k :]
        candidates = [{**c, "rank": i} for i, c in enumerate(ordered, 1)]
        relevant = set(r["relevant_submaps"])
        out.append(
            {
                **r,
                "candidates": candidates,
                "first_relevant_rank": next((c["rank"] for c in candidates if c["submap"] in relevant), None),
                "verify_ms": round(1e3 * (time.perf_counter() - start), 3),
            }
        )
    return out
