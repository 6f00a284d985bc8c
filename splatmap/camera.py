"""Camera-frame conventions, pose helpers and projections, with the convention in every name.

- OpenCV camera (`_cv`): x right, y down, z forward (gsplat, COLMAP, open3d ray casting).
- OpenGL camera (`_gl`): x right, y up, looks along -z (nerfstudio, Blender).
- `c2w` maps camera coordinates to world (or submap) coordinates; `w2c` is its inverse.
The world frame itself never changes between the two conventions.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

# Right-multiplying a c2w by this flips the camera's y and z axes: OpenCV <-> OpenGL (self-inverse).
CV_GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def c2w_gl_from_cv(c2w_cv: np.ndarray) -> np.ndarray:
    """`[..., 4, 4]` camera-to-world, OpenCV camera axes → OpenGL camera axes."""
    return c2w_cv @ CV_GL_FLIP


def c2w_cv_from_gl(c2w_gl: np.ndarray) -> np.ndarray:
    """`[..., 4, 4]` camera-to-world, OpenGL camera axes → OpenCV camera axes."""
    return c2w_gl @ CV_GL_FLIP


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms `[..., 4, 4]` (rotation transposed, no general matrix inverse)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, t)
    out[..., 3, 3] = 1.0
    return out


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a rotation `[3, 3]` and translation `[3]`."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def rotation_error(R: np.ndarray, tol: float = 1e-4) -> str | None:
    """Why `R [3, 3]` is not a rotation (non-finite, not orthonormal within `tol`, or a
    reflection), or None when it is one."""
    if not np.all(np.isfinite(R)):
        return "has non-finite entries"
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    if dev > tol:
        return f"is not orthonormal (max |R^T R - I| = {dev:.2e} > {tol:.0e})"
    if np.linalg.det(R) < 0:
        return "is a reflection (det = -1)"
    return None


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle in degrees between rotations `[..., 3, 3]` (the angle of R_a^T R_b)."""
    R = np.einsum("...ji,...jk->...ik", R_a, R_b)
    # arccos of the trace loses precision at small angles; use atan2 of (sin, cos) instead.
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.linalg.norm(axis, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def yaw_pitch_roll_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Body-to-world rotation of a z-up body with x forward, y left: yaw about z, then pitch about
    the body's y (positive pitches the nose down), then roll about x (radians)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def project_points(
    points: np.ndarray, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int, near: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`(inside [..., N] bool, u, v, z [..., N])`: pixel coordinates and z-depth of world points
    `[N, 3]` in a camera `c2w_cv [..., 4, 4]` (camera-to-world, OpenCV axes; a stack of cameras
    with `K [..., 3, 3]` gives one row each); inside = in front (z > near) and in the image.
    u, v are -1 behind the camera."""
    pc = (points - c2w_cv[..., None, :3, 3]) @ c2w_cv[..., :3, :3]
    z = pc[..., 2]
    front = z > near
    zs = np.where(front, z, 1.0)
    u = np.where(front, K[..., 0, 0, None] * pc[..., 0] / zs + K[..., 0, 2, None], -1.0)
    v = np.where(front, K[..., 1, 1, None] * pc[..., 1] / zs + K[..., 1, 2, None], -1.0)
    return front & (u >= 0) & (u < width) & (v >= 0) & (v < height), u, v, z


# Body (x forward, y left, z up) → OpenCV camera looking along the body's x: the camera's
# z (forward) = body x, camera x (right) = -body y, camera y (down) = -body z.
R_BODY_CAM_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def w2c_cv_from_c2w_cv(c2w_cv: torch.Tensor) -> torch.Tensor:
    """`[..., 4, 4]` world-to-camera from camera-to-world `[..., 3, 4]` or `[..., 4, 4]`, both
    OpenCV axes, inverted analytically (no `linalg.inv`, no host sync)."""
    R, t = c2w_cv[..., :3, :3], c2w_cv[..., :3, 3:4]
    out = torch.zeros(c2w_cv.shape[:-2] + (4, 4), device=c2w_cv.device, dtype=c2w_cv.dtype)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:4] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def w2c_cv_from_c2w_gl(c2w_gl: torch.Tensor) -> torch.Tensor:
    """`[C, 4, 4]` world-to-camera (OpenCV axes, gsplat's `viewmats`) from camera-to-world in OpenGL
    axes `[C, 3, 4]` or `[C, 4, 4]` (nerfstudio's cameras), inverted analytically."""
    flip = torch.tensor([1.0, -1.0, -1.0, 1.0], device=c2w_gl.device, dtype=c2w_gl.dtype)
    return w2c_cv_from_c2w_cv(c2w_gl[:, :3, :4] * flip)


def points_from_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points `[H, W, 3]` (OpenCV) from z-depth `[H, W, 1]` and intrinsics `K [3, 3]`;
    pixel centres at +0.5."""
    h, w = depth.shape[:2]
    v, u = torch.meshgrid(
        torch.arange(h, device=depth.device, dtype=depth.dtype) + 0.5,
        torch.arange(w, device=depth.device, dtype=depth.dtype) + 0.5,
        indexing="ij",
    )
    z = depth[..., 0]
    return torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], dim=-1)


def normals_from_depth(depth: Tensor, K: Tensor, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Camera-frame unit normals `[H, W, 3]` (OpenCV, facing the camera) by central differences of
    the back-projected depth, and where they are defined `[H, W, 1]`: interior pixels whose four
    neighbours are valid (and, if given, `valid` itself)."""
    p = points_from_depth(depth, K)
    dx = p[1:-1, 2:] - p[1:-1, :-2]  # along +u
    dy = p[2:, 1:-1] - p[:-2, 1:-1]  # along +v
    n = torch.cross(dy, dx, dim=-1)  # points towards the camera (-z) for a surface facing it
    n = torch.nn.functional.normalize(n, dim=-1)
    out = torch.zeros_like(p)
    out[1:-1, 1:-1] = n
    ok = torch.zeros(depth.shape, dtype=torch.bool, device=depth.device)
    if valid is None:
        valid = depth > 0
    v = valid[..., 0]
    ok[1:-1, 1:-1, 0] = v[1:-1, 1:-1] & v[1:-1, 2:] & v[1:-1, :-2] & v[2:, 1:-1] & v[:-2, 1:-1]
    return out, ok


def project(points: Tensor, w2c_cv: Tensor, K: Tensor, width: int, height: int, near: float = 0.1):
    """`(inside [N] bool, pixel column [N], pixel row [N], z [N])` of submap-frame points `[N, 3]`:
    inside = in front of the camera (z > near) and inside its image."""
    pc = points @ w2c_cv[:3, :3].T + w2c_cv[:3, 3]
    z = pc[:, 2]
    zs = z.clamp_min(1e-6)
    u = K[0, 0] * pc[:, 0] / zs + K[0, 2]
    v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
    inside = (z > near) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return inside, u.long().clamp(0, width - 1), v.long().clamp(0, height - 1), z
