"""The known shapes of the cell: the tool on the F/T sensor, the pressed object's surface with the point the
task presses on, and the stick's orientation in the object frame (MATH §6.3). Plain values; the builder, the
cell and the simulated world take them from here."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pbvic.estimation.surfaces import Plane, Sphere, Surface
from pbvic.objects import dome_center_o

__all__ = ["R_OBJ_TIP", "ToolSpec", "SHIPPED_TOOL", "ObjectShape", "object_shape"]

#: stick orientation in the object frame: z along −z_o (MATH §6.3); x chosen so the shipped arm reaches it
#: from its home pose without turning the flange half a turn
R_OBJ_TIP = np.diag([-1.0, 1.0, -1.0])
R_OBJ_TIP.setflags(write=False)


@dataclass(frozen=True)
class ToolSpec:
    """The tool on the F/T sensor: its mass [kg], centre of gravity in the sensor frame [m] (for the
    wrench pipeline's gravity compensation) and the radius of its tip sphere [m] (``p_q`` is the sphere's
    centre, MATH §4.2's ``r_s``)."""

    mass_kg: float
    com_m: tuple[float, float, float]
    tip_radius_m: float

    def __post_init__(self):
        com = tuple(float(c) for c in self.com_m)
        if not (math.isfinite(self.mass_kg) and self.mass_kg >= 0.0 and len(com) == 3
                and all(map(math.isfinite, com)) and math.isfinite(self.tip_radius_m) and self.tip_radius_m >= 0.0):
            raise ValueError(f"ToolSpec: expected mass ≥ 0, a finite 3-vector COM and a radius ≥ 0, got {self}")
        object.__setattr__(self, "com_m", com)


#: the tool of the shipped model (pbvic/models/arm6.xml, body "tool" and geom "tip_sphere"; a test checks
#: these against the MuJoCo model)
SHIPPED_TOOL = ToolSpec(mass_kg=0.6, com_m=(0.0, 0.0, 0.07), tip_radius_m=0.01)


@dataclass(frozen=True)
class ObjectShape:
    """The object's known shape: its surface model and the surface point the task presses on (object frame)."""

    surface: Surface
    contact_o: np.ndarray


def object_shape(kind: str, radius_m: float = 0.1) -> ObjectShape:
    """``"plane"``: the landmark plane, pressed at its origin; ``"sphere"``: the dome of ``radius_m`` on the
    landmark plate (pbvic.objects), pressed at its top."""
    if kind == "plane":
        return ObjectShape(Plane(), np.zeros(3))
    if kind == "sphere":
        c = dome_center_o(radius_m)
        return ObjectShape(Sphere(c, radius_m), c + np.array([0.0, 0.0, radius_m]))
    raise ValueError(f"object kind: expected 'plane' or 'sphere', got {kind!r}")
