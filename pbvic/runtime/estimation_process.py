"""The estimation process: frame grabber (or a smart camera's landmark points), landmarks, EKF on the control
rows of each frame's exposure interval; the estimate, stamped with the exposure time, goes out on
``estimator/pose`` (express, real-time priority). It may run on another host: its Zenoh endpoints come from
the command line / config (``--connect``), and its frames and estimates are then put in the robot PC's clock
by the offset it measures (:mod:`pbvic.runtime.timebase`; no estimate before the offset is known).

Each frame waits (at most ``rows_wait_s``) until the control stream's rows up to its exposure have arrived,
so the contact rows of a frame are the same as in the lockstep simulation; the first frame (PnP) needs none.
Timing of the task (``timing/estimation``, once a second, and in the final report): lateness = start of
processing − exposure, compute = the step; ``max_consecutive_frames_without_estimate`` counts frames that
came and gave no estimate in a row.

Run by the supervisor as ``python -m pbvic.runtime.estimation_process --config FILE --connect E …`` with the
JSON-lines protocol of :mod:`pbvic.runtime.process_io` (``ready`` once the camera streams, ``final``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import numpy as np

from pbvic.config import ConfigError
from pbvic.config.deployment import Deployment
from pbvic.runtime.builder import build_estimation, history_for
from pbvic.runtime.bus import Bus
from pbvic.runtime.devices import build_device
from pbvic.runtime.links import EstimationLink
from pbvic.runtime.messages import DecodeStats, Features
from pbvic.runtime.process_io import (CommandReader, camera_of, emit, object_position_of, open_child_bus, prior_R_of,
                                      scenario_of, shape_of, stack_of, stop_on_signals, timing_message, tool_of)
from pbvic.runtime.realtime import RealtimeSettings, apply_realtime
from pbvic.runtime.scheduler import Every, LoopStats
from pbvic.runtime.timebase import FrameTimes, frame_times_for
from pbvic.types import CameraFrame, Status

__all__ = ["EstimationProcess", "BusFeatureCamera", "main"]

log = logging.getLogger("pbvic.estimation")
FEATURES_KEY = "camera/features"


class BusFeatureCamera:
    """A smart camera's landmark points from ``camera/features`` (the newest frame; older ones it skipped
    are counted by their sequence numbers)."""

    def __init__(self, bus: Bus):
        self._latest = bus.latest(FEATURES_KEY)
        self.stats = DecodeStats()
        self._frame = CameraFrame(-1, -1, Status.LOST)
        self.frames = 0

    def wait_for(self, after_seq: int, timeout_s: float) -> CameraFrame:
        deadline = time.monotonic() + timeout_s
        while True:
            payload = self._latest.take()
            if payload is not None:
                d = Features.decode(payload, self.stats)
                if d.ok:
                    self._frame = d.value.to_frame()
                    self.frames += 1
            if self._frame.seq > after_seq or time.monotonic() >= deadline:
                return self._frame
            time.sleep(0.001)

    def close(self) -> None:
        self._latest.close()


class EstimationProcess:
    def __init__(self, dep: Deployment, bus: Bus, times: FrameTimes | None = None):
        self.dep, self.bus = dep, bus
        #: the frames' stamps in robot time (one clock on the robot PC; measured on another host)
        self.times = times if times is not None else frame_times_for(dep, standalone=False)
        self.scn = scenario_of(dep)
        stack = stack_of(dep, self.scn)
        self.period_s = (dep.camera.period_ms if dep.camera is not None else self.scn.camera.period_ms) * 1e-3
        camera_model = camera_of(dep, self.scn)
        cam_cfg = dep.devices.camera
        if cam_cfg.kind == "zenoh" and getattr(cam_cfg, "payload", "image") == "features":
            self.camera = BusFeatureCamera(bus)
        elif cam_cfg.kind == "zenoh":
            self.camera = build_device("camera", cam_cfg, robot=dep.robot, session=bus.session,
                                       rate_hz=1.0 / self.period_s, clock=self.times.camera_clock)
        else:
            self.camera = build_device("camera", cam_cfg, clock=self.times.camera_clock)
        self.history = history_for(self.period_s)
        shape = shape_of(dep, self.scn)
        dist = float(np.linalg.norm(object_position_of(dep, self.scn) - camera_model.p_base_cam))
        self.task = build_estimation(stack, camera_model, shape, self.history, self.period_s, tool_of(dep),
                                     prior_R_base_obj=prior_R_of(dep, self.scn), object_distance_m=dist)
        self.link = EstimationLink(bus, self.history)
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
        task, link, cam = self.task, self.link, self.camera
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
            est = task.step(fr)
            t1 = time.monotonic_ns()
            stats.record(t_start - fr.t_ns, t1 - t0)
            if est is not None:
                link.publish(est, task.last_report, task.health.verdict)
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pbvic.runtime.estimation_process")
    ap.add_argument("--config", required=True)
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (repeatable)")
    ap.add_argument("--standalone", action="store_true",
                    help="not a child of pbvic run (pbvic estimate on another host): stop on SIGINT/SIGTERM only")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="estimation: %(message)s")
    stop = threading.Event() if a.standalone else CommandReader().stop
    stop_on_signals(stop)
    proc = None
    try:
        dep, bus, alive = open_child_bus(a.config, a.connect, "estimation")
        proc = EstimationProcess(dep, bus, frame_times_for(dep, standalone=a.standalone))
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
