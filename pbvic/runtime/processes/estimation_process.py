"""The estimation process: frame grabber (or a smart camera's landmark points), landmarks, EKF on the control
rows of each frame's exposure interval; the estimate, stamped with the exposure time, goes out on
``estimator/pose`` (express, real-time priority). It may run on another host: its Zenoh endpoints come from
the command line / config (``--connect``), and its frames and estimates are then put in the robot PC's clock
by the offset it measures (:mod:`pbvic.wire.timebase`; no estimate before the offset is known).

Each frame waits (at most ``rows_wait_s``) until the control stream's rows up to its exposure have arrived,
so the contact rows of a frame are the same as in the lockstep simulation; the first frame (PnP) needs none.
Timing of the task (``timing/estimation``, once a second, and in the final report): lateness = start of
processing − exposure, compute = the step; ``max_consecutive_frames_without_estimate`` counts frames that
came and gave no estimate in a row.

Run by the supervisor as ``python -m pbvic.runtime.processes.estimation_process --config FILE --connect E …`` with the
JSON-lines protocol of :mod:`pbvic.runtime.processes.process_io` (``ready`` once the camera streams, ``final``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time


from pbvic.config import ConfigError
from pbvic.config.deployment import Deployment
from pbvic.runtime.stack.builder import build_estimation_session
from pbvic.wire.bus import Bus
from pbvic.runtime.stack.cell import Cell
from pbvic.devices import build_device, driver_class
from pbvic.runtime.processes.process_io import (CommandReader, emit, open_child_bus, scenario_of, stack_of, stop_on_signals,
                                      timing_message)
from pbvic.runtime.processes.realtime import RealtimeSettings, apply_realtime
from pbvic.runtime.processes.scheduler import Every, LoopStats
from pbvic.wire.timebase import FrameTimes, frame_times_for
from pbvic.types import Status

__all__ = ["EstimationProcess", "main"]

log = logging.getLogger("pbvic.estimation")


class EstimationProcess:
    """``overrides``: per device role, keys that replace the config's (``{"camera": {"source": URL}}``: the
    simulated cell's IP camera), as the control process takes them. ``times``: the frames' stamps in robot
    time (default: this process runs on the robot PC)."""

    def __init__(self, dep: Deployment, bus: Bus, overrides: dict | None = None, times: FrameTimes | None = None):
        self.dep, self.bus = dep, bus
        #: the frames' stamps in robot time (one clock on the robot PC; measured on another host)
        self.times = times if times is not None else frame_times_for(dep, standalone=False)
        self.scn = scenario_of(dep)
        stack = stack_of(dep, self.scn)
        self.cell = Cell.of_deployment(dep, self.scn)
        self.period_s = self.cell.camera_period_s
        cam_cfg = dep.devices.camera.model_copy(update=(overrides or {}).get("camera", {}))
        if cam_cfg.kind == "zenoh":  # images or a smart camera's points, on this process's session
            # a frame that came late is still stamped with its exposure (the EKF places it in its history):
            # STALE only when the stream is gone, else a loaded link (> 2.5 periods) loses every frame
            self.camera = build_device("camera", cam_cfg, robot=dep.robot, session=bus.session,
                                       rate_hz=1.0 / self.period_s, stale_after_s=cam_cfg.lost_after_s,
                                       clock=self.times.camera_clock)
        else:
            self.camera = build_device("camera", cam_cfg, clock=self.times.camera_clock)
        self.session = build_estimation_session(self.cell, stack, bus)
        self.task, self.link = self.session.task, self.session.link
        self.history = self.task.history
        self.realtime: dict = {}
        self.final: dict = {}

    def activate(self) -> None:
        self.times.start(self.bus)
        if hasattr(self.camera, "configure"):
            self.camera.configure()
            self.camera.activate()

    def run(self, stop: threading.Event, rows_wait_s: float = 0.03) -> dict:
        rt = self.dep.realtime
        self.realtime = apply_realtime(RealtimeSettings(priority=rt.estimation_priority,
                                                        cpus=frozenset(rt.estimation_cpus) if rt.estimation_cpus else None,
                                                        freeze_gc=False), thread="estimation")
        session, task, link, cam = self.session, self.task, self.link, self.camera
        stats = LoopStats(self.period_s)
        timing_pub = self.bus.publisher("timing/estimation")
        every = Every(1.0)
        seq, timing_seq = -1, 0
        frames = estimates = 0
        run_without = max_without = 0
        waited_out = 0
        while not stop.is_set():
            fr = cam.wait_for(seq, 0.2)
            if fr.status is not Status.OK or fr.seq == seq or fr.seq < 0:
                continue
            seq = fr.seq
            fr = self.times.to_robot(fr)
            if fr is None:  # the offset to the robot PC's clock is not known yet: no estimate
                continue
            frames += 1
            t_start = self.times.robot_now_ns()
            link.pull_rows()
            if task.ekf.initialized:  # the rows up to the exposure, so a frame's contact rows are complete
                deadline = time.monotonic() + rows_wait_s
                while link.t_rows_ns < fr.t_ns and time.monotonic() < deadline and not stop.is_set():
                    time.sleep(0.0005)
                    link.pull_rows()
                waited_out += link.t_rows_ns < fr.t_ns
            t0 = time.monotonic_ns()
            est = session.step(fr)  # the rows that came meanwhile, the EKF step, the estimate published
            t1 = time.monotonic_ns()
            stats.record(t_start - fr.t_ns, t1 - t0)
            if est is not None:
                estimates += 1
                run_without = 0
            else:
                run_without += 1
                max_without = max(max_without, run_without)
            if every.due(t1):
                timing_seq += 1
                try:
                    timing_pub.put(timing_message("estimation", stats.take_window(), timing_seq,
                                                  self.times.robot_now_ns()).encode())
                except ValueError:
                    pass
        self.final = {
            "timing": {**stats.snapshot(), "max_consecutive_frames_without_estimate": max_without},
            "realtime": self.realtime,
            "frames": frames, "estimates": estimates, "init_failures": int(task.init_failures),
            "init_failure_reason": task.init_failure_reason,
            "frames_skipped": int(task.frames_skipped), "rows_waited_out": waited_out,
            "rows_batches_dropped": link.rows_dropped, "rows_decode_rejected": link.stats.total_rejected,
            "time_base": self.times.report(),
        }
        return self.final

    def close(self) -> None:
        self.times.stop()
        try:
            self.camera.close()
        except Exception as exc:  # noqa: BLE001
            log.warning("closing the camera: %s", exc)


def warm_up(config: str, simulate: str | None, render_camera: bool) -> None:
    """What a start spends before its session opens, done ahead for a spare: the configuration, the cell's
    camera model (a simulation's imports the simulated world), the camera driver's module and the filter's
    compiled kernel (numba's import and the cache's load: seconds on a loaded machine)."""
    from pbvic.config.deployment import load_deployment
    from pbvic.estimation.compiled import load_kernel

    dep = load_deployment(config, simulate, render_camera)
    scn = scenario_of(dep)
    stack_of(dep, scn)
    _ = Cell.of_deployment(dep, scn).camera  # a lazy property: built (and its imports done) now
    driver_class("camera", dep.devices.camera.driver_key())
    load_kernel()  # None: compiled where numba is (and PBVIC_COMPILED is not 0), as the session's filter


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pbvic.runtime.processes.estimation_process")
    ap.add_argument("--config", required=True)
    ap.add_argument("--simulate", default=None, metavar="SCENARIO.toml",
                    help="dry run against this scenario's simulated cell (as the supervisor was told)")
    ap.add_argument("--render-camera", action="store_true", help="the dry run's camera renders (as the supervisor was told)")
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (repeatable)")
    ap.add_argument("--overrides", type=json.loads, default=None, metavar="JSON",
                    help='device keys replacing the config\'s, e.g. {"camera": {"source": "http://127.0.0.1:8080/video.mjpg"}}')
    ap.add_argument("--standalone", action="store_true",
                    help="not a child of pbvic run (pbvic estimate on another host): stop on SIGINT/SIGTERM only")
    ap.add_argument("--standby", action="store_true",
                    help="the supervisor's spare: load everything, say 'standby', start on its 'go' (a restart "
                         "after a crash then takes no import time)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="estimation: %(message)s")
    if a.standalone and a.standby:
        ap.error("--standby: only as a child of pbvic run")
    reader = None if a.standalone else CommandReader()
    stop = threading.Event() if reader is None else reader.stop
    stop_on_signals(stop)
    proc = None
    try:
        if a.standby:
            warm_up(a.config, a.simulate, a.render_camera)
            emit("standby")
            log.info("standby: a spare, ready to take over")
            while not (reader.go.is_set() or stop.is_set()):
                reader.go.wait(0.2)
            if stop.is_set():  # stopped in standby (the reader sets go too at a stop: it wakes every waiter)
                emit("final")
                return 0
        dep, bus, alive = open_child_bus(a.config, a.connect, "estimation", a.simulate, a.render_camera)
        proc = EstimationProcess(dep, bus, a.overrides, frame_times_for(dep, standalone=a.standalone))
        proc.activate()
        emit("ready")
        final = proc.run(stop)
        proc.close()
        alive.close()
        emit("final", **final)
        bus.close()
        return 0
    except ConfigError as exc:
        emit("error", reason=str(exc), kind="config")
        return 2
    except Exception as exc:  # noqa: BLE001 - reported to the supervisor
        log.exception("estimation process failed")
        emit("error", reason=f"{type(exc).__name__}: {exc}")
        return 1
    finally:
        if proc is not None:
            proc.close()


if __name__ == "__main__":
    sys.exit(main())
