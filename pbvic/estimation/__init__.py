"""Object-pose estimation: surfaces, measurement models with screw Jacobians, the error-state EKF."""

from .ekf import EKFConfig, ObjectPoseEKF, StepReport, default_P0
from .measurements import contact_constraint, force_normal, image_points, paper_dhq, paper_dhq_value, seven_param
from .surfaces import Ellipsoid, Plane, Sphere, Surface

__all__ = [
    "EKFConfig",
    "ObjectPoseEKF",
    "StepReport",
    "default_P0",
    "contact_constraint",
    "force_normal",
    "image_points",
    "paper_dhq",
    "paper_dhq_value",
    "seven_param",
    "Surface",
    "Plane",
    "Sphere",
    "Ellipsoid",
]
