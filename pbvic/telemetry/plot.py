"""`pbvic plot`: the paper-style force/moment figures and the estimate-error figure from any recording.

:func:`load_runs` turns a recording into :class:`pbvic.report.RunLog` objects, which
:func:`pbvic.report.plot_force_moment` and :func:`~pbvic.report.plot_estimate_errors` draw:

* a ``pbvic sim`` recording: one run per ``<scenario>/<experiment>/control`` topic, its ``…/estimate`` and
  ``…/run`` beside it (pbvic.telemetry.topics). The force and moment are the lockstep's, tared and
  gravity-compensated in the sensor frame; the estimate errors are the ones it computed against the truth.
* a ``pbvic record`` recording of a live run: one run per robot (topics ``pbvic/<robot>/…``). The force
  and moment are ``ft/wrench``, the raw sensor-frame samples, **tared** here by the mean of the first
  0.3 s of samples taken in free space (while ``control/status`` says not in contact; the first 0.3 s of
  the stream if there is no status), not gravity-compensated (a tool that turns shows its weight move
  between the axes). ``ControlStatus`` carries no tare value, so none is read from it. Without ``ft/wrench``
  the figure shows ``control/status``'s ``h_e``/``m_e`` (the controller's compensated wrench, base frame)
  and says so. The phases and the hold come from ``control/status``. The estimate error needs
  ``sim/truth``: each ``estimator/pose`` against the truth at its exposure, as the offset of the estimated
  plane along the true normal (the object's z axis) at the point under the tip (``control/rows``; the
  object's origin without them) and the angle between the normals.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from pbvic.report import RunLog, plot_estimate_errors, plot_force_moment
from pbvic.wire.messages import PHASES
from pbvic.spatial import quat_to_rot
from pbvic.telemetry.recording import read_messages
from pbvic.telemetry.topics import split_bus_topic

__all__ = ["RecordingError", "TARE_WINDOW_S", "load_runs", "plot_recording", "tare"]

TARE_WINDOW_S = 0.3
_PHASE = {p: i for i, p in enumerate(PHASES)}


class RecordingError(ValueError):
    """The file is not a readable recording, or holds no run to plot."""


def _arr(rows, n: int) -> np.ndarray:
    return np.array(rows, dtype=float).reshape(-1, n)


def _last_index(t_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the last ``t_ref`` ≤ each ``t`` (−1: none yet)."""
    return np.searchsorted(t_ref, t, side="right") - 1


def tare(t: np.ndarray, values: np.ndarray, free: np.ndarray, window_s: float = TARE_WINDOW_S):
    """Mean of ``values`` over the first ``window_s`` of the samples marked ``free``, and the window used
    (``None``, ``None`` if no sample is free)."""
    idx = np.nonzero(free)[0]
    if idx.size == 0:
        return None, None
    t0 = t[idx[0]]
    sel = idx[t[idx] <= t0 + window_s]
    return values[sel].mean(axis=0), (float(t0), float(t[sel[-1]]))


def _sim_run(prefix: str, ch: dict, force_expected_N: float | None) -> RunLog:
    run = ch["run"][0][2] if ch.get("run") else {}
    ctl = ch.get("control", [])
    scenario, _, exp = prefix.rpartition("/")
    f_exp = force_expected_N if force_expected_N is not None else run.get("force_expected_N", math.nan)
    log = RunLog(name=run.get("name", exp or prefix), scenario=run.get("scenario", scenario or prefix),
                 measurements=list(run.get("measurements", [])), contact_model=run.get("contact_model", ""),
                 force_expected_N=float(f_exp))
    if ctl:
        log.t = np.array([t for t, _, _ in ctl]) * 1e-9
        log.phase = np.array([_PHASE.get(m.get("phase"), 0) for _, _, m in ctl], dtype=np.int8)
        log.f_sensor = _arr([m["f_sensor"] for _, _, m in ctl], 3)
        log.m_sensor = _arr([m["m_sensor"] for _, _, m in ctl], 3)
        log.f_contact_true = _arr([m["f_contact_true"] for _, _, m in ctl], 3)
        log.n_true = _arr([m["n_true"] for _, _, m in ctl], 3)
    est = ch.get("estimate", [])
    if est:
        log.t_est = np.array([t for t, _, _ in est]) * 1e-9
        log.o_est, log.q_est = _arr([m["o"] for *_, m in est], 3), _arr([m["q"] for *_, m in est], 4)
        log.o_true, log.q_true = _arr([m["o_true"] for *_, m in est], 3), _arr([m["q_true"] for *_, m in est], 4)
        log.offset_err = np.array([m["offset_error_m"] for *_, m in est], float)
        log.normal_err = np.array([m["normal_error_rad"] for *_, m in est], float)
    if "hold_window_s" in run:
        log.hold_window = tuple(run["hold_window_s"])
        log.hold_end_t = log.hold_window[1]
    log.stable, log.unstable_reason = bool(run.get("stable", True)), run.get("unstable_reason", "")
    log.sim_time_s = float(log.t[-1]) if log.t.size else 0.0
    return log


def _live_run(robot: str, ch: dict, force_expected_N: float | None) -> RunLog | None:
    status, wrench = ch.get("control/status", []), ch.get("ft/wrench", [])
    pose, truth, rows = ch.get("estimator/pose", []), ch.get("sim/truth", []), ch.get("control/rows", [])
    if not (status or wrench or pose):
        return None
    starts = [s[0][0] for s in (status, wrench, pose) if s]
    t0 = min(starts)
    sec = lambda ns: (np.asarray(ns, dtype=np.int64) - t0) * 1e-9  # noqa: E731
    contact_rows = [m["contact_rows"] for *_, m in pose]
    measurements = ["vision"] + (["contact"] if any(contact_rows) else [])
    log = RunLog(name=robot, scenario=robot, measurements=measurements, contact_model="",
                 force_expected_N=math.nan if force_expected_N is None else float(force_expected_N))
    t_st = sec([t for t, _, _ in status])
    ph_st = np.array([_PHASE[m["phase"]] for *_, m in status], dtype=np.int8)
    contact_st = np.array([m["in_contact"] for *_, m in status], bool)
    if wrench:
        log.t = sec([t for t, _, _ in wrench])
        raw_f, raw_m = _arr([m["force"] for *_, m in wrench], 3), _arr([m["torque"] for *_, m in wrench], 3)
        if status:
            i = _last_index(t_st, log.t)
            free = (i >= 0) & ~contact_st[np.maximum(i, 0)]
        else:
            free = np.ones(log.t.size, bool)
        f0, window = tare(log.t, raw_f, free)
        if f0 is None:
            log.f_sensor, log.m_sensor = raw_f, raw_m
            how = "raw (no free-space sample to tare on)"
        else:
            m0, _ = tare(log.t, raw_m, free)
            log.f_sensor, log.m_sensor = raw_f - f0, raw_m - m0
            how = f"tared on {window[0]:.2f}–{window[1]:.2f} s in free space, no gravity compensation"
            log.extra["tare"] = {"force_N": f0.tolist(), "torque_Nm": m0.tolist(), "window_s": list(window)}
        log.extra["force_source"] = f"ft/wrench (sensor frame), {how}"
    elif status:
        log.t = t_st
        log.f_sensor, log.m_sensor = _arr([m["h_e"] for *_, m in status], 3), _arr([m["m_e"] for *_, m in status], 3)
        log.extra["force_source"] = "control/status h_e, m_e (no ft/wrench recorded): base frame"
    if status and log.t.size:
        i = _last_index(t_st, log.t)
        log.phase = np.where(i >= 0, ph_st[np.maximum(i, 0)], 0).astype(np.int8)
    else:
        log.phase = np.zeros(log.t.size, np.int8)
    hold = t_st[ph_st == _PHASE["hold"]]
    if hold.size:
        log.hold_end_t = float(hold[-1])
        log.hold_window = (max(float(hold[0]), float(hold[-1]) - 1.0), float(hold[-1]))
    if pose and truth:
        _live_estimate_errors(log, pose, truth, rows, sec)
    log.sim_time_s = float(log.t[-1]) if log.t.size else 0.0
    log.extra["live"] = True
    return log


def _live_estimate_errors(log: RunLog, pose, truth, rows, sec) -> None:
    t_tr = np.array([t for t, _, _ in truth], dtype=np.int64)
    o_tr, q_tr = _arr([m["p_obj"] for *_, m in truth], 3), _arr([m["q_obj"] for *_, m in truth], 4)
    t_rows = np.array([r["t_ns"] for *_, m in rows for r in m["rows"]], dtype=np.int64)
    p_rows = _arr([r["p_tip"] for *_, m in rows for r in m["rows"]], 3)
    order = np.argsort(t_rows, kind="stable")
    t_rows, p_rows = t_rows[order], p_rows[order]
    out = []
    for t_ns, _, m in pose:
        j = int(np.searchsorted(t_tr, t_ns, side="right")) - 1
        if j < 0:
            continue
        o_t, R_t = o_tr[j], quat_to_rot(q_tr[j])
        o_e, R_e = np.asarray(m["p"], float), quat_to_rot(np.asarray(m["q"], float))
        n_t, n_e = R_t[:, 2], R_e[:, 2]
        k = int(np.searchsorted(t_rows, t_ns, side="right")) - 1
        tip = p_rows[k] if k >= 0 else o_t
        c = tip - n_t * float(n_t @ (tip - o_t))  # the true surface point under the tip
        offset = -float(n_e @ (c - o_e))  # the estimated plane's height there, along its normal
        angle = math.acos(max(-1.0, min(1.0, float(n_e @ n_t))))
        out.append((t_ns, o_e, np.asarray(m["q"], float), o_t, q_tr[j], offset, angle))
    if out:
        cols = list(zip(*out))
        log.t_est = sec(cols[0])
        log.o_est, log.q_est, log.o_true, log.q_true = (np.array(c) for c in cols[1:5])
        log.offset_err, log.normal_err = np.array(cols[5]), np.array(cols[6])


def load_runs(path: str | Path, force_expected_N: float | None = None) -> list[RunLog]:
    """The runs of a recording (see the module doc), sim experiments first, in the order they appear."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    sim: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    live: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    try:
        for topic, t, pub, msg in read_messages(path):
            bus = split_bus_topic(topic)
            if bus is not None:
                live[bus[0]][bus[1]].append((t, pub, msg))
                continue
            prefix, _, leaf = topic.rpartition("/")
            if leaf in ("control", "estimate", "run"):
                sim[prefix][leaf].append((t, pub, msg))
    except RecordingError:
        raise
    except Exception as exc:  # noqa: BLE001 - mcap's errors for a file that is not (a complete) MCAP
        raise RecordingError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from None
    runs = [_sim_run(p, ch, force_expected_N) for p, ch in sim.items() if ch.get("control")]
    runs += [r for robot, ch in live.items() if (r := _live_run(robot, ch, force_expected_N)) is not None]
    return runs


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "run"


def plot_recording(path: str | Path, out_dir: str | Path | None = None,
                   force_expected_N: float | None = None) -> list[Path]:
    """Write one force/moment figure per run and, if any run has estimate errors, ``estimate_error.png``
    into ``out_dir`` (default: the recording's folder). Returns the files written."""
    runs = load_runs(path, force_expected_N)
    if not runs:
        raise RecordingError(f"{path}: no run to plot (neither <scenario>/<experiment>/control topics of "
                             f"pbvic sim nor pbvic/<robot>/... topics of pbvic record)")
    out = Path(out_dir) if out_dir is not None else Path(path).resolve().parent
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for log in runs:
        if not log.t.size:
            continue
        meas = "+".join(log.measurements)
        if log.extra.get("live"):
            name = f"{_slug(log.scenario)}_force_moment.png"
            rate = (log.t.size - 1) / (log.t[-1] - log.t[0]) if log.t.size > 1 and log.t[-1] > log.t[0] else 1e3
            title = (f"robot {log.name}, recorded live ({meas}), {20e3 / rate:.0f} ms mean\n"  # of 20 samples
                     f"{log.extra['force_source']}")
        else:
            name = f"{_slug(log.scenario)}__{_slug(log.name)}_force_moment.png"
            title = None  # plot_force_moment's own: the lockstep's tared, compensated sensor-frame wrench
        plot_force_moment(log, out / name, title=title)
        written.append(out / name)
    with_errors = [log for log in runs if log.t_est.size]
    if with_errors:
        plot_estimate_errors(with_errors, out / "estimate_error.png")
        written.append(out / "estimate_error.png")
    return written
