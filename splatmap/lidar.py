"""A fixed LiDAR cloud as a nearest-neighbour index: a KD-tree on a CPU, sync-free cell tables on
CUDA (used by the Chamfer terms of `regsplatfacto.losses` and by anything that matches points to
a submap's LiDAR)."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor


class LidarCloud:
    """A fixed LiDAR cloud `[N, 3]` (submap frame) for nearest-neighbour matching.

    On a CPU, matches come from a KD-tree. On CUDA, with no host sync and no data-dependent shapes:
    queries near the cloud (in a band of cells twice the point spacing around it) take the nearest
    of the `k` cloud points nearest to their cell's centre, looked up in a table built once (exact
    for >99 % of such queries). The others (floaters) take the nearest point of a voxel subsample
    of the cloud (at most `coarse_points`, by brute force), refined among the `k` candidates of that
    point's cell: never farther than the exact neighbour plus the subsample's voxel diagonal
    (`coarse_bound`), and most often exact.
    """

    def __init__(self, xyz: Tensor, k: int = 8, coarse_points: int = 8192):
        self.xyz = xyz
        self.k = k
        self.coarse_points = coarse_points
        self.tree = cKDTree(xyz.detach().cpu().numpy())
        self._tables = None

    def on(self, device) -> Tensor:
        """The cloud on `device`, moved there once."""
        if self.xyz.device != torch.device(device):
            self.xyz = self.xyz.to(device)
        return self.xyz

    def nearest(self, points: Tensor, method: str = "auto") -> Tensor:
        """The cloud's nearest point `[M, 3]` to each of `points [M, 3]` (no gradient). `method`:
        "kdtree" (exact), "grid" (the lookup tables) or "auto" (the tables on CUDA)."""
        cloud = self.on(points.device)
        if method == "grid" or (method == "auto" and points.is_cuda):
            return cloud[self._grid_nearest(points.detach())]
        _, idx = self.tree.query(points.detach().cpu().numpy())
        return cloud[torch.from_numpy(idx).to(points.device)]

    def _build_tables(self, device, dtype) -> dict:
        pts = self.tree.data
        k = min(self.k, len(pts))
        sample = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), 20000), replace=False)]
        fine = max(2.0 * float(np.median(self.tree.query(sample, k=2)[0][:, 1])), 1e-3)
        lo = pts.min(0) - 2.0 * fine
        dims = np.ceil((pts.max(0) + 2.0 * fine - lo) / fine).astype(np.int64) + 1
        # The band: every cell holding a point, and its 26 neighbours.
        occupied = np.unique(np.floor((pts - lo) / fine).astype(np.int64), axis=0)
        offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
        band_ijk = np.unique((occupied[:, None] + offsets[None]).reshape(-1, 3), axis=0)
        band = (band_ijk * [dims[1] * dims[2], dims[2], 1]).sum(-1)  # sorted, as band_ijk is
        cand = self.tree.query(lo + (band_ijk + 0.5) * fine, k=k)[1].reshape(len(band), -1)
        # The floaters' subsample: one point per voxel, the voxel doubled until few enough remain.
        size = fine
        while True:
            _, first = np.unique(np.floor((pts - lo) / size).astype(np.int64), axis=0, return_index=True)
            if len(first) <= self.coarse_points:
                break
            size *= 2.0
        self.coarse_bound = float(np.sqrt(3.0) * size)
        return {
            "lo": torch.as_tensor(lo, dtype=dtype, device=device),
            "fine": fine,
            "dims": torch.as_tensor(dims, device=device),
            "band": torch.as_tensor(band, device=device),
            "cand": torch.as_tensor(cand, dtype=torch.int32, device=device),
            "coarse": torch.as_tensor(np.sort(first), device=device),
        }

    def _grid_nearest(self, q: Tensor, chunk: int = 16384, seeds: int = 4) -> Tensor:
        """Indices `[M]` into the cloud of the matches of `q [M, 3]` (see the class docstring)."""
        if self._tables is None or self._tables["band"].device != q.device:
            self._tables = self._build_tables(q.device, q.dtype)
        coarse = self.xyz[self._tables["coarse"]]
        seeds = min(seeds, len(coarse))
        out = []
        for s in range(0, len(q), chunk):  # bounds the [chunk, coarse_points] distance matrix
            part = q[s : s + chunk]
            pos, in_band = self._cell(part)
            # Floaters: the cells of the `seeds` nearest subsample points (always in the band), and those points.
            seed = self._tables["coarse"][torch.cdist(part, coarse).topk(seeds, dim=1, largest=False).indices]
            seed_pos, _ = self._cell(self.xyz[seed.reshape(-1)])
            pos = torch.where(in_band[:, None], pos[:, None], seed_pos.reshape(seed.shape))  # [m, seeds]
            options = torch.cat([self._tables["cand"][pos].long().flatten(1), seed], dim=1)  # [m, seeds * (k + 1)]
            d = (self.xyz[options] - part[:, None]).norm(dim=-1)
            out.append(options.gather(1, d.argmin(dim=1, keepdim=True))[:, 0])
        return torch.cat(out)

    def _cell(self, p: Tensor) -> tuple[Tensor, Tensor]:
        """Row of the band table `[M]` for the cells of `p [M, 3]`, and whether the cell is in the band."""
        t = self._tables
        ijk = torch.minimum(((p - t["lo"]) / t["fine"]).floor().long().clamp_min(0), t["dims"] - 1)
        key = (ijk[:, 0] * t["dims"][1] + ijk[:, 1]) * t["dims"][2] + ijk[:, 2]
        pos = torch.searchsorted(t["band"], key).clamp_max(len(t["band"]) - 1)
        return pos, t["band"][pos] == key
