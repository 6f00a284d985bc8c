"""Keyframe selection: which images of the stream become a submap's keyframes.

- `covisibility` (the S3LI toolkit's `ImageCovisibilityTrigger`): ORB features in the lower half of
  the image (the near ground, where motion shows most), matched against the last keyframe's; a
  new keyframe when the median match displacement exceeds `covisibility_px`. The toolkit computes
  the displacement as `sqrt(sum(dp)**2)`, that is |dx + dy|, which is 0 for a motion along the
  image diagonal; here it is the Euclidean length. Where too few features match (blank sky, motion
  blur, a texture-less plain) it falls back on the distance rule rather than firing on every image.
- `distance`: a new keyframe every `distance_m` of travel or `angle_deg` of rotation.

A trigger sees each posed image once, in time order: `check` says whether it is a keyframe and
`accept` makes it the reference once it has been kept. The first image is always a keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import cv2
import numpy as np

from splatmap.camera import rotation_angle_deg


@dataclass(frozen=True)
class KeyframeConfig:
    trigger: Literal["covisibility", "distance"] = "covisibility"
    """covisibility: median ORB displacement (S3LI's); distance: travel / rotation thresholds."""
    covisibility_px: float = 30.0
    """covisibility: a keyframe when the median displacement exceeds this many pixels (S3LI Vulcano's 30)."""
    orb_features: int = 500
    min_matches: int = 20
    """covisibility: with fewer cross-checked matches than this, the distance rule decides."""
    distance_m: float = 1.0
    """distance (and covisibility's fallback): a keyframe after this much travel ..."""
    angle_deg: float = 10.0
    """... or this much rotation since the last keyframe."""


def median_displacement(a: np.ndarray, b: np.ndarray) -> float:
    """Median Euclidean length of the displacements between matched pixels `a [N, 2]` and `b [N, 2]`."""
    return float(np.median(np.linalg.norm(a - b, axis=1)))


class Trigger(Protocol):
    needs_image: bool
    """Whether `check` looks at the image (otherwise it may be passed None and decoded later)."""

    def check(self, c2w_cv: np.ndarray, image: np.ndarray | None) -> bool: ...

    def accept(self, c2w_cv: np.ndarray, image: np.ndarray) -> None: ...


class DistanceTrigger:
    needs_image = False

    def __init__(self, cfg: KeyframeConfig):
        self.cfg = cfg
        self.reference: np.ndarray | None = None

    def moved_enough(self, c2w_cv: np.ndarray) -> bool:
        if self.reference is None:
            return True
        travel = np.linalg.norm(c2w_cv[:3, 3] - self.reference[:3, 3])
        turn = rotation_angle_deg(self.reference[:3, :3], c2w_cv[:3, :3])
        return bool(travel >= self.cfg.distance_m or turn >= self.cfg.angle_deg)

    def check(self, c2w_cv: np.ndarray, image: np.ndarray | None) -> bool:
        return self.moved_enough(c2w_cv)

    def accept(self, c2w_cv: np.ndarray, image: np.ndarray) -> None:
        self.reference = c2w_cv


class CovisibilityTrigger(DistanceTrigger):
    needs_image = True

    def __init__(self, cfg: KeyframeConfig):
        super().__init__(cfg)
        self.orb = cv2.ORB_create(nfeatures=cfg.orb_features)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self.features: tuple[np.ndarray, np.ndarray | None] | None = None  # the reference keyframe's
        self.checked: tuple[np.ndarray, np.ndarray | None] | None = None  # those of the image just checked

    def _features(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """`(pixels [N, 2], descriptors)` of ORB features in the image's lower half (cut out rather
        than masked: half the pyramid to build; pixels relative to the half's corner)."""
        lower = image[image.shape[0] // 2 :]
        kps, desc = self.orb.detectAndCompute(cv2.cvtColor(lower, cv2.COLOR_RGB2GRAY), None)
        return np.array([k.pt for k in kps], np.float64).reshape(-1, 2), desc

    def check(self, c2w_cv: np.ndarray, image: np.ndarray | None) -> bool:
        if self.features is None:
            return True
        self.checked = pts, desc = self._features(image)
        ref_pts, ref_desc = self.features
        matches = self.matcher.match(desc, ref_desc) if desc is not None and ref_desc is not None else []
        if len(matches) < self.cfg.min_matches:
            return self.moved_enough(c2w_cv)
        a = pts[[m.queryIdx for m in matches]]
        b = ref_pts[[m.trainIdx for m in matches]]
        return median_displacement(a, b) > self.cfg.covisibility_px

    def accept(self, c2w_cv: np.ndarray, image: np.ndarray) -> None:
        super().accept(c2w_cv, image)
        self.features = self.checked if self.checked is not None else self._features(image)
        self.checked = None


TRIGGERS: dict[str, type[DistanceTrigger]] = {"covisibility": CovisibilityTrigger, "distance": DistanceTrigger}
