"""Render-and-compare refinement (reloc.pose.refine) against the world's own renderer, the ideal
map: from a start off by tens of centimetres and a few degrees it lands on the true pose; from a
start that sees none of what the query sees it keeps the start and says so."""

import numpy as np
import pytest

from reloc.pose.features import SiftMatcher
from reloc.pose.refine import RefineConfig, refine_pose
from reloc.world.config import PRESETS
from reloc.world.terrain_view import keyframe_in_world, terrain_renderer
from splatmap.camera import rigid, rotation_angle_deg, yaw_pitch_roll_matrix


@pytest.fixture(scope="module")
def scene(small_world):
    """`(render, c2w_cv of a keyframe in the world frame, K, (w, h))` at twice the `small` world's
    keyframe resolution, so that SIFT finds enough on its terrain."""
    c2w, K, (w, h) = keyframe_in_world(small_world)
    return terrain_renderer(PRESETS["small"][1], c2w[:2, 3]), c2w, np.diag([2.0, 2.0, 1.0]) @ K, (2 * w, 2 * h)


def _errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), float(rotation_angle_deg(a[:3, :3], b[:3, :3]))


def test_refine_lands_on_the_true_pose(scene):
    render, gt, K, (w, h) = scene
    query, _ = render(gt, K, w, h, seed=1)  # another noise draw than the renders it is matched to
    start = gt @ rigid(yaw_pitch_roll_matrix(*np.radians([2.0, -1.5, 1.0])), np.array([0.3, -0.2, 0.25]))
    t0, r0 = _errors(start, gt)
    assert t0 > 0.4 and r0 > 2.0
    res = refine_pose(query, K, start, render, SiftMatcher(), RefineConfig(rounds=3))
    t, r = _errors(res.c2w_cv, gt)
    rounds = res.diagnostics["rounds"]
    assert res.verified and res.diagnostics["inliers"] >= 50, rounds
    assert t < 0.05 and r < 0.2, (t, r, rounds)
    assert rounds[0]["shift_m"] > 0.3  # the first round makes the big move
    # verified: 1 + the inlier share, above any unverified confidence
    share = res.diagnostics["inliers"] / res.diagnostics["correspondences"]
    assert 0.0 < share <= 1.0 and res.confidence == 1.0 + share


def test_refine_keeps_an_unverifiable_start(scene):
    render, gt, K, (w, h) = scene
    query, _ = render(gt, K, w, h, seed=1)
    start = gt @ rigid(np.diag([-1.0, 1.0, -1.0]), np.zeros(3))  # half a turn about the camera's y axis
    res = refine_pose(query, K, start, render, SiftMatcher())
    assert res.ok and not res.verified and np.array_equal(res.c2w_cv, start) and res.confidence == 0.0
    assert len(res.diagnostics["rounds"]) == 1 and res.diagnostics["rounds"][0]["failure"]
