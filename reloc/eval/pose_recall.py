"""Pose errors in the world frame and relocalization recall (paper Table II).

An estimate is made in a candidate submap's frame; it is moved to the world frame with that
submap's `T_world_submap` before it is compared with the ground truth, so submaps with different
frames are compared on equal terms. Translation error: camera-centre distance (m); rotation error:
the angle of `R_gt^T R_est` (degrees). A query is recalled at (t, r) when both errors are within
the thresholds (inclusive); a missing estimate (failure) is never recalled.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from splatmap.camera import rotation_angle_deg

DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((10.0, 15.0), (2.0, 10.0))


def threshold_key(t_m: float, r_deg: float) -> str:
    """`(10, 15) -> "10m_15deg"`."""
    return f"{t_m:g}m_{r_deg:g}deg"


def pose_errors(
    c2w_cv_submap: np.ndarray, T_world_submap: np.ndarray, c2w_cv_world_gt: np.ndarray
) -> tuple[float, float]:
    """`(translation m, rotation deg)` of an estimate `c2w_cv_submap [4, 4]` (camera-to-submap,
    OpenCV) against the ground truth `c2w_cv_world_gt [4, 4]` (camera-to-world, OpenCV)."""
    est = T_world_submap @ c2w_cv_submap
    t = float(np.linalg.norm(est[:3, 3] - c2w_cv_world_gt[:3, 3]))
    return t, float(rotation_angle_deg(c2w_cv_world_gt[:3, :3], est[:3, :3]))


def recalled(t_err: float | None, r_err: float | None, t_m: float, r_deg: float) -> bool:
    """Within both thresholds (inclusive); None or non-finite errors (no estimate) are not."""
    if t_err is None or r_err is None or not (np.isfinite(t_err) and np.isfinite(r_err)):
        return False
    return t_err <= t_m and r_err <= r_deg


def recall(pairs: Iterable[tuple[float | None, float | None]], t_m: float, r_deg: float) -> float:
    """Fraction of `(t_err, r_err)` pairs recalled (one pair per query; None = no estimate)."""
    pairs = list(pairs)
    if not pairs:
        return float("nan")
    return sum(recalled(t, r, t_m, r_deg) for t, r in pairs) / len(pairs)


def pick(candidates: Sequence[dict], how: str, rank: int | None = None) -> dict | None:
    """One query's chosen candidate record (rank 1-based, `ok`, `confidence`), None if none:
    - "rank": the candidate of rank `rank` (None if absent or failed);
    - "confidence": the successful candidate the method trusts most (ties: the better rank)."""
    ok = [c for c in candidates if c.get("ok")]
    if how == "rank":
        return next((c for c in ok if c["rank"] == rank), None)
    if how == "confidence":
        return max(ok, key=lambda c: (c["confidence"], -c["rank"]), default=None)
    raise ValueError(f"how must be 'rank' or 'confidence', got {how!r}")


def select(candidates: Sequence[dict], how: str, rank: int | None = None) -> tuple[float | None, float | None]:
    """`(t_err, r_err)` of the candidate `pick` chooses (`t_err_m`, `r_err_deg`; None, None if
    none). Best-of-top-K depends on the thresholds: see `recall_best_of`."""
    c = pick(candidates, how, rank)
    return (None, None) if c is None else (c["t_err_m"], c["r_err_deg"])


def recall_best_of(per_query: Sequence[Sequence[dict]], k: int, t_m: float, r_deg: float) -> float:
    """Fraction of queries with at least one successful candidate of rank <= k within the thresholds."""
    if not per_query:
        return float("nan")
    hit = [
        any(c.get("ok") and c["rank"] <= k and recalled(c["t_err_m"], c["r_err_deg"], t_m, r_deg) for c in cands)
        for cands in per_query
    ]
    return sum(hit) / len(per_query)
