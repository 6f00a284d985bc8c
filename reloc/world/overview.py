"""Top-down overview of a world: hillshade, mapping path, submap footprints, queries by revisit type."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LightSource  # noqa: E402

from reloc.world.terrain import HeightField  # noqa: E402

QUERY_COLOURS = {"reverse": "tab:orange", "crossing": "tab:green", "parallel": "tab:red", "repeat": "tab:purple"}


def submap_box(keyframes_xy_submap: np.ndarray, T_world_submap: np.ndarray, pad: float = 2.0) -> np.ndarray:
    """World-xy corners `[4, 2]` of the box around a submap's keyframe positions (its own frame), padded."""
    lo, hi = keyframes_xy_submap.min(0) - pad, keyframes_xy_submap.max(0) + pad
    corners = np.array([[lo[0], lo[1], 0, 1], [hi[0], lo[1], 0, 1], [hi[0], hi[1], 0, 1], [lo[0], hi[1], 0, 1]])
    return (corners @ T_world_submap.T)[:, :2]


def plot_overview(
    path: Path,
    terrain: HeightField,
    mapping_xy: np.ndarray,
    revisits: list[tuple[np.ndarray, str]],
    submaps: list[tuple[str, np.ndarray]],
    queries: list[tuple[np.ndarray, str]],
    title: str,
    sun_azimuth_deg: float,
    sun_elevation_deg: float,
) -> None:
    """Write a PNG. `revisits`: (path xy, revisit type); `submaps`: (name, box `[4, 2]` world xy);
    `queries`: (camera xy, revisit type)."""
    everything = np.concatenate([mapping_xy] + [xy for xy, _ in revisits])
    pad = 0.1 * max(np.ptp(everything[:, 0]), np.ptp(everything[:, 1]), 30.0)
    xlim = (everything[:, 0].min() - pad, everything[:, 0].max() + pad)
    ylim = (everything[:, 1].min() - pad, everything[:, 1].max() + pad)
    x0, x1, y0, y1 = terrain.extent
    c0, c1 = (int(np.clip((v - x0) / terrain.dx, 0, terrain.z.shape[1] - 1)) for v in xlim)
    r0, r1 = (int(np.clip((v - y0) / terrain.dx, 0, terrain.z.shape[0] - 1)) for v in ylim)
    step = max(1, max(r1 - r0, c1 - c0) // 1200)
    z = terrain.z[r0 : r1 + 1 : step, c0 : c1 + 1 : step]
    ext = (x0 + c0 * terrain.dx, x0 + c1 * terrain.dx, y0 + r0 * terrain.dx, y0 + r1 * terrain.dx)
    ls = LightSource(azdeg=sun_azimuth_deg, altdeg=max(sun_elevation_deg, 20.0))
    shade = ls.hillshade(z, vert_exag=2.0, dx=terrain.dx * step, dy=terrain.dx * step)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    fig, ax = plt.subplots(figsize=(9, min(max(9 * aspect, 3.0), 12) + 0.8), dpi=110)
    ax.imshow(shade, cmap="gray", origin="lower", extent=ext, vmin=0, vmax=1)
    cs = ax.contour(
        np.linspace(ext[0], ext[1], z.shape[1]),
        np.linspace(ext[2], ext[3], z.shape[0]),
        z,
        levels=10,
        colors="white",
        linewidths=0.4,
        alpha=0.6,
    )
    ax.clabel(cs, fontsize=6, fmt="%.0f m")
    for xy, kind in revisits:
        ax.plot(xy[:, 0], xy[:, 1], color=QUERY_COLOURS[kind], lw=0.7, alpha=0.6)
    ax.plot(mapping_xy[:, 0], mapping_xy[:, 1], color="tab:blue", lw=1.8, label="mapping pass")
    ax.annotate("start", mapping_xy[0], color="tab:blue", fontsize=8, xytext=(4, 4), textcoords="offset points")
    for name, box in submaps:
        closed = np.vstack([box, box[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="cyan", lw=0.9)
        ax.annotate(name.replace("submap_", "S"), box.mean(0), color="cyan", fontsize=7, ha="center", va="center")
    for kind, colour in QUERY_COLOURS.items():
        pts = np.array([xy for xy, k in queries if k == kind])
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], s=10, color=colour, label=f"queries: {kind} ({len(pts)})", zorder=3)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="best", fontsize=7, framealpha=0.8)
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
