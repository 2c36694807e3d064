"""Joint position servo of the simulated arm, shaped like an industrial cascaded position loop.

Per joint ``i`` (1 kHz, applied by MuJoCo in C inside ``mj_step``)::

    tau_i = Kv_i * ( Kp * (q_ref_i + dq_ff_i / Kp - q_i) - dq_i )  +  g_i(q)        |tau_i| <= tau_max_i

* outer position loop: proportional gain ``Kp`` [1/s] (``position_gain``);
* inner velocity loop: gain ``Kv_i = w_v * M_ii(q_home)`` [N·m·s/rad], i.e. the velocity-loop bandwidth
  ``w_v`` [rad/s] (``velocity_bandwidth``) scaled by the joint's own inertia (diagonal of the joint-space
  mass matrix incl. armature, evaluated once at the home configuration — like a drive tuned at one pose);
* ``g(q)``: gravity torque of the model (MuJoCo's gravity compensation routed through the actuators with
  ``actuatorgravcomp``, so that it counts against the torque limit) — what a controller with a dynamic
  model feeds forward;
* torque limits per joint (``torque_limits``) on the sum (joint ``actuatorfrcrange``);
* an optional command delay of ``command_delay_steps`` controller cycles (a real controller applies the
  set-point received in cycle k in cycle k+1).

The law is exactly a MuJoCo ``position`` actuator with ``kp = Kv_i*Kp`` and ``kv = Kv_i`` (velocity
feed-forward enters as ``ctrl = q_ref + dq_ff/Kp``); with the ``implicitfast`` integrator the velocity
gain is integrated implicitly. Per joint the closed loop (inertia ``M_ii``, joint damping ``b_i``) is::

    M_ii s² + (Kv_i + b_i) s + Kv_i Kp = Kv_i Kp          (plus the delay)

Defaults (measured on this model, tests/test_sim_devices.py): ``Kp = 2π·10 s⁻¹``, ``w_v = 2π·50 rad/s``,
one cycle of command delay: poles about −86 and −230 rad/s (no overshoot), a −3 dB closed-loop bandwidth of
11.8–12.2 Hz per joint incl. the delay (:meth:`JointServo.bandwidth_hz`), 10–90 % rise time ≈ 28 ms for a
small step; static joint stiffness ``Kv_i·Kp`` (:meth:`JointServo.joint_stiffness`) ≈ 2.0e5, 2.2e5, 8.5e4,
6.4e3, 6.5e3, 2.0e3 N·m/rad, i.e. ≈ 1.84e5 N/m at the tip along the vertical at home. In series with the
46 kN/m contact: commanded penetration 1 mm → 0.81 mm real, 4 mm → 3.25 mm (linear, ratio 0.81).
With ``velocity_integral_time_s > 0`` (PI velocity loop) the static compliance vanishes (commanded = real
penetration in steady state, within 0.5 % after 1.5 s for T_i = 50 ms); the dynamic one stays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = ["ServoConfig", "JointServo"]


@dataclass
class ServoConfig:
    #: outer position-loop gain Kp [1/s]
    position_gain: float = 2.0 * math.pi * 10.0
    #: inner velocity-loop bandwidth w_v [rad/s]; Kv_i = w_v * M_ii(home)
    velocity_bandwidth: float = 2.0 * math.pi * 50.0
    #: per-joint torque limits [N·m] (on servo + gravity compensation)
    torque_limits: tuple = (3000.0, 3000.0, 1500.0, 300.0, 300.0, 150.0)
    #: set-point delay in controller cycles (0: the set-point written before step k acts in step k)
    command_delay_steps: int = 1
    #: feed the model's gravity torque forward
    gravity_compensation: bool = True
    #: integral time T_i [s] of a PI velocity loop (0: P velocity loop, the default). With integral action
    #: the static servo compliance vanishes (only the dynamic one stays); T_i >~ 4/w_v keeps it well damped
    velocity_integral_time_s: float = 0.0

    def validate(self) -> None:
        if not (math.isfinite(self.position_gain) and self.position_gain > 0):
            raise ValueError(f"servo.position_gain: expected > 0 [1/s], got {self.position_gain}")
        if not (math.isfinite(self.velocity_bandwidth) and self.velocity_bandwidth > 0):
            raise ValueError(f"servo.velocity_bandwidth: expected > 0 [rad/s], got {self.velocity_bandwidth}")
        if len(self.torque_limits) != 6 or not all(math.isfinite(t) and t > 0 for t in self.torque_limits):
            raise ValueError(f"servo.torque_limits: expected 6 positive values [N·m], got {self.torque_limits}")
        if not (math.isfinite(self.velocity_integral_time_s) and self.velocity_integral_time_s >= 0):
            raise ValueError(f"servo.velocity_integral_time_s: expected >= 0 s, got {self.velocity_integral_time_s}")
        if int(self.command_delay_steps) != self.command_delay_steps or self.command_delay_steps < 0:
            raise ValueError(f"servo.command_delay_steps: expected an integer >= 0, got {self.command_delay_steps}")


def _as_slice(idx):
    idx = np.asarray(idx, dtype=int)
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class JointServo:
    """The servo of one compiled world: configures the actuators and holds the set-point pipeline.

    ``set_target`` stores the newest set-point; ``apply`` (called by the world once per step, before
    ``mj_step``) moves the delay line and writes ``d.ctrl``. No allocation per step.
    """

    def __init__(self, m: mujoco.MjModel, d: mujoco.MjData, cfg: ServoConfig, joint_ids, actuator_ids,
                 dof_ids, q_home: np.ndarray):
        cfg.validate()
        self.cfg = cfg
        self.m, self.d = m, d
        self.n = len(joint_ids)
        self._act = np.asarray(actuator_ids, dtype=int)
        if np.all(np.diff(self._act) == 1):
            self._act = slice(int(self._act[0]), int(self._act[-1]) + 1)
        self._dof = np.asarray(dof_ids, dtype=int)
        self._qadr = np.array([m.jnt_qposadr[j] for j in joint_ids], dtype=int)
        self.kp = float(cfg.position_gain)
        # inertia at home, incl. armature
        d2 = mujoco.MjData(m)
        d2.qpos[self._qadr] = q_home
        mujoco.mj_forward(m, d2)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d2, M)
        self.inertia_home = np.array([M[i, i] for i in self._dof])
        self.joint_damping = np.array([m.dof_damping[i] for i in self._dof])
        self.kv = cfg.velocity_bandwidth * self.inertia_home  # N·m·s/rad
        for k, a in enumerate(np.asarray(actuator_ids, dtype=int)):
            m.actuator_gainprm[a, :] = 0.0
            m.actuator_biasprm[a, :] = 0.0
            m.actuator_gainprm[a, 0] = self.kv[k] * self.kp
            m.actuator_biasprm[a, 1] = -self.kv[k] * self.kp
            m.actuator_biasprm[a, 2] = -self.kv[k]
        self._delay = int(cfg.command_delay_steps)
        self._line = np.tile(np.asarray(q_home, dtype=float), (self._delay + 1, 1))
        self._head = 0
        self.target = self._line[0].copy()
        # PI velocity loop: z = ∫(Kp(r − q) − q̇)dt enters as ctrl = r + z/(Kp·T_i)
        self._ti = float(cfg.velocity_integral_time_s)
        self._z = np.zeros(self.n)
        self._u = np.zeros(self.n)
        self._qs = _as_slice([m.jnt_qposadr[j] for j in joint_ids])
        self._vs = _as_slice(dof_ids)
        self._dt = float(m.opt.timestep)
        #: anti-windup bound of z [rad]: the integral alone may not ask for more than the torque limit
        self._zmax = np.asarray(cfg.torque_limits, dtype=float) / self.kv
        # d.ctrl of the arm's actuators as a view bound once (None: not contiguous, index every step)
        self._ctrl = d.ctrl[self._act] if isinstance(self._act, slice) else None

    # --- set-point pipeline -------------------------------------------------------------------------
    def set_target(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Newest set-point (already validated by the caller). ``dq`` is a velocity feed-forward."""
        t = self.target
        t[:] = q
        if dq is not None and len(dq) == self.n:
            t += dq / self.kp

    def reset(self, q: np.ndarray) -> None:
        self._line[:] = q
        self.target[:] = q
        self._z[:] = 0.0
        self.d.ctrl[self._act] = q

    def apply(self) -> None:
        """Advance the delay line one cycle and write the actuator inputs (once per 1 ms step)."""
        if self._delay == 0:
            r = self.target
        else:
            line = self._line
            h = self._head
            line[h] = self.target
            h += 1
            if h > self._delay:
                h = 0
            self._head = h
            r = line[h]  # the oldest entry is at the new head position
        if self._ti > 0.0:
            d, u, z = self.d, self._u, self._z
            np.subtract(r, d.qpos[self._qs], out=u)
            u *= self.kp
            u -= d.qvel[self._vs]
            u *= self._dt
            z += u
            np.clip(z, -self._zmax, self._zmax, out=z)
            np.multiply(z, 1.0 / (self.kp * self._ti), out=u)
            u += r
            d.ctrl[self._act] = u
        elif self._ctrl is not None:
            self._ctrl[:] = r
        else:
            self.d.ctrl[self._act] = r

    # --- documented figures -----------------------------------------------------------------------
    def poles(self, joint: int) -> np.ndarray:
        """Continuous closed-loop poles [rad/s] of joint ``joint`` at the home inertia (delay ignored)."""
        M, b, kv = self.inertia_home[joint], self.joint_damping[joint], self.kv[joint]
        return np.roots([M, kv + b, kv * self.kp])

    def transfer(self, joint: int, f_hz: np.ndarray) -> np.ndarray:
        """|q/q_ref| of joint ``joint`` at frequencies ``f_hz``, including the command delay and the
        1 ms zero-order hold approximated as a pure delay of half a step."""
        M, b, kv = self.inertia_home[joint], self.joint_damping[joint], self.kv[joint]
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        delay = (self._delay + 0.5) * self.m.opt.timestep
        if self._ti > 0.0:  # tau = kv(1 + 1/(Ti s))(kp e − s q)
            C = kv * (1.0 + 1.0 / (self._ti * s))
            G = C * self.kp / (M * s**2 + b * s + C * (self.kp + s)) * np.exp(-s * delay)
        else:
            G = kv * self.kp / (M * s**2 + (kv + b) * s + kv * self.kp) * np.exp(-s * delay)
        return G

    def bandwidth_hz(self, joint: int) -> float:
        """−3 dB closed-loop bandwidth of joint ``joint`` [Hz] (linear model at the home inertia)."""
        f = np.linspace(0.1, 200.0, 20000)
        mag = np.abs(self.transfer(joint, f))
        below = np.nonzero(mag < 1.0 / math.sqrt(2.0))[0]
        return float(f[below[0]]) if below.size else float("inf")

    def joint_stiffness(self) -> np.ndarray:
        """Static servo stiffness per joint against external torques [N·m/rad] (= Kv_i·Kp; infinite with
        integral action in the velocity loop)."""
        if self._ti > 0.0:
            return np.full(self.n, np.inf)
        return self.kv * self.kp
