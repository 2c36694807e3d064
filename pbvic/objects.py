"""Object layouts shared by the estimator, the simulation and the scenarios (MATH.md §2.1).

Object frame: origin on the surface carrying the landmarks, ``z_o`` the outward normal. The 8 landmarks
are the corners of two 10×20 cm rectangles, ``x ∈ {−0.20, −0.10} ∪ {0.10, 0.20}``, ``y ∈ {−0.10, 0.10}``;
the contact point of the paper's task is the object origin, between the rectangles.

The sphere object is a dome (a spherical cap) standing on the same landmark plate: centre
``^o c = [0, 0, −ρ/2]``, radius ``ρ``, so its top is ``ρ/2`` above the plate, on the ``z_o`` axis.
"""

from __future__ import annotations

import numpy as np

#: landmark centres in the object frame [m], in the fixed order every module uses (N×3)
PAPER_LANDMARKS_O = np.array(
    [[x, y, 0.0] for x in (-0.20, -0.10, 0.10, 0.20) for y in (-0.10, 0.10)], dtype=float
)
PAPER_LANDMARKS_O.setflags(write=False)

#: diameter of the dark landmark disks [m] (≈ 10 px at 1.2 m with a 640×480, 45° camera)
LANDMARK_DIAMETER_M = 0.024

#: default dome radius of the sphere object [m]
DEFAULT_SPHERE_RADIUS_M = 0.10


def dome_center_o(radius_m: float) -> np.ndarray:
    """Centre of the dome's sphere in the object frame for a dome of radius ``radius_m``."""
    if not (np.isfinite(radius_m) and 0.0 < radius_m <= 0.10):
        raise ValueError(f"sphere radius: expected 0 < radius_m <= 0.10 m (the dome must leave the landmarks free), got {radius_m}")
    return np.array([0.0, 0.0, -0.5 * radius_m])
