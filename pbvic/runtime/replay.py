"""``pbvic replay``: the recorded inputs of a run fed through the controller and the estimator again, and
the largest difference from the recorded outputs.

* A ``pbvic sim`` recording (``recording.mcap``) holds per experiment every tick's raw joint state and F/T
  sample, every frame's landmark points and the scenario (``<prefix>/input/…``, metadata ``<prefix>/replay``).
  Replay builds the cell and the sessions from the scenario exactly as the lockstep runner does and runs the
  same loop — rows to the estimator over a MemoryBus, the estimate back, the control session's step — with
  the recorded samples in place of the simulated devices. The joint commands and the estimates must come out
  bit-exact. A rendered
  run's images are not kept: its estimator is not replayed, the recorded estimates go to the controller at
  the ticks they came.
* A ``pbvic run`` recording (``run.mcap``, the same format under ``run/``): the control process's raw inputs
  and the estimates it took, through the control session again (see :func:`replay_run`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbvic.config import ConfigError, Scenario
from pbvic.wire import messages as m
from pbvic.runtime.processes.run_recording import check_format

__all__ = ["ReplayResult", "replay_recording", "replay_run", "RecordedEstimates"]


class _ReplayClock:
    """The recorded time of the tick being replayed (what the safety supervisor judges ages by)."""

    def __init__(self):
        self.t_ns = 0

    def now_ns(self) -> int:
        return self.t_ns


@dataclass
class ReplayResult:
    prefix: str
    ticks: int
    commands_compared: int
    max_command_diff_rad: float
    estimates_compared: int = 0
    max_estimate_diff_m: float = float("nan")
    max_estimate_diff_quat: float = float("nan")
    estimator_replayed: bool = False
    notes: list = field(default_factory=list)

    @property
    def exact(self) -> bool:
        est_ok = not self.estimator_replayed or (self.max_estimate_diff_m == 0.0 and self.max_estimate_diff_quat == 0.0)
        return self.max_command_diff_rad == 0.0 and est_ok

    def as_dict(self) -> dict:
        return {"prefix": self.prefix, "ticks": self.ticks, "commands_compared": self.commands_compared,
                "max_command_diff_rad": self.max_command_diff_rad, "estimates_compared": self.estimates_compared,
                "max_estimate_diff_m": self.max_estimate_diff_m, "max_estimate_diff_quat": self.max_estimate_diff_quat,
                "estimator_replayed": self.estimator_replayed, "bit_exact": self.exact, "notes": self.notes}


#: camera i's frames (i ≥ 1) in a lockstep recording: input/frame/<i> (camera 0's: input/frame)
_FRAME_I = "input/frame/"


def _read(path: Path):
    from pbvic.telemetry.recording import read_messages, recording_metadata

    meta = recording_metadata(path)
    prefixes = [name[: -len("replay")] for name in meta
                if name.endswith("replay") and meta[name].get("runner") != "run"]
    if not prefixes:
        raise ConfigError(f"{path}: no replayable experiment (a pbvic sim recording of this version has "
                          "<scenario>/<experiment>/input/… topics)")
    data = {p: {"joint": [], "wrench": [], "frame": [], "command": [], "estimate": []} for p in prefixes}
    for topic, _t, _pub, msg in read_messages(path):
        for p in prefixes:
            if not topic.startswith(p):
                continue
            name = topic[len(p):]
            if name in ("input/joint", "input/wrench", "output/command", "output/estimate"):
                data[p][name.split("/", 1)[1]].append(msg)
            elif name == "input/frame":
                data[p]["frame"].append((0, msg))  # (camera, frame)
            elif name.startswith(_FRAME_I) and name[len(_FRAME_I):].isdigit():
                data[p]["frame"].append((int(name[len(_FRAME_I):]), msg))
    return meta, data


def replay_recording(path) -> list[ReplayResult]:
    """Replay every experiment of a ``pbvic sim`` recording, or the run of a ``pbvic run`` one; see the module
    docstring."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: cannot read the recording: no such file")
    from mcap.exceptions import McapError

    from pbvic.runtime.processes.run_recording import RUN_PREFIX
    from pbvic.telemetry.recording import recording_metadata

    try:
        if recording_metadata(path).get(RUN_PREFIX + "replay", {}).get("runner") == "run":
            return [replay_run(path)]
        meta, data = _read(path)
    except ConfigError:
        raise
    except (OSError, ValueError, McapError) as exc:
        raise ConfigError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from None
    for p in data:
        check_format(path, meta[p + "replay"])
    return [_replay_experiment(p, meta[p + "replay"], data[p]) for p in data]


def _replay_experiment(prefix: str, meta: dict, d: dict) -> ReplayResult:
    from pbvic.runtime.stack.builder import build_control_session, build_estimation_session
    from pbvic.wire.bus import MemoryBus
    from pbvic.runtime.stack.cell import Cell
    from pbvic.runtime.lockstep import LOCKSTEP_BATCH_ROWS
    from pbvic.wire.links import ControlLink
    from sim_backend.scenario import build_world
    from pbvic.types import JointState

    scn = Scenario.model_validate(json.loads(meta["scenario"]))
    dt = float(meta["dt_s"])
    images = meta.get("frames_have_images") == "True"
    states = [m.ArmState.from_dict(x) for x in d["joint"]]
    samples = [m.WrenchSample.from_dict(x).to_sample() for x in d["wrench"]]
    joint = [JointState(s.t_ns, s.seq, s.status, s.q) for s in states]
    world, _ = build_world(scn, render=False)  # the estimator's camera and the detector's size, as lockstep
    cell = Cell.of_scenario(scn, world)
    clock = _ReplayClock()
    bus = MemoryBus("replay")
    control = build_control_session(cell, scn, ControlLink(bus, batch_rows=LOCKSTEP_BATCH_ROWS), clock.now_ns)
    estimation = build_estimation_session(cell, scn, bus)
    n_cams = len(scn.camera_list())
    beyond = sorted({i for i, _ in d["frame"] if i >= n_cams})
    if beyond:  # a recording whose frames name a camera its scenario does not have (edited or mixed up)
        raise ConfigError(f"{prefix}{_FRAME_I}{beyond[0]}: frames of camera {beyond[0]}, but the recorded scenario "
                          f"has {n_cams} camera{'s' if n_cams != 1 else ''}")
    frames = {}  # exposure time -> [(camera, frame)], in camera order (lockstep's order at the same instant)
    for i, f in sorted(d["frame"], key=lambda e: e[0]):
        frames.setdefault(f["t_ns"], []).append((i, m.Features.from_dict(f).to_frame()))
    recorded = [m.Estimate.from_dict(e) for e in d["estimate"]]  # in the run's order
    recorded_est = {}  # stamp -> the estimates of that instant (several cameras: one per frame)
    for e in recorded:
        recorded_est.setdefault(e.t_ns, []).append(e)
    new_est, new_cmd = [], []
    control_link, step = control.link, control.step
    for k, js in enumerate(joint):
        clock.t_ns = js.t_ns  # lockstep's clock: the world's time, the samples' stamp
        t = k * dt
        now = frames.get(js.t_ns)
        if now is None and not images and estimation.coast_due(js.t_ns):
            control_link.flush(js.t_ns)
            est_obj = estimation.coast(js.t_ns)
            if est_obj is not None:
                new_est.append(est_obj)
        elif now is not None:
            if images:  # the recorded estimate, with its verdict
                control_link.flush(js.t_ns)
                for est in recorded_est.get(js.t_ns, ()):
                    estimation.link.publish(est.to_object_estimate(), None, est.verdict)
            else:
                for i, frame in now:
                    control_link.flush(frame.t_ns)
                    est_obj = estimation.step(frame, camera=i)
                    if est_obj is not None:
                        new_est.append(est_obj)
        cmd = step(js, samples[k], t)
        if cmd is not None:
            new_cmd.append(cmd.q)
    rec_cmd = np.array([x["q"] for x in d["command"]]) if d["command"] else np.zeros((0, 6))
    new_cmd = np.array(new_cmd) if new_cmd else np.zeros((0, 6))
    n = min(len(rec_cmd), len(new_cmd))
    notes = []
    if len(rec_cmd) != len(new_cmd):
        notes.append(f"{len(new_cmd)} commands replayed against {len(rec_cmd)} recorded")
    res = ReplayResult(prefix.rstrip("/"), len(joint), n,
                       float(np.abs(rec_cmd[:n] - new_cmd[:n]).max()) if n else 0.0)
    if images:
        res.notes = notes + ["rendered frames: the estimator is not replayed (images are not recorded)"]
        return res
    rec_e = sorted(recorded, key=lambda e: e.t_ns)  # (a stable sort: one instant's estimates in their order)
    ne = min(len(rec_e), len(new_est))
    res.estimator_replayed = True
    res.estimates_compared = ne
    if ne:
        res.max_estimate_diff_m = float(max(np.abs(np.asarray(a.p) - b.p).max() for a, b in zip(rec_e, new_est)))
        res.max_estimate_diff_quat = float(max(np.abs(np.asarray(a.q) - b.q).max() for a, b in zip(rec_e, new_est)))
    if len(rec_e) != len(new_est):
        notes.append(f"{len(new_est)} estimates replayed against {len(rec_e)} recorded")
    res.notes = notes
    return res


class RecordedEstimates:
    """A ControlLink's estimate side played back: at step ``k`` the estimate the run took then (or None) and
    its verdict; the rows go nowhere (the estimator is not replayed)."""

    def __init__(self, estimates: list, verdicts: list):
        self.estimates, self.verdicts = estimates, verdicts
        self.k = 0
        self.verdict = None

    def take_estimate(self):
        est = self.estimates[self.k]
        if est is not None:
            self.verdict = self.verdicts[self.k]
        return est

    def append(self, t_ns, p_tip, h_e, in_contact) -> None:
        pass


def replay_run(path) -> ReplayResult:
    """Replay the controller of a ``pbvic run`` from its recording (``run.mcap``, or the run's folder holding
    it): every step's raw joint state and F/T sample, the supervisor's clock and the estimates the control
    session took, at the steps it took them, through the control session built from the run's deployment
    config. The commands must come out bit-exact: the same code on the same inputs (the estimator is not
    replayed: its frames are not kept)."""
    from pbvic.config.deployment import load_deployment
    from pbvic.runtime.stack.builder import build_control_session
    from pbvic.runtime.stack.cell import Cell
    from pbvic.runtime.processes.process_io import scenario_of, stack_of
    from pbvic.runtime.processes.run_recording import read_run_recording
    from pbvic.types import EstimatorVerdict

    path = Path(path)
    file = path / "run.mcap" if path.is_dir() else path
    if not file.is_file():
        what = "folder" if path.is_dir() else "recording"
        raise ConfigError(f"{path}: not a pbvic run {what} (no {file.name}: cannot read it)")
    io = read_run_recording(file)
    dep = load_deployment(io.config)
    scn = scenario_of(dep)
    stack = stack_of(dep, scn)
    clock = _ReplayClock()
    link = RecordedEstimates([io.estimates[i] if i >= 0 else None for i in io.estimate_index],
                             [EstimatorVerdict(io.verdicts[i]) if i >= 0 else None for i in io.estimate_index])
    cell = Cell.of_deployment(dep, scn)
    control = build_control_session(cell, stack, link, clock.now_ns, cell.arm_period_s)
    diffs = []
    for k, js in enumerate(io.joint):
        link.k = k
        clock.t_ns = io.now_ns[k]
        cmd = control.step(js, io.wrench[k])
        rec = io.command[k]
        if (cmd is None) != (rec is None):
            diffs.append(float("inf"))  # one had a command, the other none
        elif cmd is not None:
            diffs.append(float(np.abs(rec - cmd.q).max()))
    res = ReplayResult(str(path), len(io.joint), len(diffs), float(max(diffs)) if diffs else 0.0)
    res.notes = ["the estimator is not replayed from a pbvic run (its frames are not kept)"]
    return res
