"""6DGS (Bortolon et al., ECCV 2024), our implementation: the query's pose from rays cast by the
Gaussians, scored against the query's patch features by attention (paper Sec. 4; where and why
it departs from the published code is said at each place).

One module per submap (`SixDGS`): a ray encoder psi(o, d, c) and a single-head scorer. For a query
with patch tokens `F [M, C]` and ray keys `K [N, d]`:
    logits = (W_q [F || PE]) (W_k psi)^T / sqrt(d)            [M, N]
    A      = softmax over rays;  s_hat_j = sum_i A_ij         (sum_j s_hat_j = M)
The pose (`estimate_pose`) comes from the top-k rays, one per Gaussian:
- `paper`: the camera centre by score-weighted least squares on the lines (as the paper's
  Eq. 17 states; the published code drops the weights), the optical axis as the negated weighted
  mean ray direction and the roll from an up vector. The published code learns that up vector with
  a 13.5 M-parameter head whose target is the keyframes' mean y-axis, a constant; we use the
  constant itself.
- `improved`: a robust (RANSAC + IRLS) score-weighted centre; the rotation from ray-pixel
  correspondences given the centre (RANSAC + Kabsch on bearings), each ray matched to the patch
  where its Gaussian appears (a soft argmax over patches of a second, match attention, trained by a
  correspondence loss); then PnP on the Gaussian-patch matches of more Gaussians, refined by
  Levenberg-Marquardt from that line pose (no RANSAC: the line pose is its start), kept when it
  finds enough inliers near the line centre (the line solution stays otherwise). A confidence
  in [0, 1] ranks candidate submaps: the PnP inlier fraction, or the product of the centre's and
  the rotation's inlier fractions when PnP was not kept.

Frames: positions enter the encoder normalised by the submap's keyframe extent (`centre`,
`scale`), so the Fourier features and the target width mean the same in any submap; poses come
out in the submap frame (metres), camera axes OpenCV.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn

from reloc.pose.backbone import PatchFeatures
from reloc.pose.estimator import PoseResult
from reloc.pose.pnp import refine_pnp
from reloc.pose.rays import RayConfig, RaySet
from reloc.pose.solvers import (
    DegenerateLinesError,
    DegenerateRotationError,
    c2w_from_rotation_centre,
    centre_from_lines,
    robust_centre_from_lines,
    rotation_from_correspondences,
)

Mode = Literal["paper", "improved"]


@dataclass(frozen=True)
class SixDGSConfig:
    backbone: str = "effnet_lite0"
    short_side: int = 256
    """Images are resized (aspect kept) to this short side before the backbone."""
    rays: RayConfig = field(default_factory=RayConfig)
    width: int = 512
    """Ray-encoder MLP width (paper: 512)."""
    dim: int = 384
    """Attention dimension (paper: DINOv2-S's 384)."""
    pos_freqs: int = 8
    dir_freqs: int = 8
    rgb_freqs: int = 6
    grid_freqs: int = 3
    """Fourier frequencies (2^0 .. 2^(F-1), no pi, as the paper) of positions, directions, colours
    and patch rows/columns."""
    top_k: int = 100
    """Rays used in the solve, at most one per Gaussian (paper: 100)."""
    centre_threshold: float = 0.03
    """improved: inlier distance of a line to the centre, as a fraction of the submap's extent."""
    rotation_threshold_patches: float = 1.5
    """improved: inlier angle of a correspondence, in patch widths of the query."""
    pnp_top_k: int = 200
    """improved: rays (one per Gaussian, best scores) whose Gaussian-patch matches feed the PnP step."""
    pnp_threshold_patches: float = 1.0
    """improved: PnP inlier reprojection error, in patch widths of the query."""
    pnp_min_inliers: int = 15
    pnp_min_inlier_fraction: float = 0.3
    pnp_max_shift: float = 0.4
    """improved: PnP is kept only when its centre lies within this fraction of the submap's extent
    of the line solution's (a learned match that overfits the keyframes fails this)."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SixDGSConfig:
        return cls(**{**d, "rays": RayConfig(**d["rays"])})


def fourier(x: Tensor, n_freqs: int) -> Tensor:
    """`[..., D] -> [..., 2 D F]`: sin(2^k x) and cos(2^k x), k = 0 .. F-1."""
    scaled = x[..., None, :] * (2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype))[:, None]
    return torch.cat([scaled.sin(), scaled.cos()], dim=-2).flatten(-2)


def grid_encoding(h: int, w: int, n_freqs: int, device) -> Tensor:
    """`[h*w, 2 + 4 F]` patch positions: (row, col) in [-1, 1] and their Fourier features."""
    rows, cols = torch.linspace(-1, 1, h, device=device), torch.linspace(-1, 1, w, device=device)
    pos = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(-1, 2)
    return torch.cat([pos, fourier(pos, n_freqs)], dim=-1)


class RayEncoder(nn.Module):
    """psi(o, d, c): `[N, 9 + 6 (Fp + Fd) + 6 Fc]` features -> `[N, out]`, with a skip of the input."""

    def __init__(self, cfg: SixDGSConfig):
        super().__init__()
        self.cfg = cfg
        n_in = 9 + 6 * (cfg.pos_freqs + cfg.dir_freqs + cfg.rgb_freqs)
        self.head = nn.Sequential(nn.Linear(n_in, cfg.width), nn.ReLU(), nn.Linear(cfg.width, cfg.width), nn.ReLU())
        self.tail = nn.Sequential(nn.Linear(cfg.width + n_in, cfg.width), nn.ReLU(), nn.Linear(cfg.width, cfg.dim))

    def forward(self, origins_n: Tensor, directions: Tensor, colours: Tensor) -> Tensor:
        c = self.cfg
        x = torch.cat(
            [
                origins_n,
                directions,
                colours,
                fourier(origins_n, c.pos_freqs),
                fourier(directions, c.dir_freqs),
                fourier(colours, c.rgb_freqs),
            ],
            dim=-1,
        )
        return self.tail(torch.cat([self.head(x), x], dim=-1))


class SixDGS(nn.Module):
    """The per-submap 6DGS module, with its ray set and frame normalisation as buffers."""

    def __init__(self, cfg: SixDGSConfig, feature_dim: int, rays: RaySet, centre: Tensor, scale: float, up_cv: Tensor):
        """`rays`: the submap's `RaySet`; `centre [3]`, `scale`: the keyframe extent (submap frame,
        metres) that normalises positions; `up_cv [3]`: the keyframes' mean camera y-axis (OpenCV
        "down") in the submap frame, the `paper` mode's roll reference."""
        super().__init__()
        self.cfg = cfg
        for name, t in rays._asdict().items():
            self.register_buffer(f"ray_{name}", t.clone())
        self.register_buffer("centre", centre.float().clone())
        self.register_buffer("scale", torch.tensor(float(scale)))
        self.register_buffer("up_cv", torch.nn.functional.normalize(up_cv.float(), dim=0))
        self.ray_encoder = RayEncoder(cfg)
        n_grid = 2 + 4 * cfg.grid_freqs
        self.image_norm = nn.LayerNorm(feature_dim)
        self.query = nn.Linear(feature_dim + n_grid, cfg.dim)
        self.key = nn.Linear(cfg.dim, cfg.dim)
        # A second projection pair for the ray-to-patch correspondences: the scores' softmax runs
        # over rays and the correspondences' over patches, and one dot product serving both learns
        # neither well.
        self.match_query = nn.Linear(feature_dim + n_grid, cfg.dim)
        self.match_key = nn.Linear(cfg.dim, cfg.dim)
        for lin in (self.query, self.key, self.match_query, self.match_key):  # as the paper's attention
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)
        self._keys: Tensor | None = None  # cached at inference: the keys depend on the submap only

    @property
    def rays(self) -> RaySet:
        return RaySet(self.ray_origins, self.ray_directions, self.ray_colours, self.ray_gaussian, self.ray_means)

    def normalise(self, points: Tensor) -> Tensor:
        return (points - self.centre) / self.scale

    def ray_keys(self) -> tuple[Tensor, Tensor]:
        """`([N, dim], [N, dim])` score and match keys of all rays (cached outside training)."""
        if not self.training and self._keys is not None:
            return self._keys
        psi = self.ray_encoder(self.normalise(self.ray_origins), self.ray_directions, self.ray_colours)
        keys = (self.key(psi), self.match_key(psi))
        self._keys = None if self.training else keys
        return keys

    def train(self, mode: bool = True):
        if mode:  # the parameters will change
            self._keys = None
        return super().train(mode)

    def load_state_dict(self, *args, **kwargs):
        self._keys = None
        return super().load_state_dict(*args, **kwargs)

    def tokens(self, patches: PatchFeatures) -> Tensor:
        """`[B, M, C + grid]` the patches' features, normalised, with their grid position encoding."""
        h, w = patches.grid
        grid = grid_encoding(h, w, self.cfg.grid_freqs, patches.features.device)
        return torch.cat([self.image_norm(patches.features), grid.expand(patches.features.shape[0], -1, -1)], -1)

    def score_logits(self, tokens: Tensor) -> Tensor:
        """`[B, M, N]` scaled dot products of the patch queries with all ray keys (the ray scores'
        softmax runs over rays)."""
        return self.query(tokens) @ self.ray_keys()[0].T * self.cfg.dim**-0.5

    def match_logits(self, tokens: Tensor, rays: Tensor | None = None) -> Tensor:
        """`[B, M, K]` the same for the ray-to-patch correspondences (softmax over patches), for the
        rays `rays [K]` (all when None)."""
        keys = self.ray_keys()[1]
        return self.match_query(tokens) @ (keys if rays is None else keys[rays]).T * self.cfg.dim**-0.5

    def logits(self, patches: PatchFeatures) -> tuple[Tensor, Tensor]:
        """`(scores, matches)`, each `[B, M, N]`: `score_logits` and `match_logits` of all rays."""
        tokens = self.tokens(patches)
        return self.score_logits(tokens), self.match_logits(tokens)


def ray_scores(logits: Tensor) -> Tensor:
    """`s_hat [..., N]`: each patch's softmax over the rays, summed over patches (`[..., M, N]` in)."""
    return logits.softmax(dim=-1).sum(dim=-2)


def top_rays_one_per_gaussian(scores: Tensor, gaussian: Tensor, k: int) -> Tensor:
    """Indices `[<=k]` of the best-scored rays, keeping only each Gaussian's best ray (paper Sec. 4.5,
    which the published code does not enforce)."""
    best = torch.full((int(gaussian.max()) + 1,), -float("inf"), dtype=scores.dtype, device=scores.device)
    best.scatter_reduce_(0, gaussian, scores, reduce="amax")
    is_best = scores >= best[gaussian]
    ray = torch.arange(len(scores), device=scores.device)
    first = torch.full_like(best, len(scores), dtype=torch.long).scatter_reduce_(
        0, gaussian[is_best], ray[is_best], "amin"
    )
    winners = first[first < len(scores)]
    return winners[scores[winners].topk(min(k, len(winners))).indices]


def soft_argmax_pixels(logits_col: Tensor, patches: PatchFeatures) -> Tensor:
    """Where each ray's Gaussian appears: `logits_col [M, k]` (patch logits of k rays) -> `[k, 2]`
    original-image pixels, the softmax-weighted mean of the patch centres in the 3x3 patches around
    each column's best patch."""
    h, w = patches.grid
    p = logits_col.softmax(dim=0).T.reshape(-1, h, w)  # [k, h, w]
    best = p.flatten(1).argmax(dim=1)
    r, c = best // w, best % w
    rows = torch.arange(h, device=p.device)[None, :, None]
    cols = torch.arange(w, device=p.device)[None, None, :]
    window = ((rows - r[:, None, None]).abs() <= 1) & ((cols - c[:, None, None]).abs() <= 1)
    p = p * window
    p = p / p.flatten(1).sum(1).clamp_min(1e-12)[:, None, None]
    return p.flatten(1) @ patches.pixels  # [k, 2]


def _failure(mode: str, reason: str) -> PoseResult:
    return PoseResult.failed(reason, mode=mode)


@torch.no_grad()
def estimate_pose(
    model: SixDGS,
    patches: PatchFeatures,
    K: Tensor,
    mode: Mode = "improved",
    generator: np.random.Generator | None = None,
) -> PoseResult:
    """The pose of the one image in `patches` in `model`'s submap, with the confidence of the
    module docstring (`paper`: the top rays' share of the score mass). Diagnostics: `mode`, the
    solvers' inlier fractions and residuals, `solver` (`improved`: "pnp" or "lines").

    Args:
        patches: the query's `PatchFeatures` (B = 1) from the model's backbone.
        K: `[3, 3]` the query's pixel intrinsics (centres at +0.5; any device); only `improved` uses it.
    """
    if mode not in ("paper", "improved"):
        raise ValueError(f"mode must be 'paper' or 'improved', got {mode!r}")
    if patches.features.shape[0] != 1:
        raise ValueError(f"estimate_pose takes one image, got {patches.features.shape[0]}")
    model.eval()
    cfg = model.cfg
    tokens = model.tokens(patches)
    logits = model.score_logits(tokens)[0]  # [M, N]
    scores = ray_scores(logits)
    rays = model.rays
    # One ranking serves both: the top_k solve rays are the head of the (sorted) PnP rays.
    ranked = top_rays_one_per_gaussian(
        scores, rays.gaussian, max(cfg.top_k, cfg.pnp_top_k if mode == "improved" else 0)
    )
    top = ranked[: cfg.top_k]
    # The solvers work on a few hundred rays: many small steps, faster in NumPy on the host than as
    # torch ops or GPU launches.
    o, d, w = (x[top].double().cpu().numpy() for x in (rays.origins, rays.directions, scores))
    M = logits.shape[0]
    details = {"mode": mode, "top_score_share": float(w.sum() / M), "rays": int(len(scores)), "top_k": int(len(top))}
    try:
        if mode == "paper":
            centre = centre_from_lines(o, d, w)
            front = ((centre - o) * d).sum(-1) > 0  # rays that point at the centre found
            wf = w * front
            if float(wf.sum()) <= 0:
                return _failure(mode, "no top ray points towards the centre found")
            z = (wf[:, None] * d).sum(0)
            z = -z / np.linalg.norm(z)
            x = np.cross(model.up_cv.double().cpu().numpy(), z)
            if float(np.linalg.norm(x)) < 1e-6:
                return _failure(mode, "optical axis parallel to the up reference")
            x = x / np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z], axis=1)  # columns: camera axes in the submap frame
            confidence = details["top_score_share"]
        else:
            rc = robust_centre_from_lines(
                o, d, w, threshold=cfg.centre_threshold * float(model.scale), generator=generator
            )
            centre = rc.centre
            details.update(centre_inlier_fraction=rc.inlier_fraction, centre_residual_m=rc.residual)
            pix = (
                soft_argmax_pixels(model.match_logits(tokens, ranked)[0], patches).double().cpu().numpy()
            )  # [len(ranked), 2]
            means = rays.means[ranked].double().cpu().numpy()
            patch_px = float((patches.pixels[1] - patches.pixels[0]).abs().max()) if M > 1 else 1.0
            Kh = torch.as_tensor(K).double().cpu().numpy()  # on the host, with the solvers
            thr = float(np.degrees(np.arctan(cfg.rotation_threshold_patches * patch_px / float(Kh[0, 0]))))
            rot = rotation_from_correspondences(
                centre, means[: len(top)], pix[: len(top)], Kh, w, threshold_deg=thr, generator=generator
            )
            R = rot.rotation
            confidence = rc.inlier_fraction * rot.inlier_fraction
            details.update(
                rotation_inlier_fraction=rot.inlier_fraction,
                rotation_residual_deg=rot.residual_deg,
                rotation_threshold_deg=thr,
            )
            # PnP on the matches of more Gaussians, refined from the line pose (no RANSAC: the line
            # pose is the start), kept when it agrees with the line centre.
            pnp = refine_pnp(
                means[: cfg.pnp_top_k],
                pix[: cfg.pnp_top_k],
                Kh,
                c2w_from_rotation_centre(R, centre),
                reprojection_px=cfg.pnp_threshold_patches * patch_px,
                min_inliers=cfg.pnp_min_inliers,
            )
            n_inliers, n_corr = pnp.diagnostics["inliers"], pnp.diagnostics["correspondences"]
            frac = n_inliers / max(1, n_corr)
            shift = float(np.linalg.norm(pnp.c2w_cv[:3, 3] - centre)) if pnp.ok else float("inf")
            details.update(pnp_inliers=n_inliers, pnp_correspondences=n_corr, pnp_shift_m=shift)
            if pnp.ok and frac >= cfg.pnp_min_inlier_fraction and shift <= cfg.pnp_max_shift * float(model.scale):
                details["solver"] = "pnp"
                return PoseResult(pnp.c2w_cv, frac, diagnostics=details)
            details.update(
                pnp_failure=pnp.failure or "inlier fraction or shift from the line centre out of bounds", solver="lines"
            )
    except (DegenerateLinesError, DegenerateRotationError) as err:
        return _failure(mode, str(err))
    c2w = c2w_from_rotation_centre(R, centre)
    if not np.all(np.isfinite(c2w)):
        return _failure(mode, "non-finite pose")
    return PoseResult(c2w, float(confidence), diagnostics=details)
