"""`effnet_salad`: a global descriptor adapted to the map it retrieves in. EfficientNet-Lite0's
frozen features (the shipped ImageNet weights) aggregated by a SALAD head
(`reloc.retrieval.salad.SaladHead`, optimal-transport assignment to clusters plus a global token)
that is trained on the map's own keyframes only: no downloaded place-recognition weights, and a
head tuned to the very terrain, sun and camera of the map.

Supervision comes from the map's metric poses and depth (`reloc.retrieval.mining`, reloc-synth's
overlap rule on depth maps): for an anchor keyframe, its positives are the keyframes covisible with
it (in its submap or another), its negatives the keyframes that share no ground with it either way
and stand at least `min_negative_distance_m` away; the pairs in between (some shared ground) are
left out. Training minimises a multi-positive InfoNCE loss over batches of anchors, one positive
each, and each anchor's hardest negatives under the head of the previous epoch (the far-apart
places the descriptor confuses).

    head, report, _ = adapt_head(MAP, AdaptConfig())  # mines, caches the backbone's features, trains
    save_head(head, report, MAP/retrieval/effnet_salad/head.pt)
    descriptor = make_descriptor("effnet_salad", MAP/retrieval/effnet_salad/head.pt)

The head file records the map it was trained on (path and fingerprint: every keyframe's name and
pose); `check_head_map` refuses to index another map with it.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from rich.progress import Progress

from reloc.retrieval.descriptors import GlobalDescriptor, load_images, to_tensor
from reloc.retrieval.effnet_gem import LITE_MEAN, LITE_STD, EffNetGeM, gem
from reloc.retrieval.mining import MiningConfig, View, covisible_pairs, map_views, seen_matrix
from reloc.retrieval.salad import SaladConfig, SaladHead
from reloc.retrieval.views import SubmapViews
from splatmap.camera import c2w_cv_from_gl
from splatmap.mapdata import load_map
from splatmap.submap import load_submap

HEAD_FILE = "head.pt"
"""The head's file in an `effnet_salad` index folder."""
FORMAT = 1
BACKBONE_DIM = 1280  # EfficientNet-Lite0's last feature map


@dataclass(frozen=True)
class AdaptConfig:
    """How the head is built and trained on a map."""

    depth: Literal["mvs", "gt"] = "mvs"
    """The keyframes' depth the miner reads: reloc-mvs priors, or a generated world's exact depth."""
    mining: MiningConfig = field(default_factory=MiningConfig)
    """Which keyframes see the same ground (`reloc.retrieval.mining`)."""
    min_negative_distance_m: float = 20.0
    """A negative shares no ground with the anchor and stands at least this far from it."""
    clusters: int = 16
    cluster_dim: int = 32
    token_dim: int = 64
    hidden: int = 256
    dropout: float = 0.1
    image_size: tuple[int, int] = (240, 320)
    """(height, width) the keyframes and queries are resized to (`effnet_gem`'s)."""
    epochs: int = 40
    batch: int = 48
    """Anchors per batch; each brings one positive and `hard_negatives` negatives."""
    hard_negatives: int = 2
    lr: float = 1e-3
    weight_decay: float = 1e-4
    temperature: float = 0.05
    seed: int = 0

    def salad(self) -> SaladConfig:
        return SaladConfig(self.clusters, self.cluster_dim, self.token_dim, self.hidden, self.dropout)


def map_fingerprint(map_root: Path) -> str:
    """A digest of every keyframe of the map (submap, name, world pose to the millimetre): two maps
    with the same keyframes where they were have the same fingerprint."""
    rows = []
    for entry in load_map(map_root):
        for kf in load_submap(entry.path, check_images=False).keyframes:
            pose = np.round(entry.T_world_submap @ c2w_cv_from_gl(kf.c2w_gl), 3) + 0.0  # no -0.0
            rows.append([entry.name, kf.name, pose.tolist()])
    return hashlib.blake2b(json.dumps(rows).encode(), digest_size=8).hexdigest()


class Backbone:
    """EfficientNet-Lite0 (shipped weights, frozen) at `image_size`: images → feature maps."""

    def __init__(self, image_size: tuple[int, int], device: str = "cpu"):
        self.net = EffNetGeM(None, device, image_size)
        self.image_size, self.device = image_size, device

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> torch.Tensor:
        """uint8 `[B, H, W, 3]` at `image_size` → `[B, 1280, H/32, W/32]` float32."""
        return self.net.model.extract_features(to_tensor(images, LITE_MEAN, LITE_STD, self.device))


def describe(head: SaladHead, features: torch.Tensor) -> torch.Tensor:
    """`[B, dim]` unit descriptors of backbone feature maps `[B, 1280, h, w]` (the global token is
    their GeM pooling)."""
    return head(features, gem(features))


@dataclass
class Supervision:
    """What the miner says about the map's N keyframes: `positive [N, N]` (covisible, i != j) and
    `negative [N, N]` (no shared ground either way, far enough apart) bool matrices."""

    positive: np.ndarray
    negative: np.ndarray

    @classmethod
    def mine(cls, views: list[View], cfg: AdaptConfig) -> Supervision:
        seen = seen_matrix(views, cfg.mining)
        n = len(views)
        positive = np.zeros((n, n), bool)
        for i, j in covisible_pairs(views, seen, cfg.mining):
            positive[i, j] = True
        centres = np.stack([v.c2w_cv[:3, 3] for v in views])
        distance = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        negative = (seen == 0) & (seen.T == 0) & (distance >= cfg.min_negative_distance_m)
        return cls(positive, negative)


def train_head(features: torch.Tensor, supervision: Supervision, cfg: AdaptConfig, progress: Progress | None = None):
    """A `SaladHead` trained on the keyframes' feature maps `[N, 1280, h, w]` (module docstring),
    and the loss of each epoch."""
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    head = SaladHead(features.shape[1], cfg.salad()).to(features.device)
    optimiser = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    positive = torch.from_numpy(supervision.positive)
    negative = torch.from_numpy(supervision.negative)
    anchors = torch.nonzero(positive.any(1) & negative.any(1))[:, 0]
    if not len(anchors):
        raise ValueError(
            "no keyframe has both a covisible keyframe and one that shares none of its ground "
            f"{cfg.min_negative_distance_m} m away: the map is too small to adapt a descriptor to"
        )
    losses = []
    task = progress.add_task("adapting the head", total=cfg.epochs) if progress else None
    for _ in range(cfg.epochs):
        head.eval()
        with torch.no_grad():  # the hardest negatives under this epoch's head
            d = torch.cat([describe(head, features[s : s + 64]) for s in range(0, len(features), 64)])
            similarity = (d @ d.T).masked_fill(~negative, -torch.inf)
            hardest = similarity.topk(min(cfg.hard_negatives, len(d)), dim=1).indices
        head.train()
        total, batches = 0.0, 0
        for batch in anchors[torch.randperm(len(anchors), generator=gen)].split(cfg.batch):
            pos = torch.stack([_one_of(positive[a], gen) for a in batch])
            neg = hardest[batch][negative[batch[:, None], hardest[batch]]]
            members = torch.unique(torch.cat([batch, pos, neg]))
            d = describe(head, features[members])
            rows = torch.searchsorted(members, batch)  # `members` is sorted (unique)
            logits = d[rows] @ d.T / cfg.temperature
            is_pos = positive[batch[:, None], members[None]]
            is_neg = negative[batch[:, None], members[None]]
            # Multi-positive InfoNCE: every positive in the batch against the negatives; the pairs
            # with some shared ground (neither) are left out of the softmax.
            kept = logits.masked_fill(~(is_pos | is_neg), -torch.inf)
            loss = -(torch.logsumexp(kept.masked_fill(~is_pos, -torch.inf), 1) - torch.logsumexp(kept, 1)).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total, batches = total + loss.item(), batches + 1
        losses.append(total / batches)
        if progress:
            progress.advance(task)
    return head.eval(), losses


def _one_of(row: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """A random index where the bool `row` is true."""
    where = torch.nonzero(row)[:, 0]
    return where[torch.randint(len(where), (), generator=gen)]


def adapt_head(
    map_root: Path, cfg: AdaptConfig = AdaptConfig(), device: str = "cpu", rendered: list[SubmapViews] | None = None
) -> tuple[SaladHead, dict, np.ndarray]:
    """Mine the map's keyframes (and the views `rendered` at revisit poses, `reloc.retrieval.views`),
    describe them with the frozen backbone and train the head on them; returns the head, a report
    (pair counts, losses, seconds per stage, the map's identity), and the trained head's
    descriptors `[N, dim]` of the keyframes then the views (`index_map`'s entries, in its order:
    indexing needs no second pass of the backbone)."""
    from reloc.retrieval.mapindex import map_keyframes, view_entries  # FAISS: not at this module's import

    start = time.perf_counter()
    views = map_views(map_root, cfg.depth)
    _, paths = map_keyframes(map_root)  # the order of `views`
    keyframes = len(views)
    for sv in rendered or []:
        views += sv.mining_views()
    paths += view_entries(map_root, rendered or [])[1]
    supervision = Supervision.mine(views, cfg)
    mined = time.perf_counter()
    backbone = Backbone(cfg.image_size, device)
    with Progress() as progress:
        task = progress.add_task("backbone features", total=len(paths))
        chunks = []
        for s in range(0, len(paths), 16):
            chunks.append(backbone(load_images(paths[s : s + 16], cfg.image_size)))
            progress.advance(task, len(chunks[-1]))
        features = torch.cat(chunks)
        described = time.perf_counter()
        head, losses = train_head(features, supervision, cfg, progress)
        with torch.no_grad():
            descriptors = torch.cat([describe(head, features[s : s + 64]) for s in range(0, len(features), 64)])
    report = {
        "map": str(Path(map_root).resolve()),
        "map_fingerprint": map_fingerprint(map_root),
        "keyframes": keyframes,
        "views": len(views) - keyframes,
        "positive_pairs": int(supervision.positive.sum()),
        "negative_pairs": int(supervision.negative.sum()),
        "losses": [round(x, 4) for x in losses],
        "seconds": {
            "mining": round(mined - start, 2),
            "features": round(described - mined, 2),
            "training": round(time.perf_counter() - described, 2),
        },
        "device": device,
    }
    return head, report, descriptors.cpu().numpy()


def save_head(head: SaladHead, report: dict, cfg: AdaptConfig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "config": asdict(cfg), "head": head.state_dict(), "report": report}, path)


def load_head(path: Path, device: str = "cpu") -> tuple[SaladHead, AdaptConfig, dict]:
    """`(head, its config, its training report)` from a `save_head` file; errors name the file."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no effnet_salad head; train one with reloc-index --map MAP --adapt")
    saved = torch.load(path, map_location=device, weights_only=True)
    if not isinstance(saved, dict) or saved.get("format") != FORMAT:
        raise ValueError(f"{path}: not an effnet_salad head of format {FORMAT} (reloc-index --adapt writes one)")
    c = dict(saved["config"])
    cfg = AdaptConfig(**{**c, "mining": MiningConfig(**c["mining"]), "image_size": tuple(c["image_size"])})
    head = SaladHead(BACKBONE_DIM, cfg.salad()).to(device)
    head.load_state_dict(saved["head"])
    return head.eval(), cfg, saved["report"]


def check_head_map(report: dict, head_path: Path, map_root: Path) -> None:
    """Refuse a head trained on another map than `map_root`, naming both."""
    fingerprint = map_fingerprint(map_root)
    if report["map_fingerprint"] != fingerprint:
        raise ValueError(
            f"{head_path}: this effnet_salad head was adapted to the map {report['map']} (fingerprint "
            f"{report['map_fingerprint']}), not to {Path(map_root).resolve()} ({fingerprint}); "
            f"adapt one to it with reloc-index --map {map_root} --adapt"
        )


class EffNetSalad(GlobalDescriptor):
    """EfficientNet-Lite0 features + the map-adapted SALAD head saved at `weights` (`HEAD_FILE`)."""

    name = "effnet_salad"

    def __init__(self, weights: Path | None, device: str = "cpu"):
        if weights is None:
            raise FileNotFoundError(
                "effnet_salad needs the head adapted to the map: reloc-index --map MAP --adapt trains it "
                f"(MAP/retrieval/effnet_salad/{HEAD_FILE}), or pass --weights HEAD"
            )
        self.weights = Path(weights)
        self.head, self.cfg, self.report = load_head(self.weights, device)
        self.image_size = self.cfg.image_size
        self.dim = self.cfg.salad().descriptor_dim()
        self.backbone = Backbone(self.image_size, device)

    def settings(self) -> dict:
        return {
            **super().settings(),
            "weights": str(self.weights),
            "adapted_to": self.report["map_fingerprint"],
            "head": asdict(self.cfg.salad()),
        }

    @torch.no_grad()
    def describe_batch(self, images: np.ndarray) -> np.ndarray:
        return describe(self.head, self.backbone(images)).cpu().numpy()
