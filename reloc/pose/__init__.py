"""Pose estimation against trained Gaussian-splat submaps (issue #7): geometric core.

Frames: submap frame in metres; cameras in OpenCV axes (x right, y down, z forward);
`c2w_cv` is camera-to-submap; pixel centres sit at +0.5 (the centre of pixel column i is x = i + 0.5).

- `ellicell`: Radiant Ellicell ray casting on each Gaussian's own axes, and the choice of which
  Gaussians cast rays.
- `solvers`: camera centre from weighted lines, robust rotation from ray-pixel correspondences,
  and the c2w assembly.
"""

from .ellicell import (
    EllicellLayout,
    ellicell_layout,
    ellicell_rays,
    frustum_view_counts,
    ring_counts,
    select_casting_gaussians,
)
from .solvers import (
    DegenerateLinesError,
    DegenerateRotationError,
    RobustCentre,
    RotationSolution,
    angular_residuals,
    c2w_from_rotation_centre,
    centre_from_lines,
    kabsch_rotation,
    line_distances,
    lines_condition,
    pixel_bearings,
    robust_centre_from_lines,
    robust_rotation,
    rotation_from_correspondences,
)

__all__ = [
    "DegenerateLinesError",
    "DegenerateRotationError",
    "EllicellLayout",
    "RobustCentre",
    "RotationSolution",
    "angular_residuals",
    "c2w_from_rotation_centre",
    "centre_from_lines",
    "ellicell_layout",
    "ellicell_rays",
    "frustum_view_counts",
    "kabsch_rotation",
    "line_distances",
    "lines_condition",
    "pixel_bearings",
    "ring_counts",
    "robust_centre_from_lines",
    "robust_rotation",
    "rotation_from_correspondences",
    "select_casting_gaussians",
]
