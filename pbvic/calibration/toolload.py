"""F/T sensor bias and the tool's load (mass, centre of gravity) from static poses, by linear least squares.

At rest, out of contact, the sensor reads (sensor frame, the wrench pipeline's model, pbvic.control.wrench)::

    f = b_f + m R_sᵀ g                      (R_s: the sensor's orientation in the base, g = [0, 0, −9.81])
    τ = b_τ + c × (m R_sᵀ g)

With ``u = R_sᵀ g/|g|`` and ``w = m|g|`` both are linear: ``f = b_f + w u`` in ``(b_f, w)`` and
``τ = b_τ − S(u) (w c)`` in ``(b_τ, w c)``. Each is solved on its own (the force fit gives ``w``, which turns
``w c`` into ``c``). The condition numbers of the two design matrices (``[I, u_i]`` and ``[I, −S(u_i)]``
stacked, both dimensionless) say how well the orientations determine the result; a set whose gravity
directions in the sensor frame do not spread is refused with what to add.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import CalibrationError

__all__ = ["ToolLoadResult", "solve_tool_load", "MIN_POSES", "MAX_CONDITION", "GRAVITY"]

GRAVITY = (0.0, 0.0, -9.81)
MIN_POSES = 4
#: design-matrix condition number beyond which the pose set is refused
MAX_CONDITION = 30.0
#: below this mass the centre of gravity is not reported (nothing to compensate)
MIN_MASS_KG = 0.01


def skew_unchecked(a) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclass
class ToolLoadResult:
    mass_kg: float
    com_m: tuple
    bias_force_N: tuple
    bias_torque_Nm: tuple
    residual_force_N: float  # RMS over poses and axes
    residual_torque_Nm: float
    condition_force: float
    condition_torque: float
    gravity_spread_deg: float  # largest angle between a pose's gravity direction (sensor frame) and their mean
    per_pose: list = field(default_factory=list)  # (name, |force residual| [N], |torque residual| [N·m])
    warnings: list = field(default_factory=list)

    def tool_keys(self) -> dict:
        """The keys of the deployment's ``[tool]`` section this determines."""
        return {"mass_kg": round(self.mass_kg, 5), "com_m": [round(float(c), 6) for c in self.com_m]}

    def to_dict(self) -> dict:
        d = dict(vars(self))
        for k in ("com_m", "bias_force_N", "bias_torque_Nm"):
            d[k] = list(d[k])
        d["per_pose"] = [list(p) for p in self.per_pose]
        return d

    def report(self) -> str:
        c = self.com_m
        lines = [f"tool load and F/T bias from {len(self.per_pose)} static poses",
                 f"  mass_kg = {self.mass_kg:.4f}   com_m = [{c[0]:.5f}, {c[1]:.5f}, {c[2]:.5f}] (sensor frame)",
                 "  bias: force [" + ", ".join(f"{b:.3f}" for b in self.bias_force_N) + "] N, torque ["
                 + ", ".join(f"{b:.4f}" for b in self.bias_torque_Nm) + "] N·m (the run tares it again at start)",
                 f"  residual: {self.residual_force_N:.3f} N, {self.residual_torque_Nm:.4f} N·m RMS",
                 f"  condition of the pose set: force {self.condition_force:.1f}, torque {self.condition_torque:.1f} "
                 f"(≤ {MAX_CONDITION:g}); gravity spread {self.gravity_spread_deg:.0f}° in the sensor frame",
                 "  pose                        |Δf| [N]  |Δτ| [N·m]"]
        lines += [f"  {n:<28}{ef:>9.3f}{et:>11.4f}" for n, ef, et in self.per_pose]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def solve_tool_load(R_base_sensor, force, torque, gravity=GRAVITY, names=None) -> ToolLoadResult:
    """Bias, mass and centre of gravity from per-pose sensor orientations (3×3 each) and mean readings
    (force [N] and torque [N·m], 3 each, sensor frame). See the module docstring."""
    R = np.asarray(R_base_sensor, dtype=float)
    f = np.asarray(force, dtype=float)
    t = np.asarray(torque, dtype=float)
    n = R.shape[0] if R.ndim == 3 else 0
    if R.shape != (n, 3, 3) or f.shape != (n, 3) or t.shape != (n, 3):
        raise ValueError(f"solve_tool_load: expected n×3×3 orientations and n×3 force and torque, got "
                         f"{R.shape}, {f.shape}, {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(f)) and np.all(np.isfinite(t))):
        raise CalibrationError("F/T calibration: a pose has a non-finite orientation or reading: record it again")
    names = list(names) if names is not None else [f"pose_{i:03d}" for i in range(n)]
    if n < MIN_POSES:
        raise CalibrationError(f"only {n} static pose(s), the F/T calibration needs at least {MIN_POSES}: add poses "
                               "with the tool pointing down, tilted and horizontal")
    g = np.asarray(gravity, dtype=float)
    g_norm = float(np.linalg.norm(g))
    u = np.einsum("nji,j->ni", R, g / g_norm)  # R_sᵀ ĝ per pose
    A_f = np.zeros((3 * n, 4))
    A_t = np.zeros((3 * n, 6))
    for i in range(n):
        A_f[3 * i:3 * i + 3, :3] = np.eye(3)
        A_f[3 * i:3 * i + 3, 3] = u[i]
        A_t[3 * i:3 * i + 3, :3] = np.eye(3)
        A_t[3 * i:3 * i + 3, 3:] = -skew_unchecked(u[i])
    cond_f, cond_t = float(np.linalg.cond(A_f)), float(np.linalg.cond(A_t))
    mean_u = u.mean(axis=0)
    mean_u /= max(np.linalg.norm(mean_u), 1e-12)
    spread = float(np.degrees(np.arccos(np.clip(u @ mean_u, -1.0, 1.0))).max())
    if not (cond_f <= MAX_CONDITION and cond_t <= MAX_CONDITION):
        raise CalibrationError(
            f"the {n} poses do not turn gravity enough in the sensor frame (it stays within {spread:.0f}° of one "
            f"direction; condition numbers force {cond_f:.0f}, torque {cond_t:.0f}, at most {MAX_CONDITION:g}): "
            "the bias cannot be told from the tool's weight and its centre of gravity. Add poses with the tool "
            "tilted by 45–90° about two different axes and turned about its own axis")
    x_f, *_ = np.linalg.lstsq(A_f, f.ravel(), rcond=None)
    x_t, *_ = np.linalg.lstsq(A_t, t.ravel(), rcond=None)
    w = float(x_f[3])
    mass = w / g_norm
    warnings = []
    if mass < MIN_MASS_KG:
        com = (0.0, 0.0, 0.0)
        warnings.append(f"the tool weighs {mass * 1e3:.1f} g: its centre of gravity is not measurable and is "
                        "written as 0")
    else:
        com = tuple(float(v) for v in x_t[3:] / w)
    r_f = (f.ravel() - A_f @ x_f).reshape(n, 3)
    r_t = (t.ravel() - A_t @ x_t).reshape(n, 3)
    per_pose = [(nm, float(np.linalg.norm(a)), float(np.linalg.norm(b))) for nm, a, b in zip(names, r_f, r_t)]
    res_f = float(np.sqrt(np.mean(r_f ** 2)))
    res_t = float(np.sqrt(np.mean(r_t ** 2)))
    if res_f > 0.05 * max(w, 1.0):
        warnings.append(f"the force residual ({res_f:.2f} N) is large against the tool's weight ({w:.1f} N): was the "
                        "arm at rest and out of contact at every pose?")
    return ToolLoadResult(mass_kg=float(mass), com_m=com, bias_force_N=tuple(float(v) for v in x_f[:3]),
                          bias_torque_Nm=tuple(float(v) for v in x_t[:3]), residual_force_N=res_f,
                          residual_torque_Nm=res_t, condition_force=cond_f, condition_torque=cond_t,
                          gravity_spread_deg=spread, per_pose=per_pose, warnings=warnings)
