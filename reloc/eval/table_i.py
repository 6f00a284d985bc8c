"""The paper's Table I (reconstruction quality per training variant) and Fig. 4 (PSNR against
Chamfer) from `reloc-recon`'s JSON: `{config path: {"method", "submap", "chamfer", "psnr", "ssim",
"lpips" (or null), "gaussians", ...}}`."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

TABLE_I_ROWS = {  # ns-train method → the paper's row label, in the paper's order
    "regsplatfacto-photo": "3DGS",
    "regsplatfacto-mvsa": "3DGS + MVSA",
    "regsplatfacto-lidar": "3DGS + LiDAR",
    "regsplatfacto-chamfer-lidar": "3DGS + Chamfer + LiDAR",
    "regsplatfacto-mvsa-lidar": "3DGS + MVSA + LiDAR",
    "regsplatfacto": "3DGS + MVSA + LiDAR + Chamfer (ours)",
}


def table_i_rows(results: dict) -> list[dict]:
    """One row per method, means over its submaps: `{"method", "label", "submaps", "chamfer",
    "psnr", "ssim", "lpips" (None when no submap has it), "gaussians"}`, in the paper's order
    (methods it does not list after)."""
    by_method = defaultdict(list)
    for r in results.values():
        by_method[r["method"]].append(r)
    order = [m for m in TABLE_I_ROWS if m in by_method] + sorted(set(by_method) - set(TABLE_I_ROWS))
    rows = []
    for m in order:
        rs = by_method[m]
        lpips = [r["lpips"] for r in rs if r.get("lpips") is not None]
        rows.append(
            {
                "method": m,
                "label": TABLE_I_ROWS.get(m, m),
                "submaps": len(rs),
                **{k: float(np.mean([r[k] for r in rs])) for k in ("chamfer", "psnr", "ssim", "gaussians")},
                "lpips": float(np.mean(lpips)) if lpips else None,
            }
        )
    return rows


def plot_table_i(rows: list[dict], path: Path) -> None:
    """Bars of Chamfer (m, lower is better) and PSNR (dB, higher is better) per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 0.5 * len(rows) + 1.8))
    y = np.arange(len(rows))
    for ax, key, label in ((axes[0], "chamfer", "Chamfer to LiDAR (m) ↓"), (axes[1], "psnr", "PSNR (dB) ↑")):
        ax.barh(
            y, [r[key] for r in rows], color=["tab:red" if r["method"] == "regsplatfacto" else "tab:blue" for r in rows]
        )
        ax.set_yticks(y, [r["label"] for r in rows] if ax is axes[0] else [""] * len(rows), fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel(label)
        for yi, r in zip(y, rows, strict=True):
            ax.text(r[key], yi, f" {r[key]:.3f}" if key == "chamfer" else f" {r[key]:.2f}", va="center", fontsize=7)
    fig.suptitle("Table I: reconstruction quality, mean over submaps", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_psnr_vs_chamfer(results: dict, path: Path) -> None:
    """One point per trained submap, PSNR against Chamfer, coloured by variant (the paper's Fig. 4:
    photometric quality does not imply geometric accuracy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for row in table_i_rows(results):
        pts = [(r["chamfer"], r["psnr"]) for r in results.values() if r["method"] == row["method"]]
        ax.scatter(*zip(*pts, strict=True), label=row["label"], s=22)
    ax.set_xscale("log")
    ax.set_xlabel("Chamfer to LiDAR (m, log) ↓")
    ax.set_ylabel("PSNR on held-out keyframes (dB) ↑")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
