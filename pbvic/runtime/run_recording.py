"""The raw inputs and outputs of a ``pbvic run`` as the versioned MCAP that ``pbvic sim`` writes
(``run.mcap`` in the run's folder): what ``pbvic replay`` runs again and what the run's report is made of.

Under the prefix ``run/``, as a ``pbvic sim`` experiment under ``<scenario>/<experiment>/``:

* metadata ``run/replay``: ``format`` (:data:`IO_FORMAT`), ``runner = "run"``, ``config`` (the deployment
  file, absolute), ``dt_s``;
* ``input/joint`` (``pbvic.ArmState``) and ``input/wrench`` (``pbvic.WrenchSample``): every step's samples;
* ``input/clock`` (``pbvic.run.Clock``): the time the safety supervisor judged the step by;
* ``input/estimate`` (``pbvic.Estimate``, with its verdict): the estimates the control session took;
* ``output/command`` (``pbvic.JointCommand``): the command of every step that had one;
* ``output/control`` (``pbvic.run.Control``): the step's phase, contact, hold and the measured wrench, for
  the report and its figure.

Every per-step message has log time = the arm state's stamp and publish time = the step's index (stamps of a
periodic arm may repeat: the index orders them).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pbvic.config import ConfigError
from pbvic.control.planner import PHASES as PLANNER_PHASES
from pbvic.runtime import messages as m

__all__ = ["IO_FORMAT", "RUN_PREFIX", "RUN_CLOCK", "RUN_CONTROL", "PHASE_CODE", "StepLog", "RunIO",
           "write_run_recording", "read_run_recording", "check_format"]

#: the layout of the replayable input/output topics (``pbvic sim`` and ``pbvic run`` alike); a recording
#: without one is of the first layout
IO_FORMAT = 1
RUN_PREFIX = "run/"

RUN_CLOCK = {
    "title": "pbvic.run.Clock",
    "description": "one control step of a pbvic run: its index and the clock the safety supervisor judged it by",
    "type": "object",
    "properties": {"k": {"type": "integer"}, "now_ns": {"type": "integer", "description": "[ns, monotonic]"}},
    "required": ["k", "now_ns"],
}


def _vec3(desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3, "description": desc}


RUN_CONTROL = {
    "title": "pbvic.run.Control",
    "description": "one control step of a pbvic run as the controller saw it (log time: the arm state's stamp)",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "phase": {"type": "integer", "description": "index in ('init',) + the planner's phases"},
        "in_contact": {"type": "boolean"},
        "held": {"type": "boolean"},
        "h_e": _vec3("contact force, base frame [N]"),
        "f_sensor": _vec3("force in the sensor frame, tared and gravity-compensated [N]"),
        "m_sensor": _vec3("moment in the sensor frame, tared and gravity-compensated [N·m]"),
    },
    "required": ["k", "phase", "in_contact", "held", "h_e", "f_sensor", "m_sensor"],
}


#: the controller's phase → its code in ``output/control`` (the planner's phases after "init")
PHASE_CODE = {p: i for i, p in enumerate(("init",) + PLANNER_PHASES)}


class StepLog:
    """What a run keeps of every control step for its recording: references to the samples and small tuples
    (cheap in the 1 ms loop); encoded only by :meth:`write`, after the run."""

    def __init__(self):
        self.steps: list = []  # (joint_state, wrench_sample, estimate_index, now_ns)
        self.commands: list = []
        self.rows: list = []
        self.estimates: list = []
        self.verdicts: list = []

    def add(self, session) -> None:
        """The step a :class:`~pbvic.runtime.session.ControlSession` has just made."""
        est_i = -1
        if session.taken is not None:
            est_i = len(self.estimates)
            self.estimates.append(session.taken)
            self.verdicts.append(int(session.estimator_verdict))
        self.steps.append((session.last_joint, session.last_wrench, est_i, session.last_now_ns))
        self.commands.append(session.last_command)
        c = session.controller
        st, wp = c.status, c.wrench
        self.rows.append((PHASE_CODE.get(st.phase, 0), st.in_contact, st.held, tuple(st.h_e), tuple(wp.f_s_comp),
                          tuple(wp.m_s_comp)))

    def write(self, path, config: str, dt_s: float) -> None:
        write_run_recording(path, config, dt_s, self.steps, self.commands, self.rows, self.estimates, self.verdicts)


@dataclass
class RunIO:
    """A run's recording read back: per step ``joint``, ``wrench``, ``now_ns``, ``estimate_index`` (into
    ``estimates``, −1: none taken), ``command`` (None: none) and the control rows as arrays."""

    config: str
    dt_s: float
    joint: list
    wrench: list
    now_ns: list
    estimate_index: list
    estimates: list
    verdicts: list
    command: list
    t_ns: np.ndarray
    phase: np.ndarray
    h_e: np.ndarray
    f_sensor: np.ndarray
    m_sensor: np.ndarray


def write_run_recording(path, config: str, dt_s: float, steps, commands, rows, estimates, verdicts) -> None:
    """``steps``: per step ``(joint_state, wrench_sample, estimate_index, now_ns)``; ``commands``: the step's
    joint vector or None; ``rows``: ``(phase, in_contact, held, h_e, f_sensor, m_sensor)``; ``estimates``
    with their ``verdicts``: the ones taken, in order."""
    from pbvic.telemetry.recording import Recorder

    schema = {cls: cls.json_schema() for cls in (m.ArmState, m.WrenchSample, m.JointCommand, m.Estimate)}
    p = RUN_PREFIX
    with Recorder(path) as rec:
        rec.add_metadata(p + "replay", {"format": IO_FORMAT, "runner": "run", "config": str(config), "dt_s": dt_s})
        for k, ((js, ws, est_i, now_ns), q, row) in enumerate(zip(steps, commands, rows)):
            t = max(js.t_ns, 0)
            rec.write(p + "input/joint", t, m.ArmState(t, max(js.seq, 0), js.status, js.q).to_dict(),
                      schema=schema[m.ArmState], publish_ns=k)
            rec.write(p + "input/wrench", t, m.WrenchSample.from_sample(ws).to_dict(), schema=schema[m.WrenchSample],
                      publish_ns=k)
            rec.write(p + "input/clock", t, {"k": k, "now_ns": int(now_ns)}, schema=RUN_CLOCK, publish_ns=k)
            if est_i >= 0:
                e = estimates[est_i]
                rec.write(p + "input/estimate", t, m.Estimate.from_object_estimate(
                    e, frame_seq=e.seq, verdict=int(verdicts[est_i])).to_dict(), schema=schema[m.Estimate], publish_ns=k)
            if q is not None:
                rec.write(p + "output/command", t, m.JointCommand(t, k, q).to_dict(), schema=schema[m.JointCommand],
                          publish_ns=k)
            phase, in_contact, held, h, f, mo = row
            rec.write(p + "output/control", t, {"k": k, "phase": int(phase), "in_contact": bool(in_contact),
                                                 "held": bool(held), "h_e": list(h), "f_sensor": list(f),
                                                 "m_sensor": list(mo)}, schema=RUN_CONTROL, publish_ns=k)


def read_run_recording(path) -> RunIO:
    """The run's recording at ``path`` (a ``run.mcap``), or a ConfigError naming what is wrong."""
    from mcap.exceptions import McapError

    from pbvic.telemetry.recording import read_messages, recording_metadata
    from pbvic.types import JointState

    path = Path(path)
    try:
        meta = recording_metadata(path).get(RUN_PREFIX + "replay")
        if meta is None or meta.get("runner") != "run":
            raise ConfigError(f"{path}: not a pbvic run recording (no {RUN_PREFIX}replay metadata)")
        check_format(path, meta)
        topics = {}
        for topic, _t, k, msg in read_messages(path):
            if topic.startswith(RUN_PREFIX):
                topics.setdefault(topic[len(RUN_PREFIX):], []).append((k, msg))
    except ConfigError:
        raise
    except (OSError, ValueError, McapError) as exc:
        raise ConfigError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from None
    for v in topics.values():
        v.sort(key=lambda km: km[0])  # the step's index: stamps of a periodic arm may repeat
    states = [m.ArmState.from_dict(x) for _, x in topics.get("input/joint", [])]
    n = len(states)
    joint = [JointState(s.t_ns, s.seq, s.status, s.q) for s in states]
    wrench = [m.WrenchSample.from_dict(x).to_sample() for _, x in topics.get("input/wrench", [])]
    now = [int(x["now_ns"]) for _, x in topics.get("input/clock", [])]
    if not (len(wrench) == len(now) == n):
        raise ConfigError(f"{path}: {n} joint states, {len(wrench)} F/T samples and {len(now)} clock stamps: "
                          "a run recording has one of each per step")
    est_index = [-1] * n
    estimates, verdicts = [], []
    for k, x in topics.get("input/estimate", []):
        e = m.Estimate.from_dict(x)
        est_index[k] = len(estimates)
        estimates.append(e.to_object_estimate())
        verdicts.append(int(e.verdict))
    command = [None] * n
    for k, x in topics.get("output/command", []):
        command[k] = np.asarray(x["q"], dtype=float)
    ctl = [x for _, x in topics.get("output/control", [])]
    vec = lambda key: np.array([x[key] for x in ctl], dtype=float).reshape(-1, 3)  # noqa: E731
    t_ns = np.array([s.t_ns for s in states][:len(ctl)], dtype=np.int64)
    return RunIO(meta.get("config", ""), float(meta.get("dt_s", "0.001")), joint, wrench, now, est_index, estimates,
                 verdicts, command, t_ns, np.array([x["phase"] for x in ctl], dtype=np.int8),
                 vec("h_e"), vec("f_sensor"), vec("m_sensor"))


def check_format(path, meta: dict) -> None:
    """A ConfigError unless the recording's input/output layout is the one this version reads."""
    fmt = meta.get("format", "1")
    if fmt != str(IO_FORMAT):
        raise ConfigError(f"{path}: recording format {fmt}; this pbvic replays format {IO_FORMAT}")
