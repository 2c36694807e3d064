"""The whole 1 ms control tick (DESIGN.md data flow, MATH.md §3.1, §6, §7, §8) as one object.

    q_cmd = controller.step(t, joint_state, wrench_sample, object_pose_estimate)

One tick: validate the inputs → FK at the measured joints (sensor and tip pose) → wrench pipeline
(``h_e, m_e`` at the tip, base axes) → contact detector → planner (object-frame task through the filtered
estimate) → impedance (compliant frame ``p_r, Q_r``) → CLIK (FK + Jacobian at ``q_c``) → ``q_cmd = q_c``.

Safety hold: if the joint state or the wrench sample is not ``Status.OK`` or carries a non-finite value, or
the object estimate is non-finite, nothing is integrated on that data (planner, impedance and CLIK keep
their state) and the last command is returned again; a counter per reason records it (``status.holds``).
Before the first object estimate the controller holds the pose measured on its first valid tick.

Fault: if the integration itself goes wrong — a non-finite value in the impedance or CLIK state (gains the
1 ms step cannot integrate, a numerical blow-up) or an exception inside the tick — the controller latches a
fault (``status.fault`` says where), keeps returning the last safe command (reason ``state_nonfinite``)
and integrates nothing until :meth:`Controller.clear_fault` — it still measures (the tip pose, the wrench,
the contact), so the safety supervisor keeps watching the force. It never raises out of the tick.

Run-time gain changes (:meth:`Controller.set_impedance`) are ramped (bumpless); after a safety stop
:meth:`Controller.restart_at` starts the task over from the held pose.

Task state (``task_state``, :data:`TASK_STATES`): the planner starts only while the task is ``running``
(:meth:`Controller.start_task`; a plain controller starts so, a service's waits ``idle``); the planner's end
makes it ``done``; :meth:`Controller.abort_task` (a safety trip, through the control session) makes it
``aborted`` and forgets the estimate and the plan, so nothing — no recovery, no activation — moves the arm
toward the object again until the next ``start_task``, which plans on the estimate of then.

Estimate age: an estimate is used while :func:`pbvic.control.freshness.is_fresh` (not older than
``estimate_max_age``, not stamped more than 5 ms in the future), else the controller holds
(``estimate_stale``).

Operator hold: while ``hold_request`` names a reason (the service's ``deactivated``), every tick measures
as usual (wrench, contact, the estimator's control stream, a tare) and holds the last command, integrating
nothing, so the task pauses where it is and resumes without a jump when the request is cleared.

Time: ``t`` [s] stamps the status and times the contact detector; all integrators (impedance, CLIK, planner
clock) advance by the fixed ``dt`` per integrated tick, so a hold pauses the task instead of making the
desired pose jump when the data come back.

The tick is written for low overhead: preallocated buffers, inline float math for 3-vectors and
quaternions, no per-tick object construction beyond the few lists numpy's ``tolist`` returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbvic.control.clik import ClikParams, CompiledClik, make_clik
from pbvic.control.freshness import is_fresh
from pbvic.spatial import rot_to_quat_floats
from pbvic.control.layouts import TICK_IMPEDANCE_NONFINITE, TICK_JOINT_INVALID, TICK_WRENCH_INVALID
from pbvic.control.layouts import TICK_WRENCH_NONFINITE
from pbvic.control.impedance import (GainRamp, ImpedanceParams, ImpedanceState, PackedImpedanceState,
                                     impedance_step_unchecked)
from pbvic.control.planner import PHASES as _PHASES
from pbvic.control.planner import CompiledTaskPlanner, PlannerParams, TaskPlanner
from pbvic.control.wrench import (CompiledContactDetector, CompiledWrenchPipeline, ContactDetector, WrenchParams,
                                  WrenchPipeline)
from pbvic.kinematics import Kinematics
from pbvic.types import JointState, Status, WrenchSample

__all__ = ["ControllerConfig", "ControllerStatus", "Controller", "HOLD_REASONS", "TASK_STATES"]

#: the task's own state (``Controller.task_state``): ``idle`` (no task started: the arm holds), ``running``
#: (started by :meth:`Controller.start_task`: the planner runs from the first estimate on), ``done`` (the
#: planner finished), ``aborted`` (a safety trip ended it: the arm holds until the next ``start_task``)
TASK_STATES = ("idle", "running", "done", "aborted")

HOLD_REASONS = (
    "time_invalid",  # t is not a finite number
    "joint_status",  # JointState.status is not OK (stale, lost, error)
    "joint_invalid",  # wrong shape or non-finite joint values
    "wrench_status",  # WrenchSample missing or not OK
    "wrench_invalid",  # non-finite wrench (also counted by the pipeline)
    "estimate_invalid",  # object estimate with wrong shape or non-finite values
    "state_nonfinite",  # latched fault: the controller's own state went non-finite (status.fault says where)
    "estimate_stale",  # the newest object estimate (its exposure stamp t_ns) is not fresh: older than
    # estimate_max_age or stamped in the future (pbvic.control.freshness.is_fresh)
    "deactivated",  # hold_request: the service's lifecycle holds the arm (inactive)
)

_OK = Status.OK
#: the fused tick's results from the planner's last phase (``done``) up: bits 4– of the int are the phase's code
_DONE_R = _PHASES.index("done") << 4
assert _DONE_R == (len(_PHASES) - 1) << 4  # the last phase: every result from it up is "done"
_F64 = np.dtype(np.float64)
_IGNORE = object()


@dataclass(frozen=True)
class ControllerConfig:
    dt: float = 0.001
    impedance: ImpedanceParams = field(default_factory=ImpedanceParams)
    planner: PlannerParams = field(default_factory=PlannerParams)
    wrench: WrenchParams = field(default_factory=WrenchParams)
    clik: ClikParams = field(default_factory=ClikParams)
    contact_f_on: float = 10.0
    contact_f_off: float = 5.0
    contact_t_on: float = 0.05
    #: the controller holds while the newest object estimate is older than this [s] (by its ``t_ns``, the
    #: frame's exposure; estimates without a stamp are not aged): the planner never acts on an old pose
    estimate_max_age: float = 0.5
    model_path: str | None = None  # MJCF/URDF; the shipped arm6.xml when None
    #: the tick's compiled kernels (pbvic/control/compiled.py: CLIK, impedance, wrench pipeline): None where
    #: numba serves, False the Python references
    compiled: bool | None = None

    def __post_init__(self):
        dt = float(self.dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt: expected a positive finite period, got {self.dt!r}")
        age = float(self.estimate_max_age)
        if not (age > 0.0):  # NaN too
            raise ValueError(f"estimate_max_age: expected a positive age [s] (inf: never stale), got {self.estimate_max_age!r}")
        for name, sub in (("planner", self.planner), ("wrench", self.wrench), ("clik", self.clik)):
            if abs(sub.dt - dt) > 1e-12:
                raise ValueError(f"{name}.dt: expected the controller period {dt}, got {sub.dt}")
        if not isinstance(self.impedance, ImpedanceParams):
            raise ValueError("impedance: expected an ImpedanceParams")


def _judged(slot: str, doc: str) -> property:
    """A status field whose write re-judges the controller's fast-path flag (``Controller._judge_fast``)."""

    def get(self):
        return getattr(self, slot)

    def set_(self, value) -> None:
        setattr(self, slot, value)
        if self._ctl is not None:
            self._ctl._judge_fast()

    return property(get, set_, doc=doc)


class ControllerStatus:
    """Diagnostic record of the last tick. The vector fields are the controller's own live lists (no copy per
    tick): copy them (or call :meth:`snapshot`) to keep values. ``p_r, q_r, h_e, m_e`` are read from the
    impedance and the wrench pipeline on access (the compiled ones' lists are refreshed from their buffers)."""

    __slots__ = ("t", "ticks", "integrated", "held", "hold_reason", "holds", "phase", "in_contact",
                 "_initialised", "_fault", "measured", "_ctl")
    #: the fields (snapshot's keys, in order): ``initialised`` and ``fault`` are properties, since the
    #: controller's fast path is re-judged when they change
    _FIELDS = ("t", "ticks", "integrated", "held", "hold_reason", "holds", "phase", "in_contact", "initialised",
               "fault", "measured")
    # read from the components on access (not copied every tick)
    _PULLED = ("p_d", "q_d", "p_r", "q_r", "h_e", "m_e", "wrench_rejected", "sigma_min", "lambda2", "rate_limited",
               "pos_limited", "h_e_raw", "m_sensor")

    def __init__(self, ctl=None):
        self._ctl = ctl
        self.t = float("nan")
        self.ticks = 0
        self.integrated = 0
        self.held = False
        self.hold_reason = ""
        self.holds = {r: 0 for r in HOLD_REASONS}
        self.phase = "init"
        self.in_contact = False
        self._initialised = False
        self._fault = ""  # latched: where the state went non-finite (empty: no fault)
        self.measured = False  # this tick measured the tip pose and the wrench (h_e, in_contact are new)

    # both decide whether the fused tick may run: a write re-judges the controller's fast-path flag
    initialised = _judged("_initialised", "A valid tick has happened: the controller has a command.")
    fault = _judged("_fault", "Latched: where the state went non-finite (empty: no fault).")

    @property
    def p_d(self) -> list:
        """The planner's desired pose (base frame): its live list (the compiled planner's, refreshed)."""
        return self._ctl.planner.p_d

    @property
    def q_d(self) -> list:
        return self._ctl.planner.q_d

    @property
    def p_r(self) -> list:
        """The compliant frame's position (impedance output, base frame)."""
        return self._ctl.imp.p_r

    @property
    def q_r(self) -> list:
        return self._ctl.imp.q_r

    @property
    def h_e(self) -> list:
        """The wrench pipeline's ``h_e`` (filtered, deadband, base axes)."""
        return self._ctl.wrench.h_e

    @property
    def m_e(self) -> list:
        return self._ctl.wrench.m_e

    @property
    def wrench_rejected(self) -> int:
        """Non-finite wrench samples rejected (by the pipeline or at the controller's input check)."""
        return self._ctl.wrench.rejected_nonfinite

    @property
    def sigma_min(self) -> float:
        """σ_min of the scaled Jacobian at the last CLIK step; NaN when the cheap bound made it unnecessary."""
        return self._ctl.clik.sigma_min

    @property
    def lambda2(self) -> float:
        return self._ctl.clik.lambda2

    @property
    def rate_limited(self) -> int:
        return self._ctl.clik.rate_limited

    @property
    def pos_limited(self) -> int:
        return self._ctl.clik.pos_limited

    @property
    def h_e_raw(self) -> list:
        """``h_e`` of the last measured tick before the low-pass (the live list): what the force limit
        watches, one cycle earlier than the filtered value."""
        return self._ctl.wrench.h_e_unfiltered

    @property
    def m_sensor(self) -> list:
        """The compensated moment about the sensor's origin, sensor axes (the live list): what the sensor's
        torque range bounds."""
        return self._ctl.wrench.m_s_comp

    @property
    def wrench_buffer(self):
        """The compiled wrench pipeline's packed state (live; ``h_e_raw`` and ``m_sensor`` are in it), or None
        for the reference pipeline: what the compiled safety tick reads instead of the two lists."""
        return self._ctl.wrench.buffer if self._ctl is not None else None

    def snapshot(self) -> dict:
        """A copy of every field (for telemetry and logs; allocates)."""
        d = {}
        for k in self._FIELDS + self._PULLED:
            v = getattr(self, k, None)
            d[k] = list(v) if isinstance(v, (list, tuple)) else dict(v) if isinstance(v, dict) else v
        return d


class Controller:
    """Position-based visual impedance controller, one ``step`` per 1 ms tick.

    ``step(t, joint_state, wrench_sample, object_pose_estimate) -> q_cmd | None``

    * ``joint_state``: :class:`~pbvic.types.JointState` (its ``status`` is honoured) or a joint array (OK).
    * ``wrench_sample``: :class:`~pbvic.types.WrenchSample` (raw sensor frame, ``status`` honoured),
      a ``(force, torque)`` pair (OK), or ``None`` (counted as missing: hold).
    * ``object_pose_estimate``: ``None`` (none yet / no new one), a ``(p_base_obj, q_base_obj)`` pair
      (quaternion [w,x,y,z]) or an object with ``p`` and ``q`` attributes (and optionally ``status``).
      Pass the latest estimate every tick; a new object is taken as a new estimate.
    * returns the joint set-point (a new array), the last one again on a hold, or ``None`` while no valid
      tick has happened yet.
    """

    def __init__(self, config: ControllerConfig | None = None, kinematics: Kinematics | None = None):
        self.config = cfg = config if config is not None else ControllerConfig()
        self.dt = float(cfg.dt)
        self.kin = kinematics if kinematics is not None else Kinematics(cfg.model_path)
        self.n = self.kin.nq
        self.imp_params = cfg.impedance
        # the kernel's gains: a copy, which a ramp (set_impedance) rewrites in place
        self._g = dict(cfg.impedance._g)
        self._ramp: GainRamp | None = None
        from pbvic.control.compiled import wanted

        #: the compiled impedance and wrench steps (their states packed in arrays), or the references
        self._packed = wanted(cfg.compiled)
        #: the fused tick's memory (pbvic/control/compiled_tick.py) where every component compiles, else None
        self._arena = a = self._tick_arena(cfg)
        if a is not None:
            self.imp = PackedImpedanceState(a.imp, a.imp_gains)
            self.planner = CompiledTaskPlanner(cfg.planner, a.plan, a.plan_par)
            self.wrench = CompiledWrenchPipeline(cfg.wrench, a.wrench, a.wrench_par)
            self.contact = CompiledContactDetector(cfg.contact_f_on, cfg.contact_f_off, cfg.contact_t_on, a.contact)
            self.clik = CompiledClik(self.kin, cfg.clik, chain=self._chains[0], st=a.clik_st, geo=a.clik_geo,
                                     ist=a.clik_ist)
            from pbvic.control import compiled_tick

            # the measured poses by the compiled FK, into the arena (the session reads p_tip)
            self.kin_meas = compiled_tick.MeasuredFrames(a, *self._chains, self.kin.tip_frame, self.kin.sensor_frame)
            compiled_tick.warm_up()
            self._tick, self._tick_f = compiled_tick.tick_packed, a.f
            self._tick_q_c = self.clik.q_c  # the arena's view (never rebound)
        else:
            self.imp = PackedImpedanceState() if self._packed else ImpedanceState()
            self.planner = (CompiledTaskPlanner if self._packed else TaskPlanner)(cfg.planner)
            self.wrench = CompiledWrenchPipeline(cfg.wrench) if self._packed else WrenchPipeline(cfg.wrench)
            self.contact = (CompiledContactDetector if self._packed else ContactDetector)(
                cfg.contact_f_on, cfg.contact_f_off, cfg.contact_t_on)
            self.clik = make_clik(self.kin, cfg.clik, compiled=cfg.compiled)
            # second Data on the same model: the measured joints (sensor pose) vs the CLIK state q_c
            self.kin_meas = Kinematics(model=self.kin.model, tip_frame=self.kin.tip_frame,
                                       sensor_frame=self.kin.sensor_frame)
            self._tick = None
        if self._packed:
            self.imp.load_gains(self._g, self.dt)
        self._fast = False  # see _judge_fast
        self.status = ControllerStatus(self)
        self.task_time = 0.0
        self._last_est = None
        self._last_cmd = None  # the last command returned from an integrated tick: the safe one to hold
        self._est_t = None  # exposure time [s] of the newest estimate taken (None: none, or not stamped)
        self._est_dt = 0.0  # between the exposures of the two newest estimates [s] (the twist's low-pass step)
        self._est_max_age = float(cfg.estimate_max_age)
        self._q_meas = np.zeros(self.n)
        self._zero3 = (0.0, 0.0, 0.0)
        self._hold_request = ""
        #: the task's state (TASK_STATES): a plain controller's task is started (it begins with the first
        #: estimate, as ``pbvic sim`` runs it); a service's waits (:meth:`wait_for_start`)
        self.task_state = "running"
        self._judge_fast()

    @property
    def hold_request(self) -> str:
        """A hold reason (of HOLD_REASONS) set from outside the tick: measure, hold, integrate nothing."""
        return self._hold_request

    @hold_request.setter
    def hold_request(self, reason: str) -> None:
        self._hold_request = reason
        self._judge_fast()

    def _judge_fast(self) -> None:
        """``_fast``: whether the fused tick may run, as far as the state that changes outside it goes (a fused
        tick, initialised, no latched fault, no hold request, no gain ramp); called wherever one of them
        changes (``status.initialised``, ``status.fault`` and ``hold_request`` are properties that call it),
        so that the tick tests one flag instead of five."""
        st = getattr(self, "status", None)
        self._fast = bool(self._tick is not None and st is not None and st._initialised and not st._fault
                          and not getattr(self, "_hold_request", "") and self._ramp is None)

    def _tick_arena(self, cfg):
        """The fused tick's arena when every component compiles (a 6-joint chain of single-axis revolute joints
        whose tip and sensor frames sit on its last joint), else None (``self._chains``: the tip's and the
        sensor's chains)."""
        if not self._packed or self.n != 6:
            return None
        from pbvic.control import compiled
        from pbvic.control.compiled_tick import TickArena
        from pbvic.control.planner import plan_state_size

        try:
            self._chains = compiled.chain_of(self.kin), compiled.chain_of(self.kin, self.kin.sensor_frame)
        except ValueError:
            return None
        return TickArena(plan_state_size(cfg.planner))

    # --- operator actions (outside the tick) ------------------------------------------------------------------
    def tare(self, samples: int = 1) -> None:
        """Take the compensated F/T reading as bias (tool at rest in free space), averaged over the next
        ``samples`` readings when ``samples > 1`` (see WrenchPipeline.tare)."""
        self.wrench.tare(samples)

    def set_impedance(self, params: ImpedanceParams, ramp_s: float = 0.0) -> None:
        """Change the impedance gains at run time, ramped linearly over ``ramp_s`` seconds of integrated
        ticks (0: at the next tick) from the gains in force now — also from the middle of another ramp.
        The impedance state is kept, so the compliant frame stays continuous (bumpless)."""
        if not isinstance(params, ImpedanceParams):
            raise ValueError("params: expected an ImpedanceParams")
        try:
            ramp = float(ramp_s)
        except (TypeError, ValueError):
            raise ValueError(f"ramp_s: expected a time ≥ 0 [s], got {ramp_s!r}") from None
        if not (math.isfinite(ramp) and ramp >= 0.0):
            raise ValueError(f"ramp_s: expected a time ≥ 0 [s], got {ramp_s!r}")
        start = self.impedance_matrices()
        self._ramp = GainRamp(self._g, start, params, max(1, int(round(ramp / self.dt))))
        self._judge_fast()
        self.imp_params = params

    def impedance_matrices(self) -> dict:
        """The impedance matrices in force (the ramp's current ones while a gain change is ramping)."""
        r = self._ramp
        return r.matrices() if r is not None else self.imp_params.matrices()

    @property
    def gains_ramping(self) -> bool:
        return self._ramp is not None

    def restart_at(self, q) -> None:
        """Hold the joint position ``q`` (after a safety stop, once recovered): the CLIK state is put there,
        the impedance at rest, the planner waits for its start again and a latched fault is cleared. The
        task does not start by itself: a trip aborted it (:meth:`abort_task`), :meth:`start_task` starts
        the next from this pose (a goto first)."""
        self.clik.reset(q)
        self.imp.reset()
        self.planner.started = False
        self.status.fault = ""
        self._last_cmd = self.clik.q_c.copy()

    # --- the task's state -------------------------------------------------------------------------------------
    def wait_for_start(self) -> None:
        """No task until :meth:`start_task` (``idle``): a service's controller starts so."""
        self._end_task("idle")

    def start_task(self) -> None:
        """Start a press (``running``): the next integrated tick with an estimate starts the planner from
        the reference pose (a goto first), planned on that estimate. Refused (ValueError) while one runs."""
        if self.task_state == "running":
            raise ValueError("a task is already running")
        self.planner.started = False
        self.task_state = "running"

    def abort_task(self) -> None:
        """End the task (``aborted``; a safety trip calls it): the planner stops and forgets its estimate
        and its plan, the controller the estimate it aged; the arm holds the command until the next
        :meth:`start_task`, which plans again from the estimate of then."""
        self._end_task("aborted")

    def _end_task(self, state: str) -> None:
        self.task_state = state
        self.planner.forget()
        self._last_est = None
        self._est_t = None
        self.status.phase = "wait" if self.status.initialised else "init"

    # --- the tick ---------------------------------------------------------------------------------------------
    def _hold(self, reason: str):
        st = self.status
        st.held = True
        st.hold_reason = reason
        st.holds[reason] += 1
        # q_c is the last command: nothing below integrates it on a hold
        return self.clik.q_c.copy() if self.status.initialised else None

    def _new_estimate_intake(self, est, t: float, joint_state, wrench_sample):
        """A new estimate on a tick the fused kernel may run: what taking it as the reference sequence does
        needs (its parse, stamp and interval), nothing changed yet (:meth:`_take_intake` commits it); None where
        the reference must run the tick: the planner not started, an estimate that is invalid, flagged or stale,
        or samples the reference's input checks would hold on before they take any estimate. The planner's
        intake reads nothing the tick's measurement writes, so taking it before the kernel's measurement is the
        reference's order in effect."""
        if not self.planner.started:
            return None
        try:  # the input checks' verdict first: they hold before an estimate is looked at
            ql, fl, tl = joint_state.q.tolist(), wrench_sample.force.tolist(), wrench_sample.torque.tolist()
            if (len(ql) != self.n or len(fl) != 3 or len(tl) != 3
                    or not math.isfinite(sum(ql) + fl[0] + fl[1] + fl[2] + tl[0] + tl[1] + tl[2])):
                return None
        except (AttributeError, TypeError):
            return None
        new_est = self._parse_estimate(est)
        if new_est is None or new_est is _IGNORE:
            return None
        t_est = getattr(est, "t_ns", None)
        est_t = None if t_est is None else t_est * 1e-9
        if est_t is not None and not is_fresh(t - est_t, self._est_max_age):
            return None
        return new_est, est_t, 0.0 if t_est is None or self._est_t is None else max(t_est * 1e-9 - self._est_t, 0.0)

    def _take_intake(self, est, t: float, intake) -> None:
        """Commit :meth:`_new_estimate_intake`'s result: the reference's stamp, interval and planner intake."""
        new_est, self._est_t, self._est_dt = intake
        self._last_est = est
        self.planner._set_estimate(*new_est, 0.0 if self._est_t is None else max(t - self._est_t, 0.0),
                                   self._est_dt)

    def step(self, t: float, joint_state, wrench_sample, object_pose_estimate=None):
        intake = None
        if (self._fast and type(joint_state) is JointState and type(wrench_sample) is WrenchSample
                and type(t) is float and t - t == 0.0 and joint_state.status is _OK and wrench_sample.status is _OK
                and ((object_pose_estimate is None or object_pose_estimate is self._last_est)
                     and (self._est_t is None or is_fresh(t - self._est_t, self._est_max_age))
                     or object_pose_estimate is not None and object_pose_estimate is not self._last_est
                     and (intake := self._new_estimate_intake(object_pose_estimate, t, joint_state,
                                                              wrench_sample)) is not None)):
            # the integrating steady state (initialised, no fault, no hold request, no ramp: _fast; the estimate
            # fresh, or a new one taken; the planner started: the kernel's first check) in one kernel call,
            # inline (a call costs ~0.5 µs of a ~10 µs tick): the reference sequence below (the input checks,
            # _integrate), operation for operation
            tt = self.task_time + self.dt
            try:
                if intake is not None:  # a new estimate: the planner takes it first (see _new_estimate_intake)
                    self._take_intake(object_pose_estimate, t, intake)
                r = self._tick(self._tick_f, joint_state.q, wrench_sample.force, wrench_sample.torque, t, tt)
            except TypeError:  # samples of a type the kernel was not compiled for: the reference takes them
                r = -1
            except (ArithmeticError, ValueError, IndexError) as exc:
                st = self.status
                st.ticks += 1
                st.t = t
                self.task_time = tt
                return self._latch_fault(f"{type(exc).__name__} in the tick: {exc}")
            if r >= 0:  # else not this path (the planner not started, a sample's type): the reference's
                st = self.status
                st.ticks += 1
                st.t = t
                code = r & 7
                if code and (code == TICK_JOINT_INVALID or code == TICK_WRENCH_INVALID
                             or code == TICK_WRENCH_NONFINITE):
                    st.measured = False  # nothing done, as the input checks hold
                    return self._hold("joint_invalid" if code == TICK_JOINT_INVALID else "wrench_invalid")
                self.task_time = tt
                st.held = False
                st.hold_reason = ""
                st.measured = True
                st.in_contact = (r & 8) != 0
                st.phase = _PHASES[r >> 4]
                if r >= _DONE_R and self.task_state == "running":
                    self.task_state = "done"
                if code:  # measured and planned: the reference latches its fault there
                    return self._latch_fault(
                        "impedance: the compliant frame went non-finite" if code == TICK_IMPEDANCE_NONFINITE
                        else "CLIK: the joint set-point went non-finite")
                st.integrated += 1
                self._last_cmd = cmd = self._tick_q_c.copy()
                return cmd
        st = self.status
        st.ticks += 1
        st.measured = False
        try:
            if t - t != 0.0:  # NaN or ±inf
                return self._hold("time_invalid")
        except TypeError:
            return self._hold("time_invalid")
        st.t = t
        n = self.n
        # --- joints -------------------------------------------------------------------------------------------
        if type(joint_state) is JointState:
            if joint_state.status is not _OK:
                return self._hold("joint_status")
            q = joint_state.q
        else:
            q = joint_state
        if type(q) is not np.ndarray or q.dtype is not _F64:
            try:
                q = np.ascontiguousarray(q, dtype=float)
            except (TypeError, ValueError):
                return self._hold("joint_invalid")
        if q.shape != (n,):
            return self._hold("joint_invalid")
        ql = q.tolist()
        if not math.isfinite(sum(ql)):
            return self._hold("joint_invalid")
        # --- wrench -----------------------------------------------------------------------------------------------
        if type(wrench_sample) is WrenchSample:
            if wrench_sample.status is not _OK:
                return self._hold("wrench_status")
            fa, ta = wrench_sample.force, wrench_sample.torque
        elif wrench_sample is None:
            return self._hold("wrench_status")
        else:
            fa, ta = wrench_sample
        try:
            # float64: the compiled pipeline's kernel takes their floats (ints would compile another signature)
            if type(fa) is not np.ndarray or fa.dtype is not _F64:
                fa = np.asarray(fa, dtype=float)
            if type(ta) is not np.ndarray or ta.dtype is not _F64:
                ta = np.asarray(ta, dtype=float)
        except (TypeError, ValueError):
            return self._hold("wrench_invalid")
        if fa.shape != (3,) or ta.shape != (3,):
            return self._hold("wrench_invalid")
        fl, tl = fa.tolist(), ta.tolist()
        if not math.isfinite(fl[0] + fl[1] + fl[2] + tl[0] + tl[1] + tl[2]):
            self.wrench.rejected_nonfinite += 1
            return self._hold("wrench_invalid")
        # --- object estimate (validated only when a new one arrives) -------------------------------------------
        est = object_pose_estimate
        new_est = None
        if est is not None and est is not self._last_est:
            new_est = self._parse_estimate(est)
            if new_est is None:
                return self._hold("estimate_invalid")
            if new_est is _IGNORE:  # the estimator itself flags it (stale, lost): keep the last good one
                self._last_est = est
                new_est = None
            else:
                t_est = getattr(est, "t_ns", None)
                self._est_dt = 0.0 if t_est is None or self._est_t is None else max(t_est * 1e-9 - self._est_t, 0.0)
                self._est_t = None if t_est is None else t_est * 1e-9
        stale = self._est_t is not None and not is_fresh(t - self._est_t, self._est_max_age)
        if stale:
            self._last_est = est  # taken (and aged): the next tick does not parse it again
            new_est = None
        # ---- all inputs valid from here: integrate ---------------------------------------------------------------
        if st.fault:  # still measured: the safety supervisor keeps watching the force
            try:
                self._measure(t, q, ql, fl, tl)
            except (ArithmeticError, ValueError, IndexError):
                pass
            return self._hold("state_nonfinite")
        try:
            return self._integrate(t, q, ql, fl, tl, est, new_est, stale)
        except (ArithmeticError, ValueError, IndexError) as exc:  # never out of the tick: latch and hold
            return self._latch_fault(f"{type(exc).__name__} in the tick: {exc}")

    def _integrate(self, t, q, ql, fl, tl, est, new_est, stale):
        st = self.status
        st.held = False
        st.hold_reason = ""
        if not st.initialised:  # hold the measured pose until the first reference
            self.clik.reset(q)
            st.initialised = True
        h_e = self._measure(t, q, ql, fl, tl)
        wp = self.wrench
        if self.hold_request:  # measured, nothing integrated: the task pauses
            return self._hold(self.hold_request)
        if stale:  # measured (the estimator still gets the control stream), nothing integrated
            return self._hold("estimate_stale")
        pl = self.planner
        if new_est is not None:
            self._last_est = est
            # carried from its exposure to now by its velocity (the age is within the max age: not stale)
            pl._set_estimate(*new_est, 0.0 if self._est_t is None else max(t - self._est_t, 0.0), self._est_dt)
        if not pl.started:
            if not pl.has_estimate or self.task_state != "running":  # no estimate yet, or no task: hold
                st.phase = "wait"
                st.integrated += 1
                self._last_cmd = cmd = self.clik.q_c.copy()
                return cmd
            # start from where the reference is: the CLIK state's tip pose
            p0, R0 = self.kin.frame_pose(self.clik.q_c, self.kin.tip_frame)
            pl.start(self.task_time, p0, rot_to_quat_floats(R0.tolist()))
            self.imp.reset()
        self.task_time += self.dt
        st.phase = ph = pl.step(self.task_time, h_e)
        if ph == "done" and self.task_state == "running":
            self.task_state = "done"
        imp = self.imp
        ramp = self._ramp
        if ramp is not None:
            ramp.step()
            if self._packed:
                imp.load_gains(self._g, self.dt)
            if ramp.done:
                self._ramp = None
                self._judge_fast()
        if self._packed:
            finite = imp.step_unchecked(pl.p_d, pl.q_d, pl.v_d, pl.w_d, h_e, wp.m_e)
            ref = imp.outputs
        else:
            impedance_step_unchecked(imp, self._g, self.dt, pl.p_d, pl.q_d, pl.v_d, pl.w_d, h_e, wp.m_e)
            pr, qr = imp.p_r, imp.q_r
            finite = math.isfinite(pr[0] + pr[1] + pr[2] + qr[0] + qr[1] + qr[2] + qr[3])
            ref = pr, qr, imp.v_r, imp.w_r
        if not finite:
            return self._latch_fault("impedance: the compliant frame went non-finite")
        clik = self.clik
        if not clik._step(*ref):
            return self._latch_fault("CLIK: the joint set-point went non-finite")
        st.integrated += 1
        self._last_cmd = cmd = clik.q_c.copy()
        return cmd

    def _measure(self, t, q, ql, fl, tl) -> list:
        """FK at the measured joints, the wrench pipeline and the contact detector (no integrator); returns
        ``h_e`` (read once: the compiled pipeline's list is refreshed on each read)."""
        st = self.status
        km = self.kin_meas
        if q.flags.c_contiguous:
            km.update_poses(q)
        else:
            self._q_meas[:] = ql
            km.update_poses(self._q_meas)
        wp = self.wrench
        if self._packed:
            wp._step(fl, tl, km.R_sensor, km.p_sensor, km.p_tip)
        else:
            wp._step(fl, tl, km.R_sensor.tolist(), km.p_sensor.tolist(), km.p_tip.tolist())
        h_e = wp.h_e
        st.in_contact = self.contact.update(t, h_e)
        st.measured = True
        return h_e

    def _latch_fault(self, where: str):
        """Latch the fault, put the CLIK state back on the last safe command and hold it."""
        self.status.fault = where
        if self._last_cmd is not None:
            self.clik.reset(self._last_cmd)
        return self._hold("state_nonfinite")

    def clear_fault(self) -> None:
        """Leave a latched fault: the impedance restarts from rest at the held command (the task continues
        from where the planner is)."""
        self.status.fault = ""
        self.imp.reset()

    @property
    def q_cmd(self):
        """The current joint set-point (a copy), ``None`` before the first valid tick."""
        return self.clik.q_c.copy() if self.status.initialised else None

    @staticmethod
    def _parse_estimate(est):
        """``(p, q, v, w)`` float tuples of a valid estimate (``v, w`` None where it has no velocity), or ``None``
        (never raises)."""
        try:
            if getattr(est, "status", _OK) is not _OK:
                return _IGNORE
            if hasattr(est, "p") and hasattr(est, "q"):
                p, q = est.p, est.q
            else:
                p, q = est
            p = np.asarray(p, dtype=float)
            q = np.asarray(q, dtype=float)
            if p.shape != (3,) or q.shape != (4,):
                return None
            pl, qlist = p.tolist(), q.tolist()
            if not math.isfinite(sum(pl) + sum(qlist)):
                return None
            nq = math.sqrt(sum(c * c for c in qlist))
            if not 0.5 < nq < 1.5:
                return None
            v, w = getattr(est, "v", None), getattr(est, "w", None)
            if v is not None and w is not None:  # the object's velocity (an estimator's that has it)
                v, w = np.asarray(v, dtype=float), np.asarray(w, dtype=float)
                if v.shape != (3,) or w.shape != (3,):
                    return None
                v, w = tuple(v.tolist()), tuple(w.tolist())
                if not math.isfinite(sum(v) + sum(w)):
                    return None
            else:
                v = w = None
            return tuple(pl), tuple(c / nq for c in qlist), v, w
        except (TypeError, ValueError):
            return None
