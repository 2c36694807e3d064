"""Safety supervisor: between :meth:`Controller.step` and ``arm.write``, every 1 ms tick.

    q_send = supervisor.step(now_ns, joint_state, wrench_sample, q_cmd, controller.status, est_t_ns, verdict)

It gets the controller's status (the force and moment it measured this tick, its phase, contact, fault),
the samples it ran on (their stamps and statuses give the streams' ages), the proposed command, the stamp
of the object estimate in use and the estimator's health verdict, and returns the command to send. It
never raises out of the tick (an internal error is itself a trip).

**States.** ``guard`` → ``active`` → ``tripped`` (latched until :meth:`SafetySupervisor.recover`).

* *Start guard* (``guard``): the measured pose of the first tick with valid joints is held until the
  controller has a reference (its planner has started: phase neither ``init`` nor ``wait``) and its
  command starts from that pose (within one step limit). The controller itself holds until its first
  estimate; the guard makes the hold explicit and keeps it whatever the controller proposes.
* *Trips* (``tripped``): the command freezes on the tick the cause is seen, then holds or retracts:

  ========================  ===========================================  ======================  ===========
  reason                    cause                                        action                  freeze pose
  ========================  ===========================================  ======================  ===========
  ``force``, ``moment``     ‖h_e‖ > force_limit, ‖m_sensor‖ > moment_…   ``force_action``        measured
                            or a non-finite force or moment sample
  ``ft_error``              the F/T sample reports a device fault        ``force_action``        measured
  ``ft_stale``              no valid F/T sample for > ft_max_age         ``stale_action``        last sent
  ``arm_stale``             no valid arm state for > arm_max_age         hold                    last sent
  ``arm_error``             the arm reports a fault                      hold                    last sent
  ``estimate_stale``        the estimate in use older than estimate_…    ``stale_action``        last sent
                            or stamped in the future (is_fresh)
  ``estimator_degraded``    verdict DEGRADED and estimator_action ≠ ride ``estimator_action``    last sent
  ``estimator_failed``      verdict FAILED                               hold, or the action     last sent
  ``joint_limit``           a limit broken with limit_action = hold      hold                    last sent
  ``controller_fault``      the controller latched a fault               hold                    last sent
  ``command_invalid``       a proposal of the wrong shape or non-finite  hold                    last sent
  ``internal_error``        an exception inside the supervisor           hold                    last sent
  ========================  ===========================================  ======================  ===========

  *Which pose freezes, and why.* On a force or moment trip the **measured** pose: in contact the last
  sent set-point lies inside the surface and its difference from the measured pose is what the position
  servo pushes with, so holding it keeps the push; commanding the measured pose releases it. Every other
  trip holds the **last sent** pose: the servo is already settled on it (no step of its set-point, no sag)
  and for a stale arm stream the measured pose is not even known.

  *Retract*: a bounded-speed move of the tip along the contact normal — the direction of the measured
  force ``h_e`` (environment on the robot: it points out of the surface) at the trip — by at most
  ``retract_distance`` (trapezoid: ``retract_speed``, ``retract_acceleration``), the orientation kept:
  each tick one Newton step ``q ← q + J(q)⁻¹ [p*(s) − p(q); θ(R₀ R(q)ᵀ)]`` toward the moving target (so
  the tip stays on the line to well under a micrometre), slowed if a joint would exceed half its velocity
  limit and shortened before a joint limit; then a hold. A retract without a known contact (no force
  above ``retract_min_force``) is a hold.

* *Joint limits* (``active``): the command's step from the last sent command is checked against the
  velocity limit (over the time since that command) and the per-cycle step limit (scaled down together,
  keeping the direction), against the acceleration limit (per joint, from the previous step's velocity),
  and the position against the model's limits less ``joint_margin``; ``limit_action = "clamp"`` sends the
  clamped command and counts it per reason, ``"hold"`` trips (``joint_limit``).

* *Estimator health*: ``estimator_action = "ride"`` lets the controller use an estimate that rides on the
  measurements still trusted (``DEGRADED``: the contact rows and the prediction) and holds on ``FAILED``;
  ``"hold"``/``"retract"`` stop on either.

*Fail closed*: the estimate's age in the tick and every age :meth:`ready_to_activate` checks go through
:func:`pbvic.control.freshness.is_fresh` (a stamp more than 5 ms in the future is not fresh); an F/T sample with a non-finite force or moment does not refresh the F/T
watchdog and trips the force (or moment) limit — a limit that cannot be checked counts as broken.

Watchdogs arm on their stream's first valid sample (before it, :meth:`ready_to_activate` is the gate);
the estimate's from the start of the task (during the guard the arm is held anyway).

The tick does float arithmetic on lists and allocates only the command array it returns when it changes
the proposal (the proposal itself goes through untouched); a retract does one FK, Jacobian and 6×6
solve per tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pbvic.control.freshness import FUTURE_TOLERANCE_S, age_text, is_fresh
from pbvic.control.planner import TrapezoidProfile
from pbvic.kinematics import Kinematics
from pbvic.types import EstimatorVerdict, Status

__all__ = ["SafetyParams", "SafetySupervisor", "SafetyStatus", "Trip", "CLAMP_REASONS", "TRIP_REASONS",
           "FORCE_ACTIONS", "LIMIT_ACTIONS", "STALE_ACTIONS", "ESTIMATOR_ACTIONS"]

FORCE_ACTIONS = ("retract", "hold")
LIMIT_ACTIONS = ("clamp", "hold")
STALE_ACTIONS = ("hold", "retract")
ESTIMATOR_ACTIONS = ("ride", "hold", "retract")
CLAMP_REASONS = ("position", "velocity", "acceleration", "step")
TRIP_REASONS = ("force", "moment", "ft_error", "ft_stale", "arm_stale", "arm_error", "estimate_stale",
                "estimator_degraded", "estimator_failed", "joint_limit", "controller_fault", "command_invalid",
                "internal_error")

_OK = Status.OK
_ERROR = Status.ERROR
_WAITING = ("init", "wait")


def _check_positive(v, name: str, *, nonneg: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {v!r}") from None
    if isinstance(v, bool) or not math.isfinite(x) or x < 0.0 or (x == 0.0 and not nonneg):
        raise ValueError(f"{name}: expected a {'non-negative' if nonneg else 'positive'} finite number, got {v!r}")
    return x


def _check_choice(v, name: str, choices: tuple) -> str:
    if v not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(choices)}, got {v!r}")
    return v


@dataclass(frozen=True)
class SafetyParams:
    """The supervisor's limits and policies; the defaults are the ``[safety]`` section's (the one place
    they are defined). Per-joint limits are a number or one value per joint."""

    force_limit: float = 110.0  #: [N] on ‖h_e‖ (tared, tool weight removed): below the sensor's range
    moment_limit: float = 8.0  #: [N·m] on the moment about the sensor's origin: below its torque range
    force_action: str = "retract"  #: after a force, moment or F/T-fault trip: "retract" or "hold"
    retract_distance: float = 0.02  #: [m] at most, along the contact normal
    retract_speed: float = 0.01  #: [m/s]
    retract_acceleration: float = 0.1  #: [m/s²]
    retract_min_force: float = 5.0  #: [N] below which there is no contact to retract from (a hold)
    joint_margin: float = 0.02  #: [rad] kept inside the model's position limits
    joint_velocity_limit: object = 2.0  #: [rad/s]
    joint_acceleration_limit: object = 50.0  #: [rad/s²]
    command_step_limit: float = 0.004  #: [rad] per cycle, whatever time the cycle took
    limit_action: str = "clamp"  #: a command breaking a joint limit: "clamp" (counted) or "hold" (a trip)
    ft_max_age: float = 0.25  #: [s] without a valid F/T sample before a trip (the controller holds before)
    arm_max_age: float = 0.05  #: [s] without a valid arm state before a trip
    estimate_max_age: float = 2.0  #: [s] age of the estimate in use before a trip (the controller holds at its own)
    stale_action: str = "hold"  #: after a stale F/T or estimate: "hold" or "retract"
    estimator_action: str = "ride"  #: "ride" (DEGRADED goes on, FAILED holds), "hold" or "retract"
    gain_ramp: float = 1.0  #: [s] over which a run-time gain change is ramped
    dt: float = 0.001  #: [s] the control period

    def __post_init__(self):
        for name in ("force_limit", "moment_limit", "retract_distance", "retract_speed", "retract_acceleration",
                     "command_step_limit", "ft_max_age", "arm_max_age", "estimate_max_age", "dt"):
            object.__setattr__(self, name, _check_positive(getattr(self, name), name))
        for name in ("retract_min_force", "joint_margin", "gain_ramp"):
            object.__setattr__(self, name, _check_positive(getattr(self, name), name, nonneg=True))
        for name in ("joint_velocity_limit", "joint_acceleration_limit"):
            v = getattr(self, name)
            try:
                a = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"{name}: expected a positive number or one per joint, got {v!r}") from None
            if a.ndim > 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"{name}: expected a positive number or one per joint, got {v!r}")
        _check_choice(self.force_action, "force_action", FORCE_ACTIONS)
        _check_choice(self.limit_action, "limit_action", LIMIT_ACTIONS)
        _check_choice(self.stale_action, "stale_action", STALE_ACTIONS)
        _check_choice(self.estimator_action, "estimator_action", ESTIMATOR_ACTIONS)


@dataclass(frozen=True)
class Trip:
    """What stopped the arm: ``reason`` (one of :data:`TRIP_REASONS`), the quantity's ``value`` and its
    ``limit`` (N, N·m, s or rad; NaN where there is none), the time ``t`` [s], the ``action`` taken
    (``hold``/``retract``), the ``pose`` frozen (``measured``/``last_sent``) and one line for a human."""

    reason: str
    value: float
    limit: float
    t: float
    action: str
    pose: str
    detail: str

    def as_dict(self) -> dict:
        return {"reason": self.reason, "value": self.value, "limit": self.limit, "t_s": self.t,
                "action": self.action, "pose": self.pose, "detail": self.detail}


def _peak(i: int, doc: str) -> property:
    """A float of the status's ``_peaks`` array (the compiled common tick updates it in place)."""

    def get(self) -> float:
        return float(self._peaks[i])

    def set_(self, v: float) -> None:
        self._peaks[i] = v

    return property(get, set_, doc=doc)


class SafetyStatus:
    """The supervisor's record (the summary prints :meth:`snapshot`)."""

    __slots__ = ("state", "trip", "trips", "last_trip", "clamps", "ticks", "guard_ticks", "tripped_ticks",
                 "_peaks", "retracted", "retract_done", "verdict", "degraded_ticks", "failed_ticks", "recoveries")

    def __init__(self):
        self.state = "guard"
        self.trip: Trip | None = None  # the latched trip (None: not tripped)
        self.last_trip: Trip | None = None  # the latest trip, also after a recovery
        self.trips = 0
        self.recoveries = 0
        self.clamps = {r: 0 for r in CLAMP_REASONS}
        self.ticks = 0
        self.guard_ticks = 0
        self.tripped_ticks = 0
        # the largest ‖h_e‖ and sensor moment measured [N, N·m] (a view of the compiled tick's state where the
        # supervisor has one: both paths update them)
        self._peaks = np.zeros(2)
        self.retracted = 0.0  # distance moved by the retract so far [m]
        self.retract_done = False
        self.verdict = EstimatorVerdict.OK
        self.degraded_ticks = 0  # ticks ridden on a DEGRADED estimate
        self.failed_ticks = 0

    @property
    def tripped(self) -> bool:
        return self.trip is not None

    peak_force = _peak(0, "The largest ‖h_e‖ measured [N].")
    peak_moment = _peak(1, "The largest sensor moment measured [N·m].")

    def snapshot(self) -> dict:
        t = self.last_trip
        return {"state": self.state, "tripped": self.trip is not None, "trips": self.trips,
                "recoveries": self.recoveries, "trip": t.as_dict() if t is not None else None,
                "clamps": dict(self.clamps), "ticks": self.ticks, "guard_ticks": self.guard_ticks,
                "tripped_ticks": self.tripped_ticks, "peak_force_N": self.peak_force,
                "peak_moment_Nm": self.peak_moment, "retracted_m": self.retracted,
                "retract_done": self.retract_done, "estimator_verdict": EstimatorVerdict(self.verdict).name,
                "estimator_degraded_ticks": self.degraded_ticks, "estimator_failed_ticks": self.failed_ticks}


def _frozen(q: list) -> np.ndarray:
    """A read-only command array (one held pose is sent on many ticks)."""
    a = np.array(q)
    a.setflags(write=False)
    return a


def _per_joint(v, n: int, name: str) -> list:
    a = np.broadcast_to(np.asarray(v, dtype=float), (n,)) if np.ndim(v) == 0 else np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected one value or {n} (one per joint), got {len(a)}")
    return a.tolist()


class SafetySupervisor:
    """See the module docstring. ``kinematics`` gives the joint limits and the retract's Jacobian; ``compiled``
    (None: where numba serves, unless ``PBVIC_COMPILED=0``) runs the common tick as a compiled kernel
    (pbvic/control/compiled_safety.py; every other tick, and every tick without it, is the Python reference)."""

    def __init__(self, params: SafetyParams | None = None, kinematics: Kinematics | None = None,
                 compiled: bool | None = None):
        self.params = P = params if params is not None else SafetyParams()
        self.kin = kinematics if kinematics is not None else Kinematics()
        n = self.n = self.kin.nq
        lo = (self.kin.q_min + P.joint_margin).tolist()
        hi = (self.kin.q_max - P.joint_margin).tolist()
        if any(a >= b for a, b in zip(lo, hi)):
            raise ValueError("joint_margin: leaves no room inside the model's joint limits")
        self._lo, self._hi = lo, hi
        self._vmax = _per_joint(P.joint_velocity_limit, n, "joint_velocity_limit")
        self._amax = _per_joint(P.joint_acceleration_limit, n, "joint_acceleration_limit")
        self._step_max = P.command_step_limit
        self._flim, self._mlim = P.force_limit, P.moment_limit
        self._flim2, self._mlim2 = P.force_limit ** 2, P.moment_limit ** 2
        self.status = SafetyStatus()
        self._kernel = None
        self._in_kernel = False  # whether the kernel's arrays (not the lists) hold the state now
        self._ctl_seen = None  # the controller status whose wrench buffer _wbuf is
        self._wbuf = None
        from pbvic.control.compiled import wanted

        if wanted(compiled) and n == 6:
            from pbvic.control import compiled_safety as cs

            cs.warm_up()
            self._S = S = np.zeros(cs.S_SIZE)
            self._I = np.zeros(cs.I_SIZE, dtype=np.int64)
            for off, v in ((cs.LO, lo), (cs.HI, hi), (cs.VMAX, self._vmax), (cs.AMAX, self._amax)):
                S[off:off + n] = v
            S[[cs.STEP_MAX, cs.FLIM2, cs.MLIM2, cs.ARM_MAX_AGE, cs.FT_MAX_AGE, cs.EST_MAX_AGE, cs.DT,
               cs.FUTURE_TOL]] = (self._step_max, self._flim2, self._mlim2, P.arm_max_age, P.ft_max_age,
                                  P.estimate_max_age, P.dt, FUTURE_TOLERANCE_S)
            self.status._peaks = S[cs.PEAK_F:cs.PEAK_M + 1]
            self._kernel = cs.safety_step_packed
        self._reset_motion_state()

    @property
    def compiled(self) -> bool:
        """Whether the common tick runs compiled (pbvic/control/compiled_safety.py)."""
        return self._kernel is not None

    # --- the compiled common tick's state: the kernel's arrays or the lists, moved when the path changes ----
    def _push(self) -> None:
        """The lists' state into the kernel's arrays (before a compiled tick after reference ones)."""
        from pbvic.control import compiled_safety as cs

        S, I = self._S, self._I
        S[cs.T_SENT] = math.nan if self._t_sent is None else self._t_sent
        S[cs.F2], S[cs.M2] = self._last_f2, self._last_m2
        I[cs.HAS_SENT] = self._sent is not None
        if self._sent is not None:
            S[cs.SENT:cs.SENT + 6] = self._sent
        S[cs.V_PREV:cs.V_PREV + 6] = self._v_prev
        for off, stamp in ((cs.ARM_OK_NS, self._arm_ok_ns), (cs.FT_OK_NS, self._ft_ok_ns)):
            I[off] = 0 if stamp is None else stamp
            I[off + 1] = stamp is not None
        self._in_kernel = True

    def _pull(self) -> None:
        """The kernel's arrays back into the lists (before a reference tick or any other use of the state)."""
        from pbvic.control import compiled_safety as cs

        S, I = self._S, self._I
        t_sent = float(S[cs.T_SENT])
        self._t_sent = None if t_sent != t_sent else t_sent
        self._last_f2, self._last_m2 = float(S[cs.F2]), float(S[cs.M2])
        self._sent = S[cs.SENT:cs.SENT + 6].tolist() if I[cs.HAS_SENT] else None
        self._v_prev = S[cs.V_PREV:cs.V_PREV + 6].tolist()
        self._arm_ok_ns = int(I[cs.ARM_OK_NS]) if I[cs.ARM_OK_SET] else None
        self._ft_ok_ns = int(I[cs.FT_OK_NS]) if I[cs.FT_OK_SET] else None
        self._in_kernel = False

    def _reset_motion_state(self) -> None:
        n = self.n
        self._in_kernel = False  # the lists below are the state
        self._guard_q: list | None = None  # the pose the guard holds
        self._sent: list | None = None  # the last command sent
        self._sent_arr: np.ndarray | None = None
        self._t_sent = None
        self._v_prev = [0.0] * n  # velocity of the last sent step [rad/s]
        self._arm_ok_ns = None  # stamp of the newest valid sample per stream (None: none yet)
        self._ft_ok_ns = None
        self._ft_nonfinite = False  # the newest OK-status F/T sample had a non-finite value
        self._hold_q: list | None = None  # tripped: the frozen pose
        self._hold_arr: np.ndarray | None = None
        self._retract = None  # (t0, profile, p0, R0, normal, last command) while retracting
        self._last_f2 = 0.0  # ‖h_e‖² and ‖m_sensor‖² of the last measured tick
        self._last_m2 = 0.0

    # --- the tick ---------------------------------------------------------------------------------------------
    def step(self, now_ns: int, joint_state, wrench_sample, q_cmd, ctl, est_t_ns: int | None = None,
             verdict: int = EstimatorVerdict.OK):
        """The command to send this tick (an array, or ``None`` while nothing may be sent yet).

        ``now_ns``: the tick's time on the samples' clock; ``joint_state``/``wrench_sample``: the samples
        the controller ran on (their ``t_ns`` and ``status``); ``q_cmd``: the controller's proposal;
        ``ctl``: its :class:`~pbvic.control.controller.ControllerStatus`; ``est_t_ns``: stamp of the
        estimate in use (None: none yet); ``verdict``: the estimator's
        :class:`~pbvic.types.EstimatorVerdict`."""
        st = self.status
        st.ticks += 1
        kernel = self._kernel
        if (kernel is not None and st.trip is None and not verdict and st.state == "active"
                and type(q_cmd) is np.ndarray and joint_state.status is _OK and wrench_sample.status is _OK
                and not ctl.fault and type(now_ns) is int and type(joint_state.t_ns) is int
                and type(wrench_sample.t_ns) is int and (est_t_ns is None or type(est_t_ns) is int)):
            # (integer stamps only: the kernel would truncate a float one where the reference computes with it)
            # the common tick compiled (the reference's operations in its order): it passes the proposal or
            # leaves everything to the reference below
            if ctl is not self._ctl_seen:
                self._ctl_seen, self._wbuf = ctl, getattr(ctl, "wrench_buffer", None)
            wbuf = self._wbuf
            if wbuf is not None:
                try:
                    if not self._in_kernel:
                        self._push()
                    r = kernel(self._S, self._I, joint_state.q, wrench_sample.force, wrench_sample.torque, wbuf,
                               q_cmd, now_ns, joint_state.t_ns, wrench_sample.t_ns,
                               0 if est_t_ns is None else est_t_ns, ctl.measured | (est_t_ns is not None) << 1)
                except (TypeError, ValueError, OverflowError):  # a type the kernel was not compiled for, a stamp
                    r = 1  # beyond int64: the reference judges it (nothing was written)
                if r == 0:
                    st.verdict = verdict
                    self._ft_nonfinite = False
                    self._sent_arr = q_cmd
                    return q_cmd
        if self._in_kernel:
            self._pull()
        try:
            return self._step(now_ns, joint_state, wrench_sample, q_cmd, ctl, est_t_ns, verdict)
        except Exception as exc:  # noqa: BLE001 - never out of the tick: an error of our own stops the arm
            if st.trip is None:
                return self._trip(now_ns * 1e-9 if isinstance(now_ns, (int, float)) else math.nan, "internal_error",
                                  math.nan, math.nan, "hold", None, None, f"{type(exc).__name__}: {exc}")
            r = self._retract
            if r is not None:  # the retract failed: hold where it got to, not back at its start
                self._retract = None
                self._hold_q = r[5].tolist()
                self._hold_arr = _frozen(self._hold_q)
            return self._hold_arr

    def _step(self, now_ns, js, ws, q_cmd, ctl, est_t_ns, verdict):
        st = self.status
        P = self.params
        t = now_ns * 1e-9
        n = self.n
        # --- measured joints -------------------------------------------------------------------------------
        qm = None
        js_status = js.status
        if js_status is _OK:
            ql = js.q.tolist()
            if len(ql) == n and math.isfinite(sum(ql)):
                qm = ql
                self._arm_ok_ns = js.t_ns
                if self._guard_q is None:
                    self._guard_q = ql
        ft_bad = ""  # a sample that says OK but carries a non-finite force or moment: it fails closed
        if ws.status is _OK:
            fl, tl = ws.force.tolist(), ws.torque.tolist()
            if math.isfinite(fl[0] + fl[1] + fl[2]):
                if math.isfinite(tl[0] + tl[1] + tl[2]):
                    self._ft_ok_ns = ws.t_ns  # fresh only by a sample the controller accepts
                else:
                    ft_bad = "moment"
            else:
                ft_bad = "force"
            self._ft_nonfinite = ft_bad != ""
        # --- force and moment (what the controller measured this tick) ----------------------------------
        if ctl.measured:
            h = ctl.h_e_raw
            m = ctl.m_sensor
            f2 = h[0] * h[0] + h[1] * h[1] + h[2] * h[2]
            m2 = m[0] * m[0] + m[1] * m[1] + m[2] * m[2]
            if f2 > st.peak_force * st.peak_force:
                st.peak_force = math.sqrt(f2)
            if m2 > st.peak_moment * st.peak_moment:
                st.peak_moment = math.sqrt(m2)
            self._last_f2, self._last_m2 = f2, m2
            if st.trip is None:
                if not f2 <= self._flim2:  # NaN too
                    f = math.sqrt(f2)
                    ok = math.isfinite(f)
                    return self._trip(t, "force", f, self._flim, P.force_action, qm,
                                      (h[0] / f, h[1] / f, h[2] / f) if ok else self._contact_dir(ctl),
                                      f"‖h_e‖ = {f:.1f} N > force_limit {self._flim:g} N")
                if not m2 <= self._mlim2:
                    mm = math.sqrt(m2)
                    return self._trip(t, "moment", mm, self._mlim, P.force_action, qm,
                                      self._force_dir(h) if math.isfinite(f2) else self._contact_dir(ctl),
                                      f"sensor moment {mm:.2f} N·m > moment_limit {self._mlim:g} N·m")
        if ft_bad and st.trip is None:  # the controller refused the sample (it holds); the limit cannot be judged
            reason, limit = ("force", self._flim) if ft_bad == "force" else ("moment", self._mlim)
            return self._trip(t, reason, math.nan, limit, P.force_action, qm, self._contact_dir(ctl),
                              f"the F/T sample's {ft_bad} is not finite (the {reason} limit cannot be checked)")
        if st.trip is not None:
            return self._tripped_command(t)
        # --- device faults and watchdogs -------------------------------------------------------------------
        if ws.status is _ERROR:
            return self._trip(t, "ft_error", math.nan, math.nan, P.force_action, qm, self._contact_dir(ctl),
                              "the F/T sensor reports a fault (its values are not trusted)")
        if js_status is _ERROR:
            return self._trip(t, "arm_error", math.nan, math.nan, "hold", None, None, "the arm reports a fault")
        if self._arm_ok_ns is not None:
            age = (now_ns - self._arm_ok_ns) * 1e-9
            if age > P.arm_max_age:
                return self._trip(t, "arm_stale", age, P.arm_max_age, "hold", None, None,
                                  f"no valid arm state for {age:.3f} s > arm_max_age {P.arm_max_age:g} s")
        if self._ft_ok_ns is not None:
            age = (now_ns - self._ft_ok_ns) * 1e-9
            if age > P.ft_max_age:
                return self._trip(t, "ft_stale", age, P.ft_max_age, P.stale_action, None, self._contact_dir(ctl),
                                  f"no valid F/T sample for {age:.3f} s > ft_max_age {P.ft_max_age:g} s")
        if ctl.fault:
            return self._trip(t, "controller_fault", math.nan, math.nan, "hold", None, None,
                              f"controller fault: {ctl.fault}")
        # --- start guard ------------------------------------------------------------------------------------
        if st.state == "guard":
            if not self._guard_release(ctl, q_cmd):
                st.guard_ticks += 1
                return self._send_guard(t)
            st.state = "active"
        # --- the estimate ----------------------------------------------------------------------------------
        if est_t_ns is not None:
            age = (now_ns - est_t_ns) * 1e-9
            if not is_fresh(age, P.estimate_max_age):
                return self._trip(t, "estimate_stale", age, P.estimate_max_age, P.stale_action, None,
                                  self._contact_dir(ctl),
                                  f"object estimate {age_text(age)}: not within estimate_max_age "
                                  f"{P.estimate_max_age:g} s")
        st.verdict = verdict
        if verdict:
            ride = P.estimator_action == "ride"
            if verdict >= EstimatorVerdict.FAILED:
                st.failed_ticks += 1
                return self._trip(t, "estimator_failed", math.nan, math.nan, "hold" if ride else P.estimator_action,
                                  None, self._contact_dir(ctl), "the estimator's health verdict is FAILED")
            if not ride:
                return self._trip(t, "estimator_degraded", math.nan, math.nan, P.estimator_action, None,
                                  self._contact_dir(ctl), "the estimator's health verdict is DEGRADED")
            st.degraded_ticks += 1
        # --- the command ------------------------------------------------------------------------------------
        if q_cmd is None:  # the controller had nothing this tick (it holds): the last command again
            return self._sent_arr
        return self._limit(t, q_cmd)

    # --- guard ----------------------------------------------------------------------------------------------
    def _guard_release(self, ctl, q_cmd) -> bool:
        if q_cmd is None or not ctl.initialised or ctl.phase in _WAITING or self._guard_q is None:
            return False
        ref = self._sent if self._sent is not None else self._guard_q
        try:
            ql = q_cmd.tolist()
            return len(ql) == self.n and max(abs(a - b) for a, b in zip(ql, ref)) <= self._step_max
        except (AttributeError, TypeError):
            return False

    def _send_guard(self, t):
        q = self._sent if self._sent is not None else self._guard_q
        if q is None:
            return None
        if self._sent is None:
            self._remember(t, q, _frozen(q))
        else:
            self._t_sent = t
            self._v_prev = [0.0] * self.n
        return self._sent_arr

    # --- joint limits ----------------------------------------------------------------------------------------
    def _limit(self, t, q_cmd):
        st = self.status
        P = self.params
        try:
            qc = q_cmd.tolist()
        except AttributeError:
            qc = list(np.asarray(q_cmd, dtype=float).ravel())
        if len(qc) != self.n or not math.isfinite(sum(qc)):
            return self._trip(t, "command_invalid", math.nan, math.nan, "hold", None, None,
                              f"the controller proposed a command that is not {self.n} finite values")
        prev = self._sent
        if prev is None:  # nothing sent yet (no guard pose): the proposal's position is all there is to check
            prev = qc
        dtc = t - self._t_sent if self._t_sent is not None else P.dt
        if not dtc > 0.0:
            dtc = P.dt
        step_max = self._step_max
        vmax, amax, lo, hi = self._vmax, self._amax, self._lo, self._hi
        vp = self._v_prev
        # the common case in one pass: every limit holds, the proposal goes through untouched (zip over the
        # per-joint lists: no indexing; prev, like qc, has n values)
        inv = 1.0 / dtc
        v_new = []
        keep = v_new.append
        for x, p, vm, am, v0, lo_i, hi_i in zip(qc, prev, vmax, amax, vp, lo, hi):
            dx = x - p
            vi = dx * inv
            if (vi > vm or -vi > vm or abs(vi - v0) > am * dtc or x < lo_i or x > hi_i
                    or abs(dx) > step_max):
                break
            keep(vi)
        else:
            self._v_prev = v_new
            self._sent, self._sent_arr, self._t_sent = qc, q_cmd, t
            return q_cmd
        d = [a - b for a, b in zip(qc, prev)]
        broke = None  # (reason, joint, value, limit) of the first limit broken
        # velocity and per-cycle step: one common scale, so the joint-space direction is kept
        r = 0.0
        for i in range(self.n):
            ad = abs(d[i])
            bv = vmax[i] * dtc
            if ad > bv and ad / bv > r:
                r = ad / bv
                broke = ("velocity", i, ad / dtc, vmax[i])
            if ad > step_max and ad / step_max > r:
                r = ad / step_max
                broke = ("step", i, ad, step_max)
        if r > 1.0:
            st.clamps[broke[0]] += 1
            k = 1.0 / r
            d = [k * a for a in d]
        # acceleration: each joint's step within a·dt² of the previous step's velocity
        acc_hit = None
        for i in range(self.n):
            c = vp[i] * dtc
            w = amax[i] * dtc * dtc
            if d[i] > c + w:
                acc_hit = acc_hit or ("acceleration", i, (d[i] / dtc - vp[i]) / dtc, amax[i])
                d[i] = c + w
            elif d[i] < c - w:
                acc_hit = acc_hit or ("acceleration", i, (d[i] / dtc - vp[i]) / dtc, amax[i])
                d[i] = c - w
        if acc_hit is not None:
            st.clamps["acceleration"] += 1
            broke = broke or acc_hit
        q = [a + b for a, b in zip(prev, d)]
        pos_hit = None
        for i in range(self.n):
            if q[i] < lo[i]:
                pos_hit = pos_hit or ("position", i, qc[i], lo[i])
                q[i] = lo[i]
            elif q[i] > hi[i]:
                pos_hit = pos_hit or ("position", i, qc[i], hi[i])
                q[i] = hi[i]
        if pos_hit is not None:
            st.clamps["position"] += 1
            broke = broke or pos_hit
        if broke is None:  # the proposal goes through untouched
            return self._remember(t, qc, q_cmd, dtc)
        if P.limit_action == "hold":
            reason, i, value, limit = broke
            return self._trip(t, "joint_limit", value, limit, "hold", None, None,
                              f"{reason} limit of joint {i + 1}: {value:.4g} beyond {limit:.4g}")
        return self._remember(t, q, np.array(q), dtc)

    def _remember(self, t, q: list, arr: np.ndarray, dtc: float | None = None):
        prev = self._sent
        if prev is not None and dtc is not None:
            inv = 1.0 / dtc
            self._v_prev = [(a - b) * inv for a, b in zip(q, prev)]
        self._sent, self._sent_arr, self._t_sent = q, arr, t
        return arr

    # --- trips ------------------------------------------------------------------------------------------------
    def _force_dir(self, h):
        f = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
        return (h[0] / f, h[1] / f, h[2] / f) if f >= self.params.retract_min_force else None

    def _contact_dir(self, ctl):
        """The outward contact normal from the last measured force, when in contact."""
        return self._force_dir(ctl.h_e) if ctl.in_contact else None

    def _trip(self, t, reason, value, limit, action, q_measured, direction, detail):
        st = self.status
        if q_measured is not None:
            q0, pose = q_measured, "measured"
        elif self._sent is not None:
            q0, pose = self._sent, "last_sent"
        else:
            q0, pose = self._guard_q, "measured"
        self._retract = None
        if action == "retract":
            why = self._plan_retract(t, q0, direction)
            if why:
                action = "hold"
                detail = f"{detail}; hold instead of retract: {why}"
        st.trip = st.last_trip = Trip(reason, float(value), float(limit), float(t), action, pose, detail)
        st.trips += 1
        st.state = "tripped"
        st.retracted = 0.0
        st.retract_done = False
        self._hold_q = q0
        self._hold_arr = None if q0 is None else _frozen(q0)
        return self._tripped_command(t)

    def _plan_retract(self, t, q0, direction) -> str:
        """Set up the retract from ``q0`` along ``direction``; the reason it cannot be done, or ''."""
        if direction is None:
            return "no contact force to take the normal from"
        if q0 is None:
            return "no pose to start from"
        P = self.params
        J = self.kin.jacobian(np.array(q0))
        v = np.array([direction[0], direction[1], direction[2], 0.0, 0.0, 0.0])
        # damped least squares: finite near a singularity, exact (J⁻¹ v) away from it
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), v)  # joint motion per metre of tip motion
        if not np.all(np.isfinite(dq)) or float(np.abs(dq).max()) == 0.0:
            return "the Jacobian gives no joint motion for it"
        dql = dq.tolist()
        # at most half of each joint's velocity limit at the retract speed
        speed = min(P.retract_speed, min(0.5 * vm / abs(a) for vm, a in zip(self._vmax, dql) if a != 0.0))
        # no further than a joint limit allows (to first order; each step is clipped to the limits too)
        dist = P.retract_distance
        for a, q, lo, hi in zip(dql, q0, self._lo, self._hi):
            if a > 0.0:
                dist = min(dist, (hi - q) / a)
            elif a < 0.0:
                dist = min(dist, (lo - q) / a)
        if dist <= 0.0:
            return "a joint is at its limit"
        p0, R0 = self.kin.tip_pose(np.array(q0))
        self._retract = (t, TrapezoidProfile(dist, speed, P.retract_acceleration), p0, R0, np.asarray(direction),
                         np.array(q0))
        return ""

    def _retract_step(self, t):
        """The retract's command at ``t`` (one Newton step from the last one); ends it when done."""
        st = self.status
        t0, prof, p0, R0, n, q = self._retract
        s, _ = prof._eval(t - t0)
        kin = self.kin
        kin.update(q)
        R = kin.R_tip
        E = R0 @ R.T  # the rotation still to go, small: its vector from the skew part
        v = np.empty(6)
        v[:3] = p0 + s * n - kin.p_tip
        v[3:] = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        q_new = q + np.linalg.solve(kin.J_tip, v)
        clipped = np.clip(q_new, self._lo, self._hi)
        hit_limit = not np.array_equal(clipped, q_new)
        if not np.all(np.isfinite(clipped)):  # a singular Jacobian: stay where the retract is
            clipped, hit_limit = q, True
        st.retracted = s
        self._retract = (t0, prof, p0, R0, n, clipped)
        if hit_limit or t - t0 >= prof.t_f:
            st.retract_done = True
            self._retract = None
            self._hold_q = clipped.tolist()
            self._hold_arr = _frozen(self._hold_q)
            return self._hold_arr
        return clipped.copy()

    def _tripped_command(self, t):
        self.status.tripped_ticks += 1
        if self._retract is None:
            return self._hold_arr
        return self._retract_step(t)

    # --- outside the tick -----------------------------------------------------------------------------------
    @property
    def held_command(self):
        """What a tripped supervisor sends (its frozen or retracted pose; None when not tripped)."""
        return None if self.status.trip is None else (self._hold_arr.copy() if self._hold_arr is not None else None)

    def recover(self, now_ns: int | None = None) -> tuple[bool, str]:
        """Leave a trip: refused, with the reason, while the retract still moves, the force or moment is
        still above its limit or (given the time ``now_ns``) the arm or F/T stream is still stale. On success
        the supervisor guards the held pose again (until the controller — restarted from that pose,
        :meth:`Controller.restart_at` — proposes a command that starts there)."""
        st = self.status
        if st.trip is None:
            return True, "not tripped"
        if self._in_kernel:  # (a trip runs the reference: not while tripped, but the state's owner is checked)
            self._pull()
        if self._retract is not None:
            return False, "the retract is still moving"
        if now_ns is not None:
            P = self.params
            for name, t_ok, limit in (("arm", self._arm_ok_ns, P.arm_max_age), ("F/T", self._ft_ok_ns, P.ft_max_age)):
                if t_ok is not None and (now_ns - t_ok) * 1e-9 > limit:
                    return False, f"the {name} stream is still stale ({(now_ns - t_ok) * 1e-9:.3f} s > {limit:g} s)"
        if self._ft_nonfinite:
            return False, "the F/T sensor still sends a non-finite force or moment"
        f2, m2 = self._last_f2, self._last_m2
        if not f2 <= self._flim2:
            return False, f"the force is still {math.sqrt(f2):.1f} N > force_limit {self._flim:g} N"
        if not m2 <= self._mlim2:
            return False, f"the sensor moment is still {math.sqrt(m2):.2f} N·m > moment_limit {self._mlim:g} N·m"
        q = self._hold_q
        st.trip = None
        st.state = "guard"
        st.recoveries += 1
        if q is not None:
            self._guard_q = q
            self._sent, self._sent_arr = q, _frozen(q)
            self._v_prev = [0.0] * self.n
        return True, ""

    def ready_to_activate(self, now_ns: int, joint_state, wrench_sample, est_t_ns: int | None = None,
                          verdict: int = EstimatorVerdict.OK) -> tuple[bool, str]:
        """Whether the arm may be activated now: ``(True, "")`` or ``(False, reason)``. Refused while
        tripped, when the arm or F/T stream has no valid sample or its newest is older than its limit, when
        the estimate (if there is one: without, the start guard holds until it comes) is too old, or when
        the estimator's verdict is FAILED."""
        P = self.params
        if self.status.trip is not None:
            return False, f"tripped ({self.status.trip.detail}): recover first"
        for name, s, limit in (("arm", joint_state, P.arm_max_age), ("F/T", wrench_sample, P.ft_max_age)):
            if s is None or s.status is not _OK:
                st = "none" if s is None else Status(s.status).name
                return False, f"the {name} stream has no valid sample (status {st})"
            age = (now_ns - s.t_ns) * 1e-9
            if not is_fresh(age, limit):
                return False, f"the {name} stream is stale: its newest sample is {age_text(age)} (limit {limit:g} s)"
        f, m = wrench_sample.force, wrench_sample.torque
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(m))):
            return False, "the F/T stream has no valid sample (a non-finite force or moment)"
        if est_t_ns is not None:
            age = (now_ns - est_t_ns) * 1e-9
            if not is_fresh(age, P.estimate_max_age):
                return False, (f"the object estimate is stale: {age_text(age)} "
                               f"(limit {P.estimate_max_age:g} s)")
        if verdict >= EstimatorVerdict.FAILED:
            return False, "the estimator's health verdict is FAILED"
        return True, ""
