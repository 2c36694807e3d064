"""Task planner in the object frame (MATH.md §8, §6.5).

Path from ``^o p_i`` to ``^o p_f`` at the cruise speed ``v_c`` with acceleration ``a_c`` (the trapezoid of
MATH §8 when nothing moves), phases ``approach → settle → hold → retract → done``, fixed
``^oR_d = diag(1, −1, −1)`` (the stick points into the surface, along −z_o). The desired pose is mapped to
the base frame through a *low-pass filtered* object estimate (first order on the position, slerp on the
orientation), because a step in the estimate is a force step of ``K_e δ`` in contact (§6.5). The raw
estimate is kept for logging.

**Re-planning when the estimate moves.** The path is followed in the object frame by an online trapezoid
(speed ``≤ v_c``, acceleration ``≤ a_c``, braking ``√(2 a_c d)`` before the target). When the filtered
estimate moves, the desired point is first re-expressed in the moved estimate so that the base-frame
reference stays where it is, and the remaining path is re-planned from there. The first contact's
correction of a vision-only estimate (a plane 1–3 cm off) then shortens or lengthens the rest of the
press instead of lifting the tool off (planned relative to the surface, the reference would otherwise
jump with the estimate) or dragging the reference behind a speed-limited estimate; the base-frame
reference never moves faster than ``v_c``.

**The hold is timed from reaching the target.** ``settle``: the reference is at the target depth in the
current filtered estimate and the planner waits until the contact force has settled (its magnitude's
range over ``settle_window`` is below ``settle_pp``); the hold lasts ``t_hold`` from then. If the target
is not reached and settled within ``t_wait_max`` after the nominal end of the approach, the planner
retracts and sets ``hold_timeout`` (a press that never settles is a failure, not a short hold).

An optional ``goto`` phase first moves the desired pose from where the arm is (the pose given to
:meth:`TaskPlanner.start`) to the start of the approach, so that the first reference is not a jump.
Before :meth:`TaskPlanner.start` and before the first object estimate the phase is ``wait``.

**A moving object** (MATH §6.5's ``ṗ_d``): an estimate that carries the object's velocity ``v, ω`` (base
frame, the EKF's twist) is dead-reckoned from its exposure time to each tick, every stage of the low-pass is
carried by the same twist before it is corrected (a first-order low-pass of a ramp lags by ``v·τ``: 0.6 mm at
2 mm/s, a 0.6 N force error in the hold; carried, it lags by nothing), and the path point is carried with the
object: only the estimate's *correction* is re-planned, its motion moves the reference rigidly with the
surface, and ``v_d, w_d`` include it. The twist is clipped to ``v_object_max, w_object_max`` (an estimate's
velocity is trusted only that far); ``velocity_feedforward=False`` is the static-scene planner.

All float math on 3-vectors and quaternions is inline (the planner runs in the 1 kHz tick).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbvic.control.layouts import (PLAN_ANCHOR_QVER, PLAN_GOTO, PLAN_PAR_SIZE, PLAN_QVER, PLAN_RING, PLAN_SCALARS,
                                   PLAN_VECTORS, BufferList, buffer_scalar)
from pbvic.spatial import quat_slerp_floats, rot_to_quat_unchecked

__all__ = ["TrapezoidProfile", "PlannerParams", "TaskPlanner", "CompiledTaskPlanner", "PHASES"]

PHASES = ("wait", "goto", "approach", "settle", "hold", "retract", "done")


def _pos(x, name: str, allow_zero: bool = False) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {x!r}") from None
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        raise ValueError(f"{name}: expected a {'non-negative' if allow_zero else 'positive'} finite number, got {x!r}")
    return v


class TrapezoidProfile:
    """``s(t)``, ``ṡ(t)`` on ``[0, t_f]`` for a path of length ``L`` ([SSVO] Ch. 4, MATH §8).

    Trapezoid when ``L ≥ v_c²/a_c`` (``t_c = v_c/a_c``, ``t_f = L/v_c + t_c``); otherwise triangular with
    ``t_c = √(L/a_c)``, ``t_f = 2 t_c`` and peak speed ``a_c t_c < v_c``. Outside ``[0, t_f]`` the profile is
    at rest at its ends.
    """

    __slots__ = ("L", "v_c", "a_c", "t_c", "t_f", "v_peak", "triangular")

    def __init__(self, L: float, v_c: float, a_c: float):
        self.L = _pos(L, "path length L", allow_zero=True)
        self.v_c = _pos(v_c, "cruise speed v_c")
        self.a_c = _pos(a_c, "acceleration a_c")
        if self.L >= self.v_c * self.v_c / self.a_c:
            self.triangular = False
            self.t_c = self.v_c / self.a_c
            self.t_f = self.L / self.v_c + self.t_c
            self.v_peak = self.v_c
        else:
            self.triangular = True
            self.t_c = math.sqrt(self.L / self.a_c)
            self.t_f = 2.0 * self.t_c
            self.v_peak = self.a_c * self.t_c

    def eval(self, t: float) -> tuple[float, float]:
        """``(s, ṡ)`` at time ``t`` (validated)."""
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"t: expected a number, got {t!r}") from None
        if not math.isfinite(t):
            raise ValueError(f"t: expected a finite time, got {t}")
        return self._eval(t)

    def _eval(self, t: float) -> tuple[float, float]:
        if t <= 0.0:
            return 0.0, 0.0
        if t >= self.t_f:
            return self.L, 0.0
        a, tc, tf = self.a_c, self.t_c, self.t_f
        if t < tc:
            return 0.5 * a * t * t, a * t
        if t < tf - tc:
            return self.v_peak * (t - 0.5 * tc), self.v_peak
        r = tf - t
        return self.L - 0.5 * a * r * r, a * r


def _vec3(x, name: str) -> tuple[float, float, float]:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite 3-vector, got {x!r}")
    return float(a[0]), float(a[1]), float(a[2])


@dataclass(frozen=True)
class PlannerParams:
    """Task parameters; positions in the object frame [m], speeds [m/s], times [s]."""

    p_i_o: tuple = (0.0, 0.0, 0.05)  # approach start (MATH §8: 5 cm above the surface)
    p_f_o: tuple = (0.0, 0.0, -0.05)  # target, 5 cm *below* the surface (outward z_o, MATH §8 DECISION)
    v_c: float = 0.01
    a_c: float = 0.01
    t_hold: float = 2.0
    R_o_d: tuple = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
    tau_filter: float = 0.3  # time constant of the object-estimate low-pass [s]; 0 = no filtering
    # 1: first order; 2: two first-order stages of τ/2 each (critically damped, same delay τ, but 40 dB/decade:
    # in stiff contact the estimate's frame-to-frame jitter above the contact mode goes to the force with K_e)
    filter_order: int = 2
    # speed limit [m/s] on the filtered estimate's translation (0: none). The estimate's correction on the
    # first contact (the contact rows find the surface some mm off) would otherwise lift the reference
    # faster than the approach moves it in, and the tool would bounce off; keep it below v_c and above
    # the object's own speed
    v_filter_max: float = 0.0
    # the hold: target reached (within target_tol [m], in the filtered estimate) and the contact force's
    # magnitude within settle_pp [N] peak-to-peak over the last settle_window [s]; at most t_wait_max [s]
    # after the approach's nominal end, else hold_timeout and retract
    target_tol: float = 1e-4
    settle_pp: float = 1.0
    settle_window: float = 0.3
    t_wait_max: float = 10.0
    dt: float = 0.001  # tick period [s]
    # goto phase (from the arm's pose at start() to the approach start)
    goto: bool = True
    v_goto: float = 0.05  # [m/s]
    w_goto: float = 0.3  # [rad/s]
    t_ramp_goto: float = 0.5  # acceleration time of the goto profile [s]
    # the estimate's velocity carries the filter and the path (a moving object); its bounds [m/s], [rad/s]
    velocity_feedforward: bool = True
    v_object_max: float = 0.02
    w_object_max: float = 0.2
    # time constant [s] of the low-pass on the estimate's twist (per estimate, over the time between their
    # exposures): the EKF's velocity jitters by ~0.2 mm/s in contact, which carried unfiltered doubles the
    # hold's force ripple; 0: none
    tau_velocity: float = 0.5
    _q_o_d: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "p_i_o", _vec3(self.p_i_o, "p_i_o"))
        object.__setattr__(self, "p_f_o", _vec3(self.p_f_o, "p_f_o"))
        for n in ("v_c", "a_c", "dt", "v_goto", "w_goto", "t_ramp_goto", "target_tol", "settle_pp", "settle_window"):
            object.__setattr__(self, n, _pos(getattr(self, n), n))
        if self.filter_order not in (1, 2):
            raise ValueError(f"filter_order: expected 1 or 2, got {self.filter_order!r}")
        for n in ("t_hold", "tau_filter", "v_filter_max", "t_wait_max", "v_object_max", "w_object_max",
                  "tau_velocity"):
            object.__setattr__(self, n, _pos(getattr(self, n), n, allow_zero=True))
        R = np.asarray(self.R_o_d, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-9 or np.linalg.det(R) < 0:
            raise ValueError(f"R_o_d: expected a proper rotation matrix, got {self.R_o_d!r}")
        object.__setattr__(self, "R_o_d", tuple(map(tuple, R.tolist())))
        object.__setattr__(self, "_q_o_d", tuple(rot_to_quat_unchecked(R).tolist()))


def settle_blocks(P: PlannerParams) -> int:
    """Blocks of the settle window's ring (~50 ticks each)."""
    return max(1, int(round(P.settle_window / (50.0 * P.dt))))


def plan_state_size(P: PlannerParams) -> int:
    """Floats of :class:`CompiledTaskPlanner`'s packed state for ``P``."""
    return PLAN_RING + 2 * settle_blocks(P)


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qrot(q, v0, v1, v2):
    w, x, y, z = q
    tx = 2.0 * (y * v2 - z * v1)
    ty = 2.0 * (z * v0 - x * v2)
    tz = 2.0 * (x * v1 - y * v0)
    return v0 + w * tx + (y * tz - z * ty), v1 + w * ty + (z * tx - x * tz), v2 + w * tz + (x * ty - y * tx)


def _qlog(q):
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nv = math.sqrt(x * x + y * y + z * z)
    if nv < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(nv, w) / nv
    return (k * x, k * y, k * z)


def _qexp(r0, r1, r2):
    """Unit quaternion of the rotation vector ``r``."""
    th = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if th < 1e-12:
        return (1.0, 0.5 * r0, 0.5 * r1, 0.5 * r2)
    k = math.sin(0.5 * th) / th
    return (math.cos(0.5 * th), k * r0, k * r1, k * r2)


def _clip3(x, limit: float):
    """``x`` as a float tuple, scaled to a norm of at most ``limit``."""
    x0, x1, x2 = float(x[0]), float(x[1]), float(x[2])
    n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if n > limit:
        k = limit / n
        return (k * x0, k * x1, k * x2)
    return (x0, x1, x2)


def _unit_quat(q, name):
    a = np.asarray(q, dtype=float)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite quaternion [w,x,y,z], got {q!r}")
    n = math.sqrt(float(a @ a))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"{name}: expected a unit quaternion, got norm {n}")
    return tuple((a / n).tolist())


class TaskPlanner:
    """Approach / hold / retract in the object frame, mapped to base through the filtered estimate.

    Use: ``set_estimate(p, q)`` whenever a new object estimate arrives (raw, 26 Hz), ``start(t0, p0, q0)``
    once (``p0, q0``: the pose the reference is at now, for the goto phase), then ``step(t)`` every tick;
    the outputs are the attributes ``p_d, q_d, v_d, w_d`` (float lists) and ``phase``.
    """

    def __init__(self, params: PlannerParams | None = None):
        self.params = params if params is not None else PlannerParams()
        P = self.params
        d = [f - i for f, i in zip(P.p_f_o, P.p_i_o)]
        L = math.sqrt(sum(c * c for c in d))
        self.profile = TrapezoidProfile(L, P.v_c, P.a_c)
        self._u = tuple(c / L for c in d) if L > 0.0 else (0.0, 0.0, 0.0)
        stage_tau = P.tau_filter / P.filter_order
        self._alpha = 1.0 - math.exp(-P.dt / stage_tau) if P.tau_filter > 0.0 else 1.0
        self._two_stage = P.filter_order == 2
        self._step_max = P.v_filter_max * P.dt if P.v_filter_max > 0.0 else math.inf  # [m per tick]
        self.filter_limited = 0  # ticks on which the speed limit held the filtered estimate back
        self._mid_p = [0.0, 0.0, 0.0]  # first stage of the second-order filter
        self._mid_q = (1.0, 0.0, 0.0, 0.0)
        self.raw_p = None  # latest raw estimate (kept for logging)
        self.raw_q = None
        self.filt_p = [0.0, 0.0, 0.0]
        self.filt_q = (1.0, 0.0, 0.0, 0.0)
        self.has_estimate = False
        # the estimate's twist (clipped) and its step per tick: v·dt, Exp(ω·dt) (unit quaternion, base frame)
        self._ff_on = False
        self._ff_v = [0.0, 0.0, 0.0]
        self._ff_w = [0.0, 0.0, 0.0]
        self._ff_dp = [0.0, 0.0, 0.0]
        self._ff_dq = (1.0, 0.0, 0.0, 0.0)
        self.started = False
        self.t0 = 0.0
        self.t_goto = 0.0
        self._goto_prof = None
        self._p0 = (0.0, 0.0, 0.0)
        self._q0 = (1.0, 0.0, 0.0, 0.0)
        self._goto_phi = (0.0, 0.0, 0.0)
        self.p_d = [0.0, 0.0, 0.0]
        self.q_d = [1.0, 0.0, 0.0, 0.0]
        self.v_d = [0.0, 0.0, 0.0]
        self.w_d = [0.0, 0.0, 0.0]
        self.phase = "wait"
        self._rot_key = None  # filt_q the cached rotation (and q_d) belong to
        self._rot = None
        self._qd_rot = None
        self.s = 0.0  # path coordinate: distance from the approach start along the path [m]
        self.rejected = 0
        # online path state, object frame: desired point, its velocity, the current target
        self._a = [0.0, 0.0, 0.0]
        self._va = [0.0, 0.0, 0.0]
        self._target = P.p_f_o
        self._anchor_o = None  # the filtered estimate _a is expressed in
        self._anchor_q = None
        self._moving = False  # approach started (after goto)
        self.t_target = None  # task time at which the target was first reached
        self.t_hold_start = None  # task time at which the hold began
        self.hold_timeout = False  # the press did not settle within t_wait_max
        # ‖h_e‖'s min and max per block of ~50 ticks over the settle window (a ring of blocks)
        n_blk = settle_blocks(P)
        self._blk_n = max(1, int(round(P.settle_window / P.dt / n_blk)))
        self._blk_min = [math.inf] * n_blk
        self._blk_max = [-math.inf] * n_blk
        self._blk_i = self._blk_count = self._blk_filled = 0

    # --- object estimate ------------------------------------------------------------------------------------
    def set_estimate(self, p, q, v=None, w=None, age: float = 0.0) -> None:
        """Validated raw estimate (base frame): position ``p`` and unit quaternion ``q`` [w,x,y,z]; optionally
        the object's velocity ``v`` [m/s] and angular velocity ``w`` [rad/s] and the estimate's ``age`` [s]."""
        if (v is None) != (w is None):
            raise ValueError("object velocity: expected both v and w, or neither")
        if v is not None:
            v, w = _vec3(v, "object velocity"), _vec3(w, "object angular velocity")
        age = float(age)
        if not 0.0 <= age < math.inf:
            raise ValueError(f"estimate age: expected a finite time >= 0, got {age!r}")
        self._set_estimate(_vec3(p, "object position"), _unit_quat(q, "object quaternion"), v, w, age)

    def _set_estimate(self, p, q, v=None, w=None, age: float = 0.0, interval: float = 0.0) -> None:
        """``p, q`` valid; ``v, w`` the object's velocity (finite float 3-sequences; None: not known), ``age``
        [s] since the estimate's exposure at the coming step (it is carried to that step), ``interval`` [s] since the
        previous estimate's exposure (the twist's low-pass step; 0: the twist is taken as it is)."""
        P = self.params
        on = P.velocity_feedforward and v is not None and w is not None
        if on:
            v, w = _clip3(v, P.v_object_max), _clip3(w, P.w_object_max)
            if self._ff_on and interval > 0.0 and P.tau_velocity > 0.0:
                b = 1.0 - math.exp(-interval / P.tau_velocity)
                fv, fw = self._ff_v, self._ff_w
                v = (fv[0] + b * (v[0] - fv[0]), fv[1] + b * (v[1] - fv[1]), fv[2] + b * (v[2] - fv[2]))
                w = (fw[0] + b * (w[0] - fw[0]), fw[1] + b * (w[1] - fw[1]), fw[2] + b * (w[2] - fw[2]))
            on = v[0] != 0.0 or v[1] != 0.0 or v[2] != 0.0 or w[0] != 0.0 or w[1] != 0.0 or w[2] != 0.0
        self._ff_on = on
        if on:
            dt = P.dt
            self._ff_v[:] = v
            self._ff_w[:] = w
            self._ff_dp[:] = (v[0] * dt, v[1] * dt, v[2] * dt)
            self._ff_dq = _qexp(w[0] * dt, w[1] * dt, w[2] * dt)
            if age > 0.0:  # to the last tick: the next step's filter tick carries it to its own time
                c = age - dt
                p = (p[0] + v[0] * c, p[1] + v[1] * c, p[2] + v[2] * c)
                q = _qmul(_qexp(w[0] * c, w[1] * c, w[2] * c), q)
        else:
            self._ff_v[:] = self._ff_w[:] = self._ff_dp[:] = (0.0, 0.0, 0.0)
            self._ff_dq = (1.0, 0.0, 0.0, 0.0)
        self.raw_p, self.raw_q = tuple(p), tuple(q)
        if not self.has_estimate:  # the first estimate initialises the filter
            self.filt_p[:] = p
            self.filt_q = tuple(q)
            self._mid_p[:] = p
            self._mid_q = tuple(q)
            self.has_estimate = True

    def forget(self) -> None:
        """Drop the estimate and the task (an aborted task): ``wait`` until an estimate and a start come
        again; the next estimate initialises the filter afresh, so nothing of the old plan survives."""
        self.started = False
        self.has_estimate = False
        self.raw_p = self.raw_q = None
        self._ff_on = False
        self._moving = False
        self.phase = "wait"

    def filter_step(self) -> None:
        """One tick of the estimate low-pass (exact first-order discretisation, α = 1 − e^(−dt/τ)); the
        output's translation moves at most ``v_filter_max·dt`` per tick."""
        if not self.has_estimate:
            return
        a, p = self._alpha, self.filt_p
        if self._ff_on:  # every stage carried by the twist, then corrected
            dp, dq = self._ff_dp, self._ff_dq
            r = self.raw_p
            self.raw_p = (r[0] + dp[0], r[1] + dp[1], r[2] + dp[2])
            self.raw_q = _qmul(dq, self.raw_q)
            if self._two_stage:
                m = self._mid_p
                m[0] += dp[0]
                m[1] += dp[1]
                m[2] += dp[2]
                self._mid_q = _qmul(dq, self._mid_q)
            p[0] += dp[0]
            p[1] += dp[1]
            p[2] += dp[2]
            self.filt_q = _qmul(dq, self.filt_q)
        r, rq = self.raw_p, self.raw_q
        if self._two_stage:
            m = self._mid_p
            m[0] += a * (r[0] - m[0])
            m[1] += a * (r[1] - m[1])
            m[2] += a * (r[2] - m[2])
            if self._mid_q != rq:
                self._mid_q = quat_slerp_floats(self._mid_q, rq, a)
            r, rq = m, self._mid_q
        d0, d1, d2 = a * (r[0] - p[0]), a * (r[1] - p[1]), a * (r[2] - p[2])
        dd = d0 * d0 + d1 * d1 + d2 * d2
        lim = self._step_max
        if dd > lim * lim:
            k = lim / math.sqrt(dd)
            d0, d1, d2 = k * d0, k * d1, k * d2
            self.filter_limited += 1
        p[0] += d0
        p[1] += d1
        p[2] += d2
        q0 = self.filt_q
        if q0 != rq:  # tuples: equal once converged, then slerp is the identity
            self.filt_q = quat_slerp_floats(q0, rq, a)

    # --- task ---------------------------------------------------------------------------------------------------
    def _target_start(self):
        """Base-frame pose of the approach start under the filtered estimate."""
        P = self.params
        o, qo = self.filt_p, self.filt_q
        rx, ry, rz = _qrot(qo, *P.p_i_o)
        return (o[0] + rx, o[1] + ry, o[2] + rz), _qmul(qo, P._q_o_d)

    def start(self, t0: float, p0=None, q0=None) -> None:
        """Start the task at time ``t0``; with ``p0, q0`` (current reference pose) a goto phase comes first."""
        if not self.has_estimate:
            raise ValueError("TaskPlanner.start: no object estimate yet (call set_estimate first)")
        t0 = float(t0)
        if not math.isfinite(t0):
            raise ValueError(f"t0: expected a finite time, got {t0}")
        self.t0 = t0
        self.started = True
        self.t_goto = 0.0
        # planned on the estimate of now: the filter starts at the newest raw estimate (a start after a
        # finished or aborted task must not begin from where the filter had got to before)
        self.filt_p[:] = self._mid_p[:] = self.raw_p
        self.filt_q = self._mid_q = self.raw_q
        self._goto_prof = None
        P = self.params
        self._moving = False
        self._target = P.p_f_o
        self._va[:] = (0.0, 0.0, 0.0)
        self.t_target = self.t_hold_start = None
        self.hold_timeout = False
        self.phase = "wait"
        self._reset_settle()
        if P.goto and p0 is not None and q0 is not None:
            self._p0 = _vec3(p0, "p0")
            self._q0 = _unit_quat(q0, "q0")
            pt, qt = self._target_start()
            dist = math.sqrt(sum((a - b) ** 2 for a, b in zip(pt, self._p0)))
            qt = qt if sum(a * b for a, b in zip(qt, self._q0)) >= 0.0 else tuple(-c for c in qt)
            self._goto_phi = _qlog(_qmul(qt, (self._q0[0], -self._q0[1], -self._q0[2], -self._q0[3])))
            ang = math.sqrt(sum(c * c for c in self._goto_phi))
            t_cruise = max(dist / P.v_goto, ang / P.w_goto)
            if t_cruise > 1e-9:
                v = 1.0 / t_cruise
                self._goto_prof = TrapezoidProfile(1.0, v, v / P.t_ramp_goto)
                self.t_goto = self._goto_prof.t_f

    @property
    def t_end(self) -> float:
        """Nominal task time (since start) at which the retract ends: the hold starting when the approach
        ends, as when the estimate does not move."""
        return self.t_goto + 2.0 * self.profile.t_f + self.params.t_hold

    def step(self, t: float, h_e=None) -> str:
        """Filter the estimate once and compute ``p_d, q_d, v_d, w_d, phase`` at time ``t``; ``h_e``
        (the measured contact force, base frame) tells when the force has settled for the hold (``None``:
        no force measurement, taken as settled). A non-finite ``t`` is rejected (counted in ``rejected``):
        nothing changes."""
        if t - t != 0.0:  # NaN or ±inf (cheaper than math.isfinite on the hot path)
            self.rejected += 1
            return self.phase
        self.filter_step()
        w = self.w_d
        w[0] = w[1] = w[2] = 0.0
        if not (self.started and self.has_estimate):
            self.phase = "wait"
            return self.phase
        tau = t - self.t0
        if tau < self.t_goto:
            self._goto(tau)
            return self.phase
        tau -= self.t_goto
        P = self.params
        o, qo = self.filt_p, self.filt_q
        # rotation matrix of the filtered estimate once per change of filt_q (the filter rebinds the tuple
        # whenever it moves), with q_d
        if qo is not self._rot_key:
            qw, qx, qy, qz = qo
            xx, yy, zz = qx * qx, qy * qy, qz * qz
            xy, xz, yz = qx * qy, qx * qz, qy * qz
            wx, wy, wz = qw * qx, qw * qy, qw * qz
            self._rot = (1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
                         2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
                         2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy))
            self._qd_rot = _qmul(qo, P._q_o_d)
            self._rot_key = qo
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._rot
        a = self._a
        if not self._moving:  # the approach's first tick: at its start, s(0) = 0
            self._moving = True
            a[:] = P.p_i_o
            self._anchor_o, self._anchor_q = list(o), qo
            dist = math.inf
        else:
            if qo is not self._anchor_q or o != self._anchor_o:
                # the estimate moved: keep the base-frame reference (carried with the object by its twist),
                # re-express it in the moved estimate
                pd = self.p_d
                if self._ff_on:
                    ao, dp = self._anchor_o, self._ff_dp
                    c0, c1, c2 = _qrot(self._ff_dq, pd[0] - ao[0], pd[1] - ao[1], pd[2] - ao[2])
                    d0, d1, d2 = ao[0] + dp[0] + c0 - o[0], ao[1] + dp[1] + c1 - o[1], ao[2] + dp[2] + c2 - o[2]
                else:
                    d0, d1, d2 = pd[0] - o[0], pd[1] - o[1], pd[2] - o[2]
                a[0] = r00 * d0 + r10 * d1 + r20 * d2
                a[1] = r01 * d0 + r11 * d1 + r21 * d2
                a[2] = r02 * d0 + r12 * d1 + r22 * d2
                self._anchor_o[:] = o
                self._anchor_q = qo
            dist = self._track(self._target)
        self._advance_phase(tau, dist, h_e)
        pi, u = P.p_i_o, self._u
        self.s = (a[0] - pi[0]) * u[0] + (a[1] - pi[1]) * u[1] + (a[2] - pi[2]) * u[2]
        pd = self.p_d
        pd[0] = o[0] + r00 * a[0] + r01 * a[1] + r02 * a[2]
        pd[1] = o[1] + r10 * a[0] + r11 * a[1] + r12 * a[2]
        pd[2] = o[2] + r20 * a[0] + r21 * a[1] + r22 * a[2]
        va, vd = self._va, self.v_d
        vd[0] = r00 * va[0] + r01 * va[1] + r02 * va[2]
        vd[1] = r10 * va[0] + r11 * va[1] + r12 * va[2]
        vd[2] = r20 * va[0] + r21 * va[1] + r22 * va[2]
        if self._ff_on:  # the surface point's own velocity: v + ω × (p_d − o)
            v, wo = self._ff_v, self._ff_w
            e0, e1, e2 = pd[0] - o[0], pd[1] - o[1], pd[2] - o[2]
            vd[0] += v[0] + (wo[1] * e2 - wo[2] * e1)
            vd[1] += v[1] + (wo[2] * e0 - wo[0] * e2)
            vd[2] += v[2] + (wo[0] * e1 - wo[1] * e0)
            w[0], w[1], w[2] = wo
        self.q_d[:] = self._qd_rot
        return self.phase

    def _goto(self, tau: float) -> None:
        self.phase = "goto"
        sig, dsig = self._goto_prof._eval(tau)
        pt, qt = self._target_start()
        p0 = self._p0
        for i in range(3):
            d = pt[i] - p0[i]
            self.p_d[i] = p0[i] + sig * d
            self.v_d[i] = dsig * d
        self.q_d[:] = quat_slerp_floats(self._q0, qt, sig)
        ph, w = self._goto_phi, self.w_d
        w[0], w[1], w[2] = dsig * ph[0], dsig * ph[1], dsig * ph[2]
        self.s = sig

    def _track(self, target) -> float:
        """One tick of the online trapezoid from the desired point toward ``target`` (object frame):
        speed along the straight line to it at most ``v_c``, changing by at most ``a_c·dt`` per tick,
        braking so as to stop on the target; lands on it exactly. The step is the mean of the speeds at
        both ends of the tick, so with nothing moving the path is the trapezoid ``s(t)`` of MATH §8 at the
        ticks. Returns the distance left."""
        P, a, va = self.params, self._a, self._va
        e0, e1, e2 = target[0] - a[0], target[1] - a[1], target[2] - a[2]
        d = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if d == 0.0:
            va[0] = va[1] = va[2] = 0.0
            return 0.0
        inv = 1.0 / d
        e0, e1, e2 = e0 * inv, e1 * inv, e2 * inv
        dt, ac = P.dt, P.a_c
        # the speed already along the new line (a re-planned path cannot reverse the motion in one tick)
        v = max(va[0] * e0 + va[1] * e1 + va[2] * e2, 0.0)
        # braking: at a tick k ticks before the stop, v = a·k·dt and d = ½·a·(k·dt)², so √(2ad) − a·dt is
        # the speed one tick later
        v1 = max(min(v + ac * dt, P.v_c, math.sqrt(2.0 * ac * d) - ac * dt), 0.0)
        step = max(0.5 * (v + v1) * dt, 0.5 * ac * dt * dt)  # a residue below ½·a·dt² is taken at once
        if step >= d:
            a[0], a[1], a[2] = target
            va[0] = va[1] = va[2] = 0.0
            return 0.0
        a[0] += step * e0
        a[1] += step * e1
        a[2] += step * e2
        va[0], va[1], va[2] = v1 * e0, v1 * e1, v1 * e2
        return d - step

    def _force_settled(self, h_e) -> bool:
        """Range of ``‖h_e‖`` over the last ``settle_window`` (a ring of per-block min/max) below
        ``settle_pp``; ``None``: no force measurement, settled."""
        if h_e is None:
            return True
        f = math.sqrt(h_e[0] * h_e[0] + h_e[1] * h_e[1] + h_e[2] * h_e[2])
        i, lo, hi = self._blk_i, self._blk_min, self._blk_max
        if self._blk_count == 0:
            lo[i] = hi[i] = f
        elif f < lo[i]:
            lo[i] = f
        elif f > hi[i]:
            hi[i] = f
        self._blk_count += 1
        if self._blk_count < self._blk_n:
            return False  # decided at block ends only: a block holds a complete stretch of the window
        self._blk_count = 0
        self._blk_i = (i + 1) % len(lo)
        self._blk_filled += 1
        # decided once the ring holds a whole window
        return self._blk_filled >= len(lo) and max(hi) - min(lo) <= self.params.settle_pp

    def _reset_settle(self) -> None:
        self._blk_min[:] = [math.inf] * len(self._blk_min)
        self._blk_max[:] = [-math.inf] * len(self._blk_max)
        self._blk_i = self._blk_count = self._blk_filled = 0

    def _advance_phase(self, tau: float, dist: float, h_e) -> None:
        P, ph = self.params, self.phase
        if ph in ("goto", "wait"):
            ph = "approach"
        if ph in ("approach", "settle"):
            # reached: within target_tol of the target (the re-planned reference chases an estimate that
            # keeps wandering by its noise, so it rarely lands on the target exactly)
            at_target = dist <= P.target_tol
            if at_target and self.t_target is None:
                self.t_target = tau
            if not at_target:
                if ph == "settle":
                    self._reset_settle()
                ph = "approach"
            else:
                if ph == "approach":
                    self._reset_settle()
                ph = "settle"
                if self._force_settled(h_e):
                    ph = "hold"
                    self.t_hold_start = tau
            if ph != "hold" and tau > self.profile.t_f + P.t_wait_max:
                self.hold_timeout = True
                ph = "retract"
                self._target = P.p_i_o
        elif ph == "hold":
            if tau - self.t_hold_start >= P.t_hold:
                ph = "retract"
                self._target = P.p_i_o
        elif ph == "retract":
            if dist == 0.0:
                ph = "done"
        self.phase = ph


def _plan_vector(name: str, off: int, size: int, as_tuple: bool) -> property:
    """A vector of the packed planner: read as the reference's list (a write-through BufferList) or tuple
    (None where unset: NaN), assigned into the buffer (None: NaN)."""

    def get(self):
        if as_tuple:
            v = self._pb[off:off + size].tolist()
            return None if v[0] != v[0] else tuple(v)
        return self._lists[name].refresh()

    def set_(self, value):
        self._pb[off:off + size] = math.nan if value is None else value

    return property(get, set_)


class CompiledTaskPlanner(TaskPlanner):
    """:class:`TaskPlanner` whose :meth:`step` is the compiled kernel (pbvic/control/compiled_tick.py, tested
    against the reference bit for bit): its state lives in one float64 array (``layouts.PLAN_VECTORS``,
    ``PLAN_SCALARS``), read and written through properties of the reference's names, so that the reference's
    own ``start``, ``forget`` and estimate code run on it unchanged. The kernels are compiled (or loaded from
    their cache) here, before any loop runs."""

    def __init__(self, params: PlannerParams | None = None, state: np.ndarray | None = None,
                 par: np.ndarray | None = None):
        """``state, par``: float64 views to live in (the fused tick's arena; :func:`plan_state_size` floats and
        ``layouts.PLAN_PAR_SIZE``), new arrays by default."""
        from pbvic.control import compiled_tick

        P = params if params is not None else PlannerParams()
        n_blk = settle_blocks(P)
        self._pb = np.zeros(plan_state_size(P)) if state is None else state
        self._pb[:] = 0.0
        self._lists = {n: BufferList(self._pb[o:o + s]) for n, (o, s) in PLAN_VECTORS.items()}
        self._ring = (BufferList(self._pb[PLAN_RING:PLAN_RING + n_blk]),
                      BufferList(self._pb[PLAN_RING + n_blk:PLAN_RING + 2 * n_blk]))
        super().__init__(P)
        self._pp = np.zeros(PLAN_PAR_SIZE) if par is None else par
        self._pp[:] = (self._alpha, 1.0 if self._two_stage else 0.0, self._step_max, P.dt, P.a_c, P.v_c,
                       P.target_tol, P.settle_pp, P.t_hold, P.t_wait_max, self.profile.t_f, *P.p_i_o, *P.p_f_o,
                       *self._u, *P._q_o_d, self._blk_n, n_blk)
        self._kernel = compiled_tick.planner_step_packed
        compiled_tick.warm_up()

    # the settle ring's blocks: the reference's lists, in the buffer
    _blk_min = property(lambda self: self._ring[0].refresh(), lambda self, v: self._ring[0].__setitem__(slice(None), v))
    _blk_max = property(lambda self: self._ring[1].refresh(), lambda self, v: self._ring[1].__setitem__(slice(None), v))

    @property
    def phase(self) -> str:
        return PHASES[int(self._pb[_PHASE])]

    @phase.setter
    def phase(self, value: str) -> None:
        self._pb[_PHASE] = PHASES.index(value)

    @property
    def filt_q(self):
        return tuple(self._pb[17:21].tolist())

    @filt_q.setter
    def filt_q(self, value) -> None:  # the reference rebinds its tuple: the path's anchor no longer holds
        self._pb[17:21] = value
        self._pb[PLAN_QVER] += 1.0

    @property
    def _anchor_q(self):
        return None  # the kernel keeps the anchor as filt_q's version

    @_anchor_q.setter
    def _anchor_q(self, value) -> None:
        if value is None:
            self._pb[PLAN_ANCHOR_QVER] = -1.0

    @property
    def _goto_prof(self):
        return self._goto_obj

    @_goto_prof.setter
    def _goto_prof(self, prof) -> None:
        g = PLAN_GOTO
        self._goto_obj = prof  # the kernel's copy: what TrapezoidProfile._eval reads
        if prof is None:
            self._pb[g] = 0.0
        else:
            self._pb[g:g + 6] = (1.0, prof.a_c, prof.t_c, prof.t_f, prof.v_peak, prof.L)

    def step(self, t: float, h_e=None) -> str:
        if h_e is None:
            code = self._kernel(self._pp, self._pb, t, 0.0, 0.0, 0.0, False)
        else:
            code = self._kernel(self._pp, self._pb, t, h_e[0], h_e[1], h_e[2], True)
        return PHASES[code]

    def filter_step(self) -> None:
        from pbvic.control.compiled_tick import filter_step_packed

        filter_step_packed(self._pp, self._pb)


_PHASE = PLAN_SCALARS["_phase"][0]
_TUPLE_VECTORS = ("raw_p", "raw_q", "_mid_q", "_target", "_p0", "_q0", "_goto_phi", "_ff_dq")


def _install_plan_properties() -> None:
    for name, (off, size) in PLAN_VECTORS.items():
        if name != "filt_q":
            setattr(CompiledTaskPlanner, name, _plan_vector(name, off, size, name in _TUPLE_VECTORS))
    for name, (off, kind) in PLAN_SCALARS.items():
        if name != "_phase":
            setattr(CompiledTaskPlanner, name, buffer_scalar("_pb", off, kind))


_install_plan_properties()
