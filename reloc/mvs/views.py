"""Source-view selection for multi-view stereo: for each reference keyframe, the k other keyframes
of the same submap whose poses make good stereo partners.

A partner needs a baseline inside a metric window (too short: no parallax; too long: little
overlap and strong perspective change) and an optical axis within a viewing-angle window of the
reference's (beyond it the views see different ground). Partners inside both windows are ranked
by how close their baseline is to the optimum (log-Gaussian) times how aligned their axes are
(cosine), as MVSNet / COLMAP-style selectors do; the best `num_sources` are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class NotEnoughSourceViews(ValueError):
    """A reference keyframe has fewer usable source views than the stereo backend needs."""


@dataclass(frozen=True)
class ViewSelectionConfig:
    num_sources: int = 6
    """Source views kept per reference (MVSAnywhere takes 7)."""
    min_sources: int = 2
    """Fewer usable sources than this is an error (one source cannot be checked for occlusion)."""
    min_baseline: float = 0.2
    """Metres between camera centres, at least."""
    max_baseline: float = 8.0
    """Metres between camera centres, at most."""
    optimal_baseline: float = 1.5
    """Metres; the ranking prefers baselines near this (the S3LI-like keyframe spacing)."""
    max_angle_deg: float = 35.0
    """Largest angle between the optical axes of reference and source."""


def select_sources(
    c2w_cv: np.ndarray, config: ViewSelectionConfig = ViewSelectionConfig(), names: list[str] | None = None
) -> list[list[int]]:
    """Source views for every reference view.

    c2w_cv: `[N, 4, 4]` camera-to-submap poses, OpenCV camera axes (x right, y down, z forward).
    Returns, for each reference i, up to `num_sources` indices j != i, best first. Raises
    `NotEnoughSourceViews` naming the keyframe (from `names`) when fewer than `min_sources` pass.
    """
    c2w_cv = np.asarray(c2w_cv, dtype=np.float64)
    centres = c2w_cv[:, :3, 3]
    axes = c2w_cv[:, :3, 2]  # optical axes in the submap frame
    baseline = np.linalg.norm(centres[:, None] - centres[None], axis=-1)  # [N, N]
    cos = np.clip(axes @ axes.T, -1.0, 1.0)
    ok = (baseline >= config.min_baseline) & (baseline <= config.max_baseline)
    ok &= cos >= np.cos(np.deg2rad(config.max_angle_deg))
    np.fill_diagonal(ok, False)
    with np.errstate(divide="ignore"):
        log_ratio = np.log(np.maximum(baseline, 1e-9) / config.optimal_baseline)
    score = np.where(ok, np.exp(-0.5 * (log_ratio / 0.5) ** 2) * cos, -np.inf)
    sources = []
    for i in range(len(c2w_cv)):
        order = [int(j) for j in np.argsort(-score[i], kind="stable") if ok[i, j]][: config.num_sources]
        if len(order) < config.min_sources:
            name = names[i] if names is not None else f"view {i}"
            raise NotEnoughSourceViews(
                f"{name}: {len(order)} usable source view(s), {config.min_sources} needed (baseline "
                f"{config.min_baseline}-{config.max_baseline} m, axes within {config.max_angle_deg} deg; "
                f"{len(c2w_cv)} keyframes in the submap)"
            )
        sources.append(order)
    return sources
