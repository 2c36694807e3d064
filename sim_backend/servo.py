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

Defaults: ``Kp = 2π·10 s⁻¹``, ``w_v = 2π·50 rad/s``: poles at about −87 and −227 rad/s, a −3 dB
closed-loop bandwidth of about 12–13 Hz per joint (computed by :meth:`JointServo.bandwidth_hz`), and a
static joint stiffness ``Kv_i·Kp`` against external torques (the servo compliance in series with the
contact, see :meth:`JointServo.joint_stiffness`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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

    def validate(self) -> None:
        if not (math.isfinite(self.position_gain) and self.position_gain > 0):
            raise ValueError(f"servo.position_gain: expected > 0 [1/s], got {self.position_gain}")
        if not (math.isfinite(self.velocity_bandwidth) and self.velocity_bandwidth > 0):
            raise ValueError(f"servo.velocity_bandwidth: expected > 0 [rad/s], got {self.velocity_bandwidth}")
        if len(self.torque_limits) != 6 or not all(math.isfinite(t) and t > 0 for t in self.torque_limits):
            raise ValueError(f"servo.torque_limits: expected 6 positive values [N·m], got {self.torque_limits}")
        if int(self.command_delay_steps) != self.command_delay_steps or self.command_delay_steps < 0:
            raise ValueError(f"servo.command_delay_steps: expected an integer >= 0, got {self.command_delay_steps}")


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
        for k, a in enumerate(self._act):
            m.actuator_gainprm[a, :] = 0.0
            m.actuator_biasprm[a, :] = 0.0
            m.actuator_gainprm[a, 0] = self.kv[k] * self.kp
            m.actuator_biasprm[a, 1] = -self.kv[k] * self.kp
            m.actuator_biasprm[a, 2] = -self.kv[k]
        self._delay = int(cfg.command_delay_steps)
        self._line = np.tile(np.asarray(q_home, dtype=float), (self._delay + 1, 1))
        self._head = 0
        self.target = self._line[0].copy()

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
        self.d.ctrl[self._act] = q

    def apply(self) -> None:
        """Advance the delay line one cycle and write the actuator inputs (once per 1 ms step)."""
        if self._delay == 0:
            self.d.ctrl[self._act] = self.target
            return
        line = self._line
        line[self._head] = self.target
        self._head = (self._head + 1) % (self._delay + 1)
        # the oldest entry is at the new head position
        self.d.ctrl[self._act] = line[self._head]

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
        G = kv * self.kp / (M * s**2 + (kv + b) * s + kv * self.kp) * np.exp(-s * delay)
        return G

    def bandwidth_hz(self, joint: int) -> float:
        """−3 dB closed-loop bandwidth of joint ``joint`` [Hz] (linear model at the home inertia)."""
        f = np.linspace(0.1, 200.0, 20000)
        mag = np.abs(self.transfer(joint, f))
        below = np.nonzero(mag < 1.0 / math.sqrt(2.0))[0]
        return float(f[below[0]]) if below.size else float("inf")

    def joint_stiffness(self) -> np.ndarray:
        """Static servo stiffness per joint against external torques [N·m/rad] (= Kv_i·Kp)."""
        return self.kv * self.kp
