"""Figures and numbers of a simulated run: the summary entry of one experiment and the paper-style plots.

Works on the logged time series of a run (:class:`RunLog`), so that the same code summarises a lockstep
simulation, a real-time run or a replayed recording.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbvic.spatial import quat_angle, quat_conj, quat_mul
from pbvic.wire.messages import PHASES

__all__ = ["RunLog", "summarise", "judge_stability", "contact_losses", "plot_force_moment", "plot_estimate_errors"]


@dataclass
class RunLog:
    """Time series of one run. Control rows at 1 kHz, estimate rows at the camera rate."""

    name: str
    scenario: str
    measurements: list[str]
    contact_model: str
    force_expected_N: float
    # control rate (N rows)
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    phase: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # planner phase code
    f_sensor: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # compensated, sensor frame
    m_sensor: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    f_contact_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # environment on robot, base
    n_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # true outward normal at the tip
    # estimate rate (K rows)
    t_est: np.ndarray = field(default_factory=lambda: np.zeros(0))
    o_est: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    q_est: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    o_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    q_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    offset_err: np.ndarray = field(default_factory=lambda: np.zeros(0))  # estimated surface along true normal [m]
    normal_err: np.ndarray = field(default_factory=lambda: np.zeros(0))  # angle [rad]
    vel_err: np.ndarray = field(default_factory=lambda: np.zeros(0))  # ‖v − v_true‖ [m/s]
    ang_vel_err: np.ndarray = field(default_factory=lambda: np.zeros(0))  # ‖ω − ω_true‖ [rad/s]
    # timing and outcome
    hold_window: tuple[float, float] = (0.0, 0.0)  # [s] the last second of the hold
    hold_end_t: float = 0.0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    stable: bool = True
    unstable_reason: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def real_time_factor_measured(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")


def _at(t: np.ndarray, values: np.ndarray, t_query: float):
    """Row of ``values`` at the last time ≤ ``t_query``."""
    i = int(np.searchsorted(t, t_query, side="right")) - 1
    return values[max(i, 0)]


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def summarise(log: RunLog) -> dict:
    """The ``summary.json`` entry of one experiment (the contract in the sim issue; keys only added)."""
    t0, t1 = log.hold_window
    w = (log.t >= t0) & (log.t <= t1)
    nan = float("nan")
    if np.any(w):
        # environment-on-robot force along the outward normal = robot's push into the surface (positive)
        f_normal = np.einsum("ij,ij->i", log.f_contact_true[w], log.n_true[w])
        force_normal = float(np.mean(f_normal))
        moment_norm = float(np.linalg.norm(np.mean(log.m_sensor[w], axis=0)))
        ripple = float(np.ptp(f_normal))
    else:  # the run ended before the hold (it was stopped as unstable): no steady state to report
        force_normal = moment_norm = ripple = nan
    k = int(np.searchsorted(log.t_est, log.hold_end_t, side="right")) - 1
    k = max(k, 0)
    if log.t_est.size:
        q_err = quat_mul(log.q_est[k], quat_conj(log.q_true[k]))
        estimate = {
            "surface_offset_error_mm": 1e3 * float(log.offset_err[k]),
            "normal_error_deg": math.degrees(float(log.normal_err[k])),
            "position_error_mm": 1e3 * float(np.linalg.norm(log.o_est[k] - log.o_true[k])),
            "rotation_error_deg": math.degrees(quat_angle(q_err)),
        }
    else:
        estimate = {k_: float("nan") for k_ in ("surface_offset_error_mm", "normal_error_deg", "position_error_mm", "rotation_error_deg")}
    # the velocity's errors: RMS over the estimates of the hold window (one estimate's is mostly its noise)
    kv = (log.t_est >= t0) & (log.t_est <= t1) if log.vel_err.size == log.t_est.size else np.zeros(0, bool)
    estimate["velocity_error_mm_per_s"] = 1e3 * _rms(log.vel_err[kv]) if np.any(kv) else nan
    estimate["angular_velocity_error_deg_per_s"] = math.degrees(_rms(log.ang_vel_err[kv])) if np.any(kv) else nan
    peak = float(np.max(np.einsum("ij,ij->i", log.f_contact_true, log.n_true))) if log.t.size else 0.0
    return {
        "name": log.name,
        "scenario": log.scenario,
        "measurements": list(log.measurements),
        "contact_model": log.contact_model,
        "stable": bool(log.stable),
        "unstable_reason": log.unstable_reason,
        "peak_force_N": peak,
        "steady_state": {
            "force_normal_N": force_normal,
            "force_expected_N": float(log.force_expected_N),
            "force_error_N": force_normal - float(log.force_expected_N),
            "moment_norm_Nm": moment_norm,
            "force_ripple_pp_N": ripple,
        },
        "estimate": estimate,
        "sim_time_s": float(log.sim_time_s),
        "wall_time_s": float(log.wall_time_s),
        "real_time_factor": float(log.sim_time_s / log.wall_time_s) if log.wall_time_s > 0 else float("inf"),
        **log.extra,
    }


#: the phase codes of RunLog.phase: indices into pbvic.wire.messages.PHASES
HOLD_CODE = PHASES.index("hold")
RETRACT_CODE = PHASES.index("retract")


def judge_stability(log: RunLog, force_range_N: float, hold_wait_max_s: float) -> tuple[bool, str]:
    """Measured, not assumed: bounded force, contact kept through the hold, no oscillation in the hold.

    The oscillation is the peak-to-peak of the force minus its 0.2 s moving mean over the last second of
    the hold: it sees the impedance and contact modes (several Hz) and not the slow wander that the
    estimate's own noise puts into the force through the planner."""
    f_exp = log.force_expected_N
    fn = np.einsum("ij,ij->i", log.f_contact_true, log.n_true)
    peak = float(fn.max()) if fn.size else 0.0
    if peak > min(force_range_N, 2.5 * max(f_exp, 1.0)):
        return False, f"peak force {peak:.1f} N exceeds min(sensor range, 2.5 × expected)"
    log.extra["contact_losses"] = contact_losses(fn, f_exp)
    # between touch-down and the start of the retraction: bounces of the press itself
    retract = np.nonzero(log.phase >= RETRACT_CODE)[0]
    log.extra["contact_losses_in_press"] = contact_losses(fn[: retract[0] if retract.size else fn.size], f_exp)
    if log.extra.get("controller_fault"):
        return False, f"controller fault (held the last safe command): {log.extra['controller_fault']}"
    if log.extra.get("hold_timeout"):
        return False, (f"the press did not reach the target and settle within hold_wait_max_s = "
                       f"{hold_wait_max_s:g} s of the approach's nominal end")
    if log.phase.size and not np.any(log.phase >= HOLD_CODE):  # the first cause, not "contact lost in the hold"
        return False, never_held(log)
    t0, t1 = log.hold_window
    w = (log.t >= t0) & (log.t <= t1)
    if f_exp > 0 and np.any(w):
        if fn[w].min() < 0.3 * f_exp:
            return False, f"contact lost during the hold (min {fn[w].min():.1f} N)"
        k = 200  # 0.2 s at 1 kHz
        seg = fn[w]
        if seg.size > k:
            mean = np.convolve(seg, np.ones(k) / k, mode="valid")  # centred means where the window fits
            osc = float(np.ptp(seg[k // 2: k // 2 + mean.size] - mean))
        else:
            osc = float(np.ptp(seg))
        log.extra["hold_oscillation_pp_N"] = osc
        if osc > 0.1 * f_exp:
            return False, f"force oscillates {osc:.1f} N p-p in the last second of the hold (> 10 % of expected)"
    return True, ""


def never_held(log: RunLog) -> str:
    """Why a run never reached its hold, by the first cause: a safety trip (unless it tripped on the estimate
    that never came), no estimate ever (how many first frames failed, or that no frame came), a task never
    started, an F/T never tared, else the phase it ended in (and the controller's holds for a stale estimate)."""
    est = log.extra.get("estimator") or {}
    trip = (log.extra.get("safety") or {}).get("trip")
    if trip and not (log.t_est.size == 0 and str(trip.get("reason", "")).startswith("estimat")):
        return f"the task did not reach the hold: safety trip ({trip.get('reason')}: {trip.get('detail')})"
    if log.t_est.size == 0:
        frames, fails = est.get("frames"), est.get("init_failures")
        if fails:
            why = est.get("init_failure_reason")
            return (f"the estimator never produced an estimate: {fails} first frames failed to initialise it"
                    + (f" (the last: {why})" if why else ""))
        if frames == 0:
            return "the estimator never produced an estimate: no camera frame reached it"
        return "the estimator never produced an estimate"
    if log.extra.get("task") == "idle":
        return "the task did not reach the hold: it was never started (start_task)"
    if log.extra.get("tared") is False:
        return "the task did not reach the hold: the F/T was never tared (no valid F/T sample in free space)"
    code = int(log.phase[-1])
    name = PHASES[code] if 0 <= code < len(PHASES) else str(code)
    t_end = float(log.t[-1]) if log.t.size else 0.0
    stale = int((log.extra.get("controller_holds") or {}).get("estimate_stale", 0))
    why = (f": the controller held {stale} ticks for a stale estimate ({log.t_est.size} estimates reached it)"
           if stale else "")
    return f"the task did not reach the hold (phase {name} at the end, t = {t_end:.1f} s){why}"


def contact_losses(fn: np.ndarray, f_exp: float) -> int:
    """How often the tip bounced off: the force fell below 2 % of the expected force after it had been
    above 20 %, before the retraction (counted on the whole run; the retraction ends with one loss)."""
    hi, lo = 0.2 * f_exp, 0.02 * f_exp
    armed, losses = False, 0
    for above, below in zip((fn > hi).tolist(), (fn < lo).tolist()):
        if above:
            armed = True
        elif below and armed:
            losses += 1
            armed = False
    return losses



def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def plot_force_moment(log: RunLog, path, title: str | None = None) -> None:
    """Force (top) and moment (bottom) in the sensor frame against time, as the paper's Fig. 4 and 5."""
    plt = _pyplot()
    fig, (ax_f, ax_m) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    k = 20  # 20 ms moving mean: the sensor noise would otherwise hide the moment of a few mN·m
    kern = np.ones(k) / k
    f = np.column_stack([np.convolve(log.f_sensor[:, i], kern, mode="same") for i in range(3)]) if log.t.size > k else log.f_sensor
    m = np.column_stack([np.convolve(log.m_sensor[:, i], kern, mode="same") for i in range(3)]) if log.t.size > k else log.m_sensor
    for i, c in enumerate("xyz"):
        ax_f.plot(log.t, f[:, i], lw=0.9, label=f"$f_{c}$")
        ax_m.plot(log.t, m[:, i], lw=0.9, label=f"$\\mu_{c}$")
    if math.isfinite(log.force_expected_N):  # a live recording may not know it
        ax_f.axhline(-log.force_expected_N, color="k", ls=":", lw=0.8, label=f"−{log.force_expected_N:.1f} N expected")
    ax_f.set_ylabel("force [N]")
    ax_m.set_ylabel("moment [N·m]")
    ax_m.set_xlabel("time [s]")
    for ax in (ax_f, ax_m):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    ax_f.set_title(title or f"{log.name} ({'+'.join(log.measurements)})\nforce and moment in the sensor frame, tared and "
                   "gravity-compensated, 20 ms mean", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_estimate_errors(logs: list[RunLog], path) -> None:
    """Surface-offset and normal errors of the estimate against time, one line per experiment."""
    plt = _pyplot()
    fig, (ax_d, ax_n) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    for log in logs:
        label = f"{log.name} ({'+'.join(log.measurements)})"
        ax_d.plot(log.t_est, 1e3 * log.offset_err, lw=1.0, label=label)
        ax_n.plot(log.t_est, np.degrees(log.normal_err), lw=1.0, label=label)
    ax_d.set_ylabel("surface offset error [mm]")
    ax_n.set_ylabel("normal error [deg]")
    ax_n.set_xlabel("time [s]")
    for ax in (ax_d, ax_n):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    ax_d.set_title("object estimate against ground truth")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
