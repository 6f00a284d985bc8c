"""SALAD (Izquierdo & Civera, CVPR 2024): a DINOv2 ViT-B/14 backbone and an optimal-transport
aggregation head, giving one 8448-d unit descriptor per image.

Written from the paper and from the published state-dict layout (no GPL code is copied). Module
and parameter names follow the public `dino_salad.ckpt` exactly, so that file loads with
`load_state_dict`: `backbone.model.*` are DINOv2's `DinoVisionTransformer` keys (hub layout:
unchunked `blocks.{i}`, LayerScale, no register tokens) and `aggregator.*` the head's.

Shapes: B images, C = 768 channels, h×w = (H/14)×(W/14) patches, n = h·w, m = 64 clusters,
l = 128 cluster dims, g = 256 token dims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
EVAL_SIZE = 322  # SALAD's evaluation input (23×23 patches); training used 224


@dataclass(frozen=True)
class ViTConfig:
    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    patch_size: int = 14
    pos_grid: int = 37  # the position embedding is stored for 518 px = 37×37 patches
    mlp_ratio: float = 4.0
    interpolate_offset: float = 0.1  # DINOv2's bicubic-resize kludge, kept for parity with its weights


@dataclass(frozen=True)
class SaladConfig:
    num_clusters: int = 64  # m
    cluster_dim: int = 128  # l
    token_dim: int = 256  # g
    hidden: int = 512
    dropout: float = 0.3
    sinkhorn_iters: int = 3

    def descriptor_dim(self) -> int:
        return self.num_clusters * self.cluster_dim + self.token_dim


# ---------------------------------------------------------------- DINOv2 ViT (key names as DINOv2)


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] → [B, n, C], patches in row-major order."""
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residual branches."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoViT(nn.Module):
    """DINOv2's vision transformer, inference only. `mask_token` (masked-image training) is absent:
    the loader drops it from checkpoints."""

    def __init__(self, cfg: ViTConfig = ViTConfig()):
        super().__init__()
        self.cfg = cfg
        dim = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.pos_grid**2 + 1, dim))
        self.blocks = nn.ModuleList(Block(dim, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def position_embedding(self, h: int, w: int) -> torch.Tensor:
        """[1, 1 + h·w, C]: the stored 37×37 grid resized bicubically to h×w patches."""
        M = self.cfg.pos_grid
        if (h, w) == (M, M):
            return self.pos_embed
        cls_pos, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:].float()
        grid = grid.reshape(1, M, M, -1).permute(0, 3, 1, 2)
        off = self.cfg.interpolate_offset  # scale factors, not a size, exactly as DINOv2 computes them
        grid = F.interpolate(grid, scale_factor=((h + off) / M, (w + off) / M), mode="bicubic")
        assert grid.shape[-2:] == (h, w)
        return torch.cat([cls_pos, grid.flatten(2).transpose(1, 2).to(cls_pos.dtype)], dim=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, 3, H, W] normalised images, H and W multiples of 14 → (patch features [B, C, h, w],
        class token [B, C]), both after the final LayerNorm."""
        B, _, H, W = x.shape
        p = self.cfg.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        h, w = H // p, W // p
        tokens = torch.cat([self.cls_token.expand(B, -1, -1), self.patch_embed(x)], dim=1)
        tokens = tokens + self.position_embedding(h, w)
        for block in self.blocks:
            tokens = block(tokens)
        tokens = self.norm(tokens)
        return tokens[:, 1:].transpose(1, 2).reshape(B, -1, h, w), tokens[:, 0]


# ---------------------------------------------------------------- optimal transport and the head


def log_sinkhorn(log_k: torch.Tensor, log_a: torch.Tensor, log_b: torch.Tensor, iters: int) -> torch.Tensor:
    """Entropic optimal transport in the log domain.

    log_k [B, R, N] log-kernel (scores), log_a [R] row marginals, log_b [N] column marginals (both
    log masses). Returns log P [B, R, N]; after the last (column) update the columns of P sum to
    exp(log_b) exactly, and the rows approach exp(log_a) as `iters` grows.
    """
    u = torch.zeros_like(log_k[:, :, 0])
    v = torch.zeros_like(log_k[:, 0, :])
    for _ in range(iters):
        u = log_a - torch.logsumexp(log_k + v[:, None, :], dim=2)
        v = log_b - torch.logsumexp(log_k + u[:, :, None], dim=1)
    return log_k + u[:, :, None] + v[:, None, :]


def assignment(scores: torch.Tensor, dustbin: torch.Tensor, iters: int) -> torch.Tensor:
    """Soft assignment of n features to m clusters plus a dustbin.

    scores [B, m, n]; dustbin a scalar score appended as row m+1. Marginals: every feature and
    every cluster carries mass 1/(n+m), the dustbin (n−m)/(n+m), so mass is balanced and the
    dustbin absorbs what the clusters cannot take. Returns P [B, m, n] scaled by n+m (each column
    of the full matrix sums to 1) with the dustbin row dropped.
    """
    B, m, n = scores.shape
    log_k = torch.cat([scores, dustbin.to(scores).expand(B, 1, n)], dim=1)
    norm = -math.log(n + m)
    log_a = torch.full((m + 1,), norm, dtype=scores.dtype, device=scores.device)
    log_a[-1] = math.log(n - m) + norm
    log_b = torch.full((n,), norm, dtype=scores.dtype, device=scores.device)
    return torch.exp(log_sinkhorn(log_k, log_a, log_b, iters) - norm)[:, :-1]


class SaladHead(nn.Module):
    """Aggregates patch features and the class token into one unit descriptor [B, m·l + g]."""

    def __init__(self, in_dim: int = 768, cfg: SaladConfig = SaladConfig()):
        super().__init__()
        self.cfg = cfg
        # Sequential indices match the checkpoint: Dropout and ReLU hold no parameters.
        self.token_features = nn.Sequential(
            nn.Linear(in_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.token_dim)
        )
        self.cluster_features = nn.Sequential(
            nn.Conv2d(in_dim, cfg.hidden, 1),
            nn.Dropout(cfg.dropout),
            nn.ReLU(),
            nn.Conv2d(cfg.hidden, cfg.cluster_dim, 1),
        )
        self.score = nn.Sequential(
            nn.Conv2d(in_dim, cfg.hidden, 1),
            nn.Dropout(cfg.dropout),
            nn.ReLU(),
            nn.Conv2d(cfg.hidden, cfg.num_clusters, 1),
        )
        self.dust_bin = nn.Parameter(torch.tensor(1.0))

    def forward(self, features: torch.Tensor, token: torch.Tensor) -> torch.Tensor:
        """features [B, C, h, w], token [B, C] → [B, m·l + g], unit L2 norm. Layout: the
        normalised global token (g) first, then the l×m cluster matrix flattened row-major
        (feature dim major, cluster minor), each cluster column intra-normalised."""
        f = self.cluster_features(features).flatten(2)  # [B, l, n]
        p = assignment(self.score(features).flatten(2), self.dust_bin, self.cfg.sinkhorn_iters)  # [B, m, n]
        v = F.normalize(torch.einsum("bln,bmn->blm", f, p), dim=1)  # [B, l, m]: P-weighted sums, no residuals
        g = F.normalize(self.token_features(token), dim=-1)
        return F.normalize(torch.cat([g, v.flatten(1)], dim=-1), dim=-1)


class Salad(nn.Module):
    """DINOv2 ViT-B/14 + SALAD head; input ImageNet-normalised [B, 3, H, W] (H, W multiples of 14)."""

    def __init__(self, vit: ViTConfig = ViTConfig(), head: SaladConfig = SaladConfig()):
        super().__init__()
        # A ModuleDict reproduces the checkpoint's `backbone.model.` prefix without a wrapper class.
        self.backbone = nn.ModuleDict({"model": DinoViT(vit)})
        self.aggregator = SaladHead(vit.embed_dim, head)

    @property
    def dim(self) -> int:
        return self.aggregator.cfg.descriptor_dim()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.aggregator(*self.backbone["model"](images))
