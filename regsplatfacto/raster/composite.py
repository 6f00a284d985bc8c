"""Tile-free alpha compositing of projected Gaussians over (Gaussian, pixel) pairs.

Only pairs inside each Gaussian's footprint are enumerated: the axis-aligned box of the ellipse
where its alpha reaches 1/255, cut to the 16-px tiles gsplat assigns it (so the pixel set is
exactly the one gsplat's CUDA kernel evaluates). Pairs are ordered per pixel by depth, composited
front to back with gsplat's rules (alpha <= 0.999, alpha < 1/255 skipped, stop before the
transmittance falls to 1e-4), and differentiated by a hand-written backward that also gathers
gsplat's `absgrad` (the sum over pixels of |dL/d means2d|).

Gaussians are handled as flat arrays of G entries (G = C*N unpacked, or nnz packed), each with the
camera it is seen in; pixels are flat indices into the C*H*W output.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
TRANSMITTANCE_MIN = 1e-4


class Pairs(NamedTuple):
    """Composited (Gaussian, pixel) pairs, sorted by pixel and, within a pixel, by depth."""

    gid: Tensor  # [M] int64 flat Gaussian index
    pix: Tensor  # [M] int64 flat pixel index into C*H*W
    seg: Tensor  # [M] int64 segment (= distinct pixel) of each pair
    seg_pix: Tensor  # [S] int64 flat pixel of each segment
    seg_last: Tensor  # [S] int64 index of the last pair of each segment
    alpha: Tensor  # [M] min(0.999, o * exp(-sigma))
    gauss: Tensor  # [M] exp(-sigma)
    t_excl: Tensor  # [M] transmittance in front of the pair
    t_final: Tensor  # [S] transmittance behind the last pair of each segment


def _footprints(means2d, conics, opacities, radii, width, height, tile_size):
    """Visible Gaussians and their footprints.

    Returns the flat indices `[V]` of the Gaussians that can reach alpha >= 1/255, their
    `reach = 2 ln(255 o)` (the alpha >= 1/255 region is `d^T conic d <= reach`), and their pixel
    box `lo [V, 2]`, `hi [V, 2]` (exclusive): the ellipse's bounding box padded by one pixel,
    cut to the tiles gsplat assigns the Gaussian (`[floor((mu - r) / ts), ceil((mu + r) / ts))`,
    evaluated as its kernel does) and to the image.
    """
    visible = ((radii > 0) & (opacities >= ALPHA_MIN)).nonzero().squeeze(1)
    mu = means2d.index_select(0, visible)
    a, b, c = conics.index_select(0, visible).unbind(-1)
    reach = 2.0 * torch.log(opacities.index_select(0, visible) * 255.0).clamp_min(0.0)
    det = (a * c - b * b).clamp_min(1e-30)
    ext = torch.stack([torch.sqrt(reach * c / det), torch.sqrt(reach * a / det)], dim=-1)
    rt = (radii.index_select(0, visible).to(mu.dtype) / tile_size)[:, None]
    size = torch.tensor([width, height], device=mu.device)
    n_tiles = (size + tile_size - 1) // tile_size
    tile_lo = torch.floor(mu / tile_size - rt).long().clamp(min=0).minimum(n_tiles)
    tile_hi = torch.ceil(mu / tile_size + rt).long().clamp(min=0).minimum(n_tiles)
    lo = torch.maximum(torch.floor(mu - ext - 0.5).long(), tile_lo * tile_size).clamp(min=0)
    hi = torch.minimum(torch.ceil(mu - 0.5 + ext).long() + 1, tile_hi * tile_size).minimum(size)
    return visible, reach, lo, hi


def _ranges(counts: Tensor) -> tuple[Tensor, Tensor]:
    """For `counts [K]`, the owner `[sum counts]` of each expanded item and its rank within its owner."""
    owner = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)
    rank = torch.arange(len(owner), device=counts.device) - (torch.cumsum(counts, 0) - counts).index_select(0, owner)
    return owner, rank


def _enumerate_pairs(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    depths: Tensor,
    radii: Tensor,
    camera: Tensor,
    width: int,
    height: int,
    tile_size: int,
) -> Pairs:
    """The pairs of flat entries (`means2d [G, 2]`, ... as `_Composite` flattens them); no grad."""
    dtype = means2d.dtype
    visible, reach, lo, hi = _footprints(means2d, conics, opacities, radii, width, height, tile_size)
    # Depth order within a camera (stable: ties keep the Gaussian order, as gsplat's radix sort).
    order = torch.sort(depths.index_select(0, visible), stable=True).indices
    order = order.index_select(
        0, torch.sort(camera.index_select(0, visible).index_select(0, order), stable=True).indices
    )
    visible, reach, lo, hi = (t.index_select(0, order) for t in (visible, reach, lo, hi))

    # Rows of each footprint, then on each row the span of the ellipse (padded by one pixel):
    # solving d^T conic d <= reach for dx at the row's dy.
    n_rows = (hi[:, 1] - lo[:, 1]).clamp(min=0)
    row_g = torch.repeat_interleave(torch.arange(len(visible), device=lo.device, dtype=torch.int32), n_rows)
    g = visible.index_select(0, row_g)
    mx, my = (t.contiguous().index_select(0, g) for t in means2d.unbind(-1))
    a, b, c = (t.contiguous().index_select(0, g) for t in conics.unbind(-1))
    y = (
        lo[:, 1].index_select(0, row_g)
        + torch.arange(len(g), device=lo.device)
        - (torch.cumsum(n_rows, 0) - n_rows).index_select(0, row_g)
    )
    dy = my - (y.to(dtype) + 0.5)
    half = torch.sqrt((a * reach.index_select(0, row_g) - (a * c - b * b) * dy * dy).clamp_min(0.0)) / a
    centre = mx - 0.5 + b * dy / a
    x_lo = torch.maximum(torch.floor(centre - half).long(), lo[:, 0].index_select(0, row_g))
    x_hi = torch.minimum(torch.ceil(centre + half).long() + 1, hi[:, 0].index_select(0, row_g))

    # Candidate pixels, each row's terms expanded along its span (cheaper than gathers); sigma
    # as gsplat's kernel evaluates it, 0.5 (a dx^2 + c dy^2) + b dx dy.
    span = (x_hi - x_lo).clamp(min=0)
    first = torch.cumsum(span, 0) - span
    terms = torch.stack([mx - 0.5 - x_lo.to(dtype), a, c * dy * dy, b * dy, opacities.index_select(0, g)], dim=-1)
    ox, ca, cdd, bdy, op = torch.repeat_interleave(terms, span, dim=0).unbind(-1)
    cand_row = torch.repeat_interleave(torch.arange(len(g), device=lo.device, dtype=torch.int32), span)
    index = torch.arange(len(cand_row), device=lo.device)
    dx = ox - (index - first.index_select(0, cand_row)).to(dtype)
    sigma = 0.5 * (ca * dx * dx + cdd) + bdy * dx
    gauss = torch.exp(-sigma)
    alpha = torch.clamp_max(op * gauss, ALPHA_MAX)
    hit = ((sigma >= 0) & (alpha >= ALPHA_MIN)).nonzero().squeeze(1)
    hit_row = cand_row.index_select(0, hit)
    # A candidate's pixel is its row's first pixel plus its offset along the span.
    row_base = (camera.index_select(0, g) * height + y) * width + x_lo - first
    pix = row_base.index_select(0, hit_row) + hit

    # Stable sort by pixel keeps the depth order within each pixel; int32 keys sort ~4x faster.
    key = pix.to(torch.int32) if pix.numel() and int(pix.max()) < 2**31 else pix
    pix, by_pixel = torch.sort(key, stable=True)
    pix = pix.long()
    alpha = alpha.index_select(0, hit.index_select(0, by_pixel))

    # Exclusive transmittance per pixel: a segmented cumulative sum of log(1 - alpha) in float64.
    starts = torch.ones_like(pix, dtype=torch.bool)
    starts[1:] = pix[1:] != pix[:-1]
    seg = torch.cumsum(starts, 0) - 1
    log_t = torch.log1p(-alpha).double()
    incl = torch.cumsum(log_t, 0)
    seg_base = (incl - log_t)[starts].index_select(0, seg)
    incl = incl - seg_base
    # gsplat stops a pixel before the pair that would take its transmittance to <= 1e-4.
    keep = (incl > math.log(TRANSMITTANCE_MIN)).nonzero().squeeze(1)
    pix, seg, alpha = pix.index_select(0, keep), seg.index_select(0, keep), alpha.index_select(0, keep)
    kept = hit.index_select(0, by_pixel.index_select(0, keep))  # candidate index of each kept pair
    gid = g.index_select(0, cand_row.index_select(0, kept))
    gauss = gauss.index_select(0, kept)
    incl, log_t = incl.index_select(0, keep), log_t.index_select(0, keep)
    # The first pair of a pixel always survives (alpha <= 0.999), so segments keep their numbering.
    ends = torch.ones_like(pix, dtype=torch.bool)
    ends[:-1] = pix[1:] != pix[:-1]
    seg_last = ends.nonzero().squeeze(1)
    t_excl = torch.exp(incl - log_t).to(dtype)
    t_final = torch.exp(incl.index_select(0, seg_last)).to(dtype)
    return Pairs(gid, pix, seg, pix.index_select(0, seg_last), seg_last, alpha, gauss, t_excl, t_final)


def _segment_sum(values: Tensor, pairs: Pairs) -> Tensor:
    """Sum `values [M, D]` over each pixel's pairs → `[S, D]`."""
    lengths = torch.diff(pairs.seg_last, prepend=pairs.seg_last.new_full((1,), -1))
    return torch.segment_reduce(values, "sum", lengths=lengths, axis=0)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, pairs, n_pixels_hw, absgrad):
        width, height, tile_size, n_cameras = n_pixels_hw
        shape = means2d.shape[:-1]
        flat = lambda t, d=None: t.reshape(-1) if d is None else t.reshape(-1, d)
        m2d, con, op = flat(means2d, 2), flat(conics, 3), flat(opacities)
        col = flat(colors, colors.shape[-1])
        n_pix = n_cameras * height * width
        weights = pairs.alpha * pairs.t_excl
        out = col.new_zeros(n_pix, col.shape[-1])
        alphas = col.new_zeros(n_pix)
        if pairs.gid.numel():
            out[pairs.seg_pix] = _segment_sum(weights[:, None] * col.index_select(0, pairs.gid), pairs)
            alphas[pairs.seg_pix] = 1.0 - pairs.t_final
        ctx.save_for_backward(m2d, con, op, col, weights, *pairs)
        ctx.meta = (shape, width, height, absgrad)
        ctx.means2d = means2d
        return out.reshape(n_cameras, height, width, -1), alphas.reshape(n_cameras, height, width, 1)

    @staticmethod
    def backward(ctx, v_out, v_alphas):
        m2d, con, op, col, weights, *fields = ctx.saved_tensors
        pairs = Pairs(*fields)
        shape, width, height, absgrad = ctx.meta
        n, dtype = len(op), m2d.dtype
        if not pairs.gid.numel():
            v_m2d, v_con, v_op, v_col = (torch.zeros_like(t) for t in (m2d, con, op, col))
            v_abs = torch.zeros_like(m2d)
        else:
            gid, seg = pairs.gid, pairs.seg

            v_pix = v_out.reshape(-1, col.shape[-1]).index_select(0, pairs.pix)
            # dL/dw_i of each pair's weight w_i = alpha_i T_i.
            v_w = (col.index_select(0, gid) * v_pix).sum(-1)
            # Everything behind pair i in its pixel: sum_{j>i} w_j dL/dw_j, and the alpha output
            # 1 - T_final; both scale with 1 / (1 - alpha_i) when alpha_i changes.
            behind = torch.cumsum((weights * v_w).double(), 0)
            behind = (behind.index_select(0, pairs.seg_last).index_select(0, seg) - behind).to(dtype)
            behind = behind - pairs.t_final.index_select(0, seg) * v_alphas.reshape(-1).index_select(0, pairs.pix)
            v_alpha = pairs.t_excl * v_w - behind / (1.0 - pairs.alpha)
            # alpha = min(0.999, o exp(-sigma)): no gradient through the clamp (as gsplat).
            op_gauss = op.index_select(0, gid) * pairs.gauss
            v_alpha = v_alpha * (op_gauss <= ALPHA_MAX)
            v_sigma = -v_alpha * op_gauss
            px = (pairs.pix % width).to(dtype) + 0.5
            py = (torch.div(pairs.pix, width, rounding_mode="floor") % height).to(dtype) + 0.5
            dx = m2d[:, 0].contiguous().index_select(0, gid) - px
            dy = m2d[:, 1].contiguous().index_select(0, gid) - py
            ca, cb, cc = (con[:, k].contiguous().index_select(0, gid) for k in range(3))
            v_mux, v_muy = v_sigma * (ca * dx + cb * dy), v_sigma * (cb * dx + cc * dy)
            rows = [weights * v_pix[:, k] for k in range(col.shape[-1])]
            rows += [v_mux, v_muy, 0.5 * v_sigma * dx * dx, v_sigma * dx * dy, 0.5 * v_sigma * dy * dy]
            rows += [v_alpha * pairs.gauss] + ([v_mux.abs(), v_muy.abs()] if absgrad else [])
            # Per-Gaussian sums, one bincount per contiguous row: much faster than index_add on
            # [M, K] on a CPU.
            sums = torch.stack([torch.bincount(gid, weights=r, minlength=n) for r in rows], dim=-1).to(dtype)
            d = col.shape[-1]
            v_col, v_m2d, v_con, v_op = sums[:, :d], sums[:, d : d + 2], sums[:, d + 2 : d + 5], sums[:, d + 5]
            v_abs = sums[:, d + 6 :] if absgrad else None
        if absgrad:
            ctx.means2d.absgrad = v_abs.reshape(*shape, 2)
        return (
            v_m2d.reshape(*shape, 2),
            v_con.reshape(*shape, 3),
            v_op.reshape(shape),
            v_col.reshape(*shape, -1),
            None,
            None,
            None,
        )


def composite(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    radii: Tensor,
    depths: Tensor,
    camera: Tensor,
    width: int,
    height: int,
    n_cameras: int,
    tile_size: int = 16,
    absgrad: bool = False,
    pairs: Pairs | None = None,
) -> tuple[Tensor, Tensor, Pairs]:
    """Front-to-back compositing of projected Gaussians, differentiable in all float inputs.

    Args:
        means2d: `[..., 2]` pixel positions; `...` is `[C, N]` (unpacked) or `[nnz]` (packed).
        conics: `[..., 3]` inverse 2D covariance (a, b, c).
        opacities: `[...]` opacities (after any antialiasing compensation).
        colors: `[..., D]` features to composite.
        radii: `[...]` int radii; 0 marks a culled Gaussian.
        depths: `[...]` camera-space z, the compositing order.
        camera: `[G]` int64 camera of each flattened entry.
        absgrad: if set, the backward stores `means2d.absgrad` (sum over pixels of |dL/d means2d|).
        pairs: the pairs a call with the same means2d, conics, opacities, radii, depths and camera
            returned (another set of colours over the same footprints); enumerated when None.

    Returns:
        `(colors [C, H, W, D], alphas [C, H, W, 1], pairs)` with no background added.
    """
    if pairs is None:
        with torch.no_grad():
            pairs = _enumerate_pairs(
                means2d.reshape(-1, 2),
                conics.reshape(-1, 3),
                opacities.reshape(-1),
                depths.reshape(-1),
                radii.reshape(-1),
                camera,
                width,
                height,
                tile_size,
            )
    render, alphas = _Composite.apply(
        means2d, conics, opacities, colors, pairs, (width, height, tile_size, n_cameras), absgrad
    )
    return render, alphas, pairs
