"""The raw inputs and outputs of a ``pbvic run`` as the versioned MCAP that ``pbvic sim`` writes
(``run.mcap`` in the run's folder): what ``pbvic replay`` runs again and what the run's report is made of.

Under the prefix ``run/``, as a ``pbvic sim`` experiment under ``<scenario>/<experiment>/``:

* metadata ``run/replay``: ``format`` (:data:`IO_FORMAT`), ``runner = "run"``, ``config`` (the deployment
  file, absolute), ``dt_s``;
* ``input/joint`` (``pbvic.ArmState``) and ``input/wrench`` (``pbvic.WrenchSample``): every step's samples;
* ``input/estimate`` (``pbvic.Estimate``, with its verdict): the estimates the control session took;
* ``output/command`` (``pbvic.JointCommand``): the command of every step that had one;
* ``output/step`` (``pbvic.run.Step``): the time the safety supervisor judged the step by (an input of the
  replay) and the step's phase, contact, hold and measured wrench (for the report and its figure).

Every per-step message has log time = the arm state's stamp and publish time = the step's index (stamps of a
periodic arm may repeat: the index orders them).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pbvic.config import ConfigError
from pbvic.control.planner import PHASES as PLANNER_PHASES
from pbvic.wire import messages as m
from pbvic.telemetry.topics import vec_schema

__all__ = ["IO_FORMAT", "RUN_PREFIX", "RUN_STEP", "PHASE_CODE", "StepLog", "RunIO",
           "write_run_recording", "read_run_recording", "read_run_steps", "check_format"]

#: the layout of the replayable input/output topics (``pbvic sim`` and ``pbvic run`` alike); a recording
#: without one is of the first layout
IO_FORMAT = 1
RUN_PREFIX = "run/"

RUN_STEP = {
    "title": "pbvic.run.Step",
    "description": "one control step of a pbvic run as the controller saw it (log time: the arm state's stamp)",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "now_ns": {"type": "integer", "description": "the clock the safety supervisor judged the step by [ns]"},
        "phase": {"type": "integer", "description": "index in ('init',) + the planner's phases"},
        "in_contact": {"type": "boolean"},
        "held": {"type": "boolean"},
        "h_e": vec_schema(3, "contact force, base frame [N]"),
        "f_sensor": vec_schema(3, "force in the sensor frame, tared and gravity-compensated [N]"),
        "m_sensor": vec_schema(3, "moment in the sensor frame, tared and gravity-compensated [N·m]"),
    },
    "required": ["k", "now_ns", "phase", "in_contact", "held", "h_e", "f_sensor", "m_sensor"],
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
        """The step a :class:`~pbvic.runtime.stack.session.ControlSession` has just made."""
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
        write = rec.write
        for k, ((js, ws, est_i, now_ns), q, row) in enumerate(zip(steps, commands, rows)):
            t = max(js.t_ns, 0)
            write(p + "input/joint", t, m.ArmState(t, max(js.seq, 0), js.status, js.q).to_dict(),
                  schema=schema[m.ArmState], publish_ns=k, plain=True)
            write(p + "input/wrench", t, m.WrenchSample.from_sample(ws).to_dict(), schema=schema[m.WrenchSample],
                  publish_ns=k, plain=True)
            if est_i >= 0:
                e = estimates[est_i]
                msg = m.Estimate.from_object_estimate(e, frame_seq=e.seq, verdict=int(verdicts[est_i])).to_dict()
                write(p + "input/estimate", t, msg, schema=schema[m.Estimate], publish_ns=k, plain=True)
            if q is not None:
                write(p + "output/command", t, m.JointCommand(t, k, q).to_dict(), schema=schema[m.JointCommand],
                      publish_ns=k, plain=True)
            phase, in_contact, held, h, f, mo = row
            write(p + "output/step", t, {"k": k, "now_ns": int(now_ns), "phase": int(phase),
                                         "in_contact": bool(in_contact), "held": bool(held), "h_e": [*map(float, h)],
                                         "f_sensor": [*map(float, f)], "m_sensor": [*map(float, mo)]},
                  schema=RUN_STEP, publish_ns=k, plain=True)


def _topics(path: Path, names) -> dict:
    """``{name: [(step index, log time, message)]}`` of the run's topics ``names``, in the order written (one per step,
    the step's order: no log-time sort needed, and stamps of a periodic arm may repeat)."""
    import json

    from mcap.reader import make_reader

    out = {n: [] for n in names}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(
                topics=[RUN_PREFIX + n for n in names], log_time_order=False):
            out[channel.topic[len(RUN_PREFIX):]].append((message.publish_time, message.log_time,
                                                          json.loads(message.data)))
    for v in out.values():
        v.sort(key=lambda km: km[0])
    return out


def _metadata(path: Path) -> dict:
    from pbvic.telemetry.recording import recording_metadata

    meta = recording_metadata(path).get(RUN_PREFIX + "replay")
    if meta is None or meta.get("runner") != "run":
        raise ConfigError(f"{path}: not a pbvic run recording (no {RUN_PREFIX}replay metadata)")
    check_format(path, meta)
    return meta


def _readable(fn):
    """``fn(path)`` with an unreadable file a ConfigError naming it."""
    from mcap.exceptions import McapError

    def wrapped(path):
        path = Path(path)
        try:
            return fn(path)
        except ConfigError:
            raise
        except (OSError, ValueError, KeyError, McapError) as exc:
            raise ConfigError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from None

    wrapped.__doc__ = fn.__doc__
    return wrapped


@_readable
def read_run_steps(path) -> tuple:
    """``(t_ns, phase, h_e, f_sensor, m_sensor)`` of every step (what the run's report needs), read alone."""
    _metadata(path)
    rows = _topics(path, ("output/step",))["output/step"]
    return _step_arrays([x for _, _, x in rows], np.array([t for _, t, _ in rows], dtype=np.int64))


def _step_arrays(ctl, t_ns):
    vec = lambda key: np.array([x[key] for x in ctl], dtype=float).reshape(-1, 3)  # noqa: E731
    return t_ns, np.array([x["phase"] for x in ctl], dtype=np.int8), vec("h_e"), vec("f_sensor"), vec("m_sensor")


@_readable
def read_run_recording(path) -> RunIO:
    """The run's recording at ``path`` (a ``run.mcap``), or a ConfigError naming what is wrong."""
    from pbvic.types import JointState

    meta = _metadata(path)
    topics = _topics(path, ("input/joint", "input/wrench", "input/estimate", "output/command", "output/step"))
    states = [m.ArmState.from_dict(x) for _, _, x in topics["input/joint"]]
    n = len(states)
    joint = [JointState(s.t_ns, s.seq, s.status, s.q) for s in states]
    wrench = [m.WrenchSample.from_dict(x).to_sample() for _, _, x in topics["input/wrench"]]
    ctl = [x for _, _, x in topics["output/step"]]
    if not (len(wrench) == len(ctl) == n):
        raise ConfigError(f"{path}: {n} joint states, {len(wrench)} F/T samples and {len(ctl)} steps: a run "
                          "recording has one of each per step")
    est_index = [-1] * n
    estimates, verdicts = [], []
    for k, _, x in topics["input/estimate"]:
        e = m.Estimate.from_dict(x)
        est_index[k] = len(estimates)
        estimates.append(e.to_object_estimate())
        verdicts.append(int(e.verdict))
    command = [None] * n
    for k, _, x in topics["output/command"]:
        command[k] = np.asarray(x["q"], dtype=float)
    t_ns, phase, h, f, mo = _step_arrays(ctl, np.array([s.t_ns for s in states], dtype=np.int64))
    return RunIO(meta.get("config", ""), float(meta.get("dt_s", "0.001")), joint, wrench,
                 [int(x["now_ns"]) for x in ctl], est_index, estimates, verdicts, command, t_ns, phase, h, f, mo)


def check_format(path, meta: dict) -> None:
    """A ConfigError unless the recording's input/output layout is the one this version reads."""
    fmt = meta.get("format", "1")
    if fmt != str(IO_FORMAT):
        raise ConfigError(f"{path}: recording format {fmt}; this pbvic replays format {IO_FORMAT}")
