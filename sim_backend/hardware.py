"""The simulation as hardware: the MuJoCo world in wall-clock time, serving the real wire protocols on loopback.

``SimHardware`` runs a :class:`sim_backend.world.SimWorld` built exactly as the lockstep runner builds it
(``sim_backend.scenario``: the same world and start pose) and makes it look like the cell's devices:

* **Arm = a Comau C4G Open controller** (PROTOCOLS.md §3.1): the UDP client and clock master of the real
  :class:`drivers.c4g.C4GArm` driver. :class:`WorldC4G` subclasses the loopback emulator
  :class:`drivers.emulators.c4g_emulator.C4GEmulator` (its handshake, init packet with TxRate / coupling,
  cyclic packets, reply validation and late / missing reply accounting are reused unchanged) and replaces
  its first-order servo by the world: every cycle the last accepted mode-4 targets (motor gear rotations →
  joint angles with the announced transmission) become the :class:`sim_backend.servo.JointServo` set-point,
  the world steps 1 ms, and the packet carries the simulated joint positions as motor rotations.
  The schedule is the emulator's absolute-deadline loop; the wait before each send is ``select`` until
  ``spin_us`` before the deadline and a busy spin (non-blocking receive) for the rest. Lateness of every
  send against the absolute schedule is measured (``late_cycles``: > ``late_threshold_us``); when the loop
  falls more than 2 ms (and at least one cycle) behind (this process stalled) it resynchronises
  (``skipped_cycles`` counts the lost time) instead of stepping the missed cycles back to back. Simulated time
  advances one step per cycle sent, so it pauses with a stall and lags the wall clock by the skipped cycles only.
* **Arm = a KUKA RSI controller** (PROTOCOLS.md §3.2), the other choice (``--arm rsi``): :class:`WorldRSI`
  subclasses :class:`drivers.emulators.rsi_emulator.RSIEmulator` the same way (its ``<Rob>`` packets, IPOC,
  reply validation, AXISCORR clamping, late-packet counter and timeout are reused): every 4 ms the set-point
  start + AK goes to the world's servo, the world steps 4 × 1 ms, and AIPos carries the simulated axes.
* **F/T = an ATI Net F/T**: :class:`drivers.emulators.netft_emulator.NetFTEmulator` (RDT stream at 1 kHz,
  bias command, the calibration XML over HTTP) with its wrench source fed by the world after every step:
  the F/T site reading with :class:`sim_backend.devices.SimForceTorque`'s sign (the wrench the tool side
  applies to the sensor: at rest the tool's weight) plus the scenario's bias and Gaussian noise
  (saturation is not modelled here; the counts carry the value).
* **F/T = an ATI Net CANbus F/T**, the other choice (``--ft can_ft``):
  :class:`drivers.emulators.can_ft_emulator.CanFTEmulator` on a python-can ``virtual`` bus of this process,
  served over loopback TCP by a socketcand server (:mod:`drivers.emulators.socketcand_server`, channel
  ``can0``): the driver uses python-can's ``socketcand`` interface, as it would against socketcand on the
  robot's CAN adapter. Its wrench source is the same world reading.
* **Camera = a Zenoh camera node**: frames published with :class:`drivers.zenoh_frames.FramePublisher` on
  ``pbvic/<robot>/camera/frame`` every ``period_ms`` (38 ms, 26 Hz) of simulated time, rendered 640×480
  grey by :meth:`sim_backend.devices.SimCamera._render` (scheduled occlusions and dropouts of the scenario
  apply). Rendering (6–15 ms with Mesa's software EGL) runs in a separate *camera worker process*
  (own GIL, ``nice`` +5, ``LP_NUM_THREADS=1``): at each exposure the physics loop sends a ~100-byte state
  snapshot over a pipe; the worker renders the newest snapshot (older ones are dropped and counted) and
  stamps the frame with the wall-clock time of its exposure cycle (``time.monotonic_ns``, the clock the C4G
  driver stamps its states with), so the estimator's history windows line up. ``render=False`` turns the
  camera off; ``camera_features=True`` makes it a smart camera that sends the feature-level camera's
  landmark points (``Features`` messages on ``pbvic/<robot>/camera/features``) instead of images;
  ``camera_mjpeg=True`` makes it an IP camera instead: the rendered frames as an MJPEG-over-HTTP stream
  (:class:`drivers.emulators.mjpeg_camera.MjpegCamera`, served by the camera worker on 127.0.0.1) that an
  OpenCV ``VideoCapture`` opens live; its URL is ``camera_url`` in the ready line. Such a stream carries no
  exposure stamps: the grabber stamps a frame at its arrival minus its configured ``latency_s``.

Ground truth: every ``truth_period_ms`` the contact force on the tip (base frame) and the penetration depth
are recorded with the cycle's wall-clock stamp and returned in the final report (``truth``).

Command line (prints one JSON line ``{"event": "ready", ...}`` with the ports, then
``{"event": "final", ...}`` with the counters; a line ``stop`` on stdin stops it early)::

    python -m sim_backend.hardware --arm-port P [--arm c4g|rsi] [--ft netft|can_ft] [--seconds S (<= 600)]
                                   [--scenario FILE.toml] [--no-render] [--zenoh-port Z] [--robot NAME]
                                   [--rt-priority N] [--strict] [--rsi-period-s S] [--rsi-corr-deg LO HI]
                                   [--camera-features | --camera-mjpeg [--mjpeg-port M]]

``--rt-priority N`` puts the 1 ms loop and the RDT sender under ``SCHED_FIFO`` where permitted (measured
here: late cycles ~1 % → ~0.1 %, p99 lateness ~1.3 ms → ~30 µs); ``--strict`` makes the emulated controller
leave open mode at the first reply later than 2 ms, like the real C4G (default: count and go on).

The Net F/T emulator binds ephemeral RDT / HTTP ports (reported in the ready line; ``--netft-port`` only
accepts 0). Programmatic: :func:`start_hardware_process` (a subprocess; returns a :class:`HardwareProcess`
with ``info`` and ``stop() -> final counters``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from drivers.emulators.c4g_emulator import C4GEmulator
from drivers.emulators.rsi_emulator import RSIEmulator

__all__ = ["SimHardware", "WorldC4G", "WorldRSI", "ARM_KINDS", "FT_KINDS", "CAN_CHANNEL", "HardwareProcess",
           "start_hardware_process", "build_world", "set_fifo", "main"]

_SNAP_HDR = struct.Struct("<qqd")  # seq, exposure t_ns (wall clock), simulated time [s]


# ------------------------------------------------------------------------------------------------ real time
def set_fifo(priority: int, tid: int = 0) -> str:
    """``SCHED_FIFO`` at ``priority`` for the thread ``tid`` (0: the calling thread); 0 restores
    ``SCHED_OTHER``. Returns ``"ok"`` or why not (never raises: log and go on where not permitted)."""
    try:
        if priority > 0:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
        else:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        return "ok"
    except (OSError, AttributeError, ValueError) as exc:
        return f"not permitted: {exc}"


# ------------------------------------------------------------------------------------------------ world
def _load_scenario(scenario):
    from pbvic.config import Scenario, load_scenario, parse_scenario

    if scenario is None:
        return Scenario()
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, dict):
        return parse_scenario(scenario)
    return load_scenario(scenario)


def build_world(scn, render: bool = True):
    """The world of ``scn`` at the start pose, exactly as the lockstep runner builds it
    (``sim_backend.scenario.build_world``). Returns ``(world, q_home)``."""
    from sim_backend.scenario import build_world as build

    return build(scn, render)


# ------------------------------------------------------------------------------------------------ arms
class _WorldSchedule:
    """What both simulated controllers add to their emulator: the wait before each send (``select`` until
    ``spin_us`` before the deadline, then a busy spin on a non-blocking receive), the lateness of every
    send against the absolute schedule (``late_cycles``, ``skipped_cycles`` when the base resynchronised), and
    a resynchronisation as soon as the loop is more than ``CATCH_UP_S`` (at least one cycle) behind.

    A stall of this process (the shared machine's load) is a simulation artefact: a real controller does not
    stall. So simulated time pauses with it: the cycles it cost are skipped, never stepped back to back to
    catch up with the wall clock. (A catch-up burst ran the world several cycles ahead of the driver, which can
    answer a state only after it arrives: at contact onset a 20 ms stall made the F/T jump 13 N -> 134 N within
    one cycle.) Lateness within ``CATCH_UP_S`` is the loop's jitter, not a stall: it is caught up, so the
    stream keeps its rate. (Resynchronising on any lateness over one 1 ms cycle halved the C4G cell's rate on a
    loaded machine: 523 Hz in CI.) The emulator's default, resynchronising only beyond 5 cycles, is for its own
    fault plans."""

    #: the most simulated time a catch-up may step back to back (C4G: 2 cycles; RSI: its one 4 ms cycle)
    CATCH_UP_S = 0.002

    @property
    def resync_after_periods(self) -> float:
        return max(1.0, self.CATCH_UP_S / self.period_s)

    def _init_schedule(self, hardware: "SimHardware", spin_us: float, late_threshold_us: float) -> None:
        self.hw = hardware
        self.spin_ns = int(spin_us * 1e3)
        self.late_ns = int(late_threshold_us * 1e3)
        self.period_ns = int(round(self.period_s * 1e9))
        self.steps_per_cycle = max(1, int(round(self.period_s / hardware.world.m.opt.timestep)))
        self._t0 = None
        self._k0 = 0
        self._overruns_seen = 0
        self._lateness = np.zeros(1 << 16, dtype=np.int64)
        self._n_lat = 0
        self.stats.update(late_cycles=0, skipped_cycles=0, max_lateness_us=0.0, cycle_work_us_max=0.0)

    def pump(self, until_ns: int) -> None:
        super().pump(until_ns - self.spin_ns)
        sock, buf = self.sock, self._rbuf
        while time.monotonic_ns() < until_ns:
            try:
                n, _ = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                return
            self._handle_reply(memoryview(buf)[:n], time.monotonic_ns())

    def _schedule(self, k: int) -> int:
        """Account cycle ``k``'s lateness; returns the send time (monotonic ns)."""
        now = time.monotonic_ns()
        st = self.stats
        if self._t0 is None:
            self._t0, self._k0 = now, k
        lateness = now - (self._t0 + (k - self._k0) * self.period_ns)  # against the schedule so far
        if st["overruns"] != self._overruns_seen:  # the base resynchronised its schedule: this send is late
            self._overruns_seen = st["overruns"]
            st["skipped_cycles"] += max(0, lateness // self.period_ns)
            self._t0, self._k0 = now, k
        if lateness > self.late_ns:
            st["late_cycles"] += 1
        if lateness > st["max_lateness_us"] * 1e3:
            st["max_lateness_us"] = lateness / 1e3
        self._lateness[self._n_lat % self._lateness.size] = lateness
        self._n_lat += 1
        return now

    def _work_done(self, t_ph: float) -> None:
        dt = (time.perf_counter() - t_ph) * 1e6
        if dt > self.stats["cycle_work_us_max"]:
            self.stats["cycle_work_us_max"] = dt

    def lateness_percentiles_us(self) -> dict:
        from pbvic.stats import percentiles

        return percentiles(self._lateness[:min(self._n_lat, self._lateness.size)], (50, 99, 99.9), scale=1e-3,
                           with_max=True, with_n=False)


class WorldC4G(_WorldSchedule, C4GEmulator):
    """The C4G emulator with the MuJoCo world as its servo and mechanics (see the module docstring)."""

    def __init__(self, port: int, hardware: "SimHardware", spin_us: float = 150.0,
                 late_threshold_us: float = 500.0, **kw):
        kw.setdefault("record_truth", False)
        super().__init__(port, q0=[float(x) for x in hardware.world.q()], tau_s=1e-3, **kw)
        self.alpha = 1.0  # the base's servo line becomes "q = q_target": fed with the world's q below
        self._init_schedule(hardware, spin_us, late_threshold_us)

    def new_stream(self) -> None:
        super().new_stream()
        self._t0 = None

    def build(self, k: int):
        now = self._schedule(k)
        # the world is the servo: set-point = the last accepted mode-4 targets (joint space)
        t_ph = time.perf_counter()
        target = self.q_target
        self.hw.step_world(target, self.steps_per_cycle, now)
        q = self.hw.world.d.qpos[self.hw.world.qpos_slice].tolist()
        self.q_target = q  # with alpha = 1 the base's servo line sets self.q = q (and qd by difference)
        try:
            out = super().build(k)
        finally:
            self.q_target = target
        self._work_done(t_ph)
        return out


class WorldRSI(_WorldSchedule, RSIEmulator):
    """The KUKA RSI emulator with the MuJoCo world as its servo: every ``period_s`` (4 ms) the set-point
    start + AK (the last accepted, AXISCORR-clamped corrections, degrees) goes to the world's joint servo,
    the world steps ``period_s`` (4 × 1 ms), and the ``<Rob>`` packet carries the simulated axes as AIPos.
    ASPos (the RSI start pose) is the world's start pose. Late packets are counted (RSI's Delay); like the
    C4G cell's open mode, RSI stops on them only when ``strict``: then at the real default, 100 *consecutive*
    late packets (whether the real counter resets after a good reply is [UNVERIFIED]); otherwise a stall of
    the shared machine is counted and the stream goes on."""

    def __init__(self, port: int, hardware: "SimHardware", spin_us: float = 150.0,
                 late_threshold_us: float = 500.0, rsi_on: threading.Event | None = None, strict: bool = False,
                 **kw):
        kw.setdefault("record_truth", False)
        kw.setdefault("timeout_mode", "consecutive")
        kw.setdefault("timeout", 100 if strict else 1 << 62)
        #: the KRL program reaches RSI_ON (the stream starts) when this is set; None: at once
        self.rsi_on = rsi_on
        start = [math.degrees(float(x)) for x in hardware.world.q()]
        super().__init__(port, start_deg=start, **kw)
        self.alpha = 1.0  # the base's servo line becomes "q = start + ak": fed with the world's q below
        self._init_schedule(hardware, spin_us, late_threshold_us)

    def handshake(self, t_end: float) -> bool:
        """RSI has none: the program reaches RSI_ON (an operator starts it once the robot PC listens)."""
        while self.rsi_on is not None and not self.rsi_on.wait(0.05):
            if self._stop_flag or time.monotonic() >= t_end:
                return False
        return True

    def build(self, k: int):
        now = self._schedule(k)
        t_ph = time.perf_counter()
        ak = self.ak
        target = np.radians([s + a for s, a in zip(self.start, ak)])
        self.hw.step_world(target, self.steps_per_cycle, now)
        q_deg = np.degrees(self.hw.world.d.qpos[self.hw.world.qpos_slice])
        self.ak = [float(x) - s for x, s in zip(q_deg, self.start)]  # with alpha = 1: AIPos = the world's axes
        try:
            out = super().build(k)
        finally:
            self.ak = ak
        self._work_done(t_ph)
        return out


ARM_KINDS = ("c4g", "rsi")
FT_KINDS = ("netft", "can_ft")
#: the name the cell's socketcand server gives its CAN bus (what a client opens)
CAN_CHANNEL = "can0"


# ------------------------------------------------------------------------------------------------ camera
class _FeaturePublisher:
    """A smart camera's output: ``Features`` messages over Zenoh, listening on ``endpoint``."""

    def __init__(self, robot: str, endpoint: str, connect: tuple = ()):
        from pbvic.wire.bus import ZenohBus

        from pbvic.wire.zenoh_config import credentials_from_env

        # a deployment's router may check who connects: present the identity its supervisor gave this process
        self.bus = ZenohBus(robot, listen=[endpoint], connect=list(connect), **credentials_from_env())
        self._pub = self.bus.publisher("camera/features", realtime=True, express=True)
        self.shm_active, self.shm_reason = False, "features"
        self.stats = {"published": 0}

    def publish(self, points, t_ns: int, seq: int) -> bool:
        from pbvic.wire.messages import Features
        from pbvic.types import Status

        self._pub.put(Features(int(t_ns), int(seq), Status.OK, np.asarray(points, dtype=float)).encode())
        self.stats["published"] += 1
        return True

    def close(self) -> None:
        self.bus.close()


def _camera_worker(conn, out, world_cfg, q_home, endpoint: str, robot: str, features: bool = False,
                   connect: tuple = (), mjpeg_port: int | None = None) -> None:
    """Camera process: render the newest snapshot (from ``conn``), publish it over Zenoh; status to ``out``.
    ``features``: a smart camera instead — the feature-level camera's landmark points (true projections plus
    pixel noise, occlusions applied) as ``Features`` messages on ``pbvic/<robot>/camera/features``.
    ``mjpeg_port``: an IP camera instead — the rendered frames as an MJPEG stream on 127.0.0.1 (0: a free port)."""
    try:
        os.nice(5)
    except OSError:
        pass
    stats = {"frames": 0, "dropped_snapshots": 0, "render_s": 0.0, "render_max_s": 0.0, "publish_failed": 0,
             "dropouts": 0, "error": None}
    pub = None
    try:
        import mujoco

        from drivers.zenoh_frames import FramePublisher, zenoh_config
        from sim_backend.devices import SimCamera, in_intervals
        from sim_backend.world import SimWorld

        world = SimWorld(world_cfg)
        world.reset(np.asarray(q_home))
        cam = SimCamera(world, world_cfg.cam)
        if features:
            pub = _FeaturePublisher(robot, endpoint, connect)
        elif mjpeg_port is not None:
            from drivers.emulators.mjpeg_camera import MjpegCamera

            pub = MjpegCamera(port=mjpeg_port, quality=95).start()
            # a live camera streams from power-on: the start pose as frame 0, so a client can open the stream
            # (FFmpeg probes its first frame) before the arm's controller starts the world's clock
            pub.publish(cam.render_now(), time.monotonic_ns(), 0)
        else:
            cam.render_now()  # creates the renderer (EGL context in this process) and warms it up
            from pbvic.wire.zenoh_config import credentials_from_env

            pub = FramePublisher(robot, config=zenoh_config(listen=[endpoint], connect=list(connect),
                                                            **credentials_from_env()))
        m, d = world.m, world.d
        nq = m.nq
        out.send(("ready", {"shm": pub.shm_active, "shm_reason": pub.shm_reason, "url": getattr(pub, "url", None)}))
        while True:
            try:
                msg = conn.recv_bytes()
            except EOFError:
                break
            while conn.poll(0):  # render the newest exposure only
                try:
                    nxt = conn.recv_bytes()
                except EOFError:
                    break
                stats["dropped_snapshots"] += 1
                msg = nxt
            if not msg:
                break
            seq, t_ns, t_sim = _SNAP_HDR.unpack_from(msg, 0)
            arr = np.frombuffer(msg, dtype=np.float64, offset=_SNAP_HDR.size)
            d.qpos[:] = arr[:nq]
            d.mocap_pos[:] = arr[nq:nq + 3 * m.nmocap].reshape(-1, 3)
            d.mocap_quat[:] = arr[nq + 3 * m.nmocap:nq + 7 * m.nmocap].reshape(-1, 4)
            if world_cfg.cam.dropouts and in_intervals(t_sim, world_cfg.cam.dropouts):
                stats["dropouts"] += 1
                continue
            mujoco.mj_kinematics(m, d)
            t0 = time.perf_counter()
            hidden = cam.hidden_landmarks(t_sim) if world_cfg.cam.occlusions else set()
            img = cam.feature_points(hidden) if features else cam._render(hidden)
            dt = time.perf_counter() - t0
            stats["render_s"] += dt
            stats["render_max_s"] = max(stats["render_max_s"], dt)
            if pub.publish(img, int(t_ns), int(seq)):
                stats["frames"] += 1
            else:
                stats["publish_failed"] += 1
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        stats["error"] = repr(exc)
        try:
            out.send(("error", repr(exc)))
        except Exception:  # noqa: BLE001
            pass
    finally:
        if pub is not None:
            stats.update({f"pub_{k}": int(v) for k, v in pub.stats.items()})
            pub.close()
        try:
            out.send(("final", stats))
        except Exception:  # noqa: BLE001
            pass


# ------------------------------------------------------------------------------------------------ hardware
class SimHardware:
    """The world as the cell's hardware (in this process). ``start()`` → ports; ``run()`` blocks until the
    arm's stream ends (``seconds``, ``stop()``, the driver's exit) and returns the final counters.

    ``arm``: ``"c4g"`` (:class:`WorldC4G`) or ``"rsi"`` (:class:`WorldRSI`, ``rsi_kw`` its emulator's
    settings: ``period_s``, ``corr_lower_deg`` / ``corr_upper_deg``, ``sen_type``, ``timeout``), calling the
    driver on ``arm_port``; ``ft``: ``"netft"`` or ``"can_ft"`` (the CAN F/T emulator on a ``virtual`` bus
    of this process, served over loopback TCP by :class:`drivers.emulators.socketcand_server.SocketcandServer`
    as channel ``can0``)."""

    def __init__(self, arm_port: int, scenario=None, seconds: float = 30.0, render: bool = True,
                 robot: str = "sim", zenoh_port: int = 0, spin_us: float = 150.0, late_threshold_us: float = 500.0,
                 truth_period_ms: int = 10, host: str = "127.0.0.1", rt_priority: int = 0, strict: bool = False,
                 c4g_kw: dict | None = None, camera_features: bool = False, zenoh_connect: tuple = (),
                 camera_mjpeg: bool = False, mjpeg_port: int = 0, arm: str = "c4g", ft: str = "netft",
                 rsi_kw: dict | None = None, rsi_wait_on: bool = False):
        from drivers.udp_cyclic import check_loopback

        check_loopback(host)
        if arm not in ARM_KINDS:
            raise ValueError(f"arm: expected one of {ARM_KINDS}, got {arm!r}")
        if ft not in FT_KINDS:
            raise ValueError(f"ft: expected one of {FT_KINDS}, got {ft!r}")
        self.arm_kind, self.ft_kind = arm, ft
        self.rsi_kw = dict(rsi_kw or {})
        #: with rsi_wait_on the RSI stream starts at rsi_start() (the supervisor's "the driver now listens")
        self.rsi_on = threading.Event() if rsi_wait_on else None
        if arm == "rsi":
            self.rsi_kw.update(rsi_on=self.rsi_on, strict=bool(strict))
        self.host = host
        self.scn = _load_scenario(scenario)
        if len(self.scn.camera_list()) > 1:
            # the lockstep simulation (pbvic sim) runs several cameras; this cell streams one camera node
            raise ValueError(f"scenario {self.scn.name!r}: {len(self.scn.camera_list())} cameras; the simulated "
                             "cell's hardware process streams one camera so far (run it with pbvic sim, or keep "
                             "one [[cameras]] entry)")
        self.render = bool(render and self.scn.camera.render) and not camera_features
        #: the camera node sends the feature-level camera's landmark points instead of images (a smart camera)
        self.camera_features = bool(camera_features)
        if camera_features and camera_mjpeg:
            raise ValueError("the camera is a smart camera (features) or an IP camera (MJPEG), not both")
        #: the rendered frames go out as an MJPEG-over-HTTP stream on this port (0: free) instead of over Zenoh
        self.mjpeg_port = int(mjpeg_port) if camera_mjpeg else None
        self.world, self.q_home = build_world(self.scn, self.render)
        w = self.world
        self.arm_port = int(arm_port)
        self.seconds = float(seconds)
        self.robot = robot
        self.zenoh_port = int(zenoh_port)
        #: Zenoh endpoints the camera node also connects to (a deployment's router: its processes then get the
        #: frames through the router, as from a camera on the cell's network)
        self.zenoh_connect = tuple(zenoh_connect)
        self.spin_us, self.late_threshold_us = spin_us, late_threshold_us
        # F/T reading (SimForceTorque's sign and noise model)
        ft = w.cfg.ft
        self._fa = w.ft_force_adr
        self._ft_bias = np.concatenate([np.asarray(ft.bias_force, float), np.asarray(ft.bias_torque, float)])
        self._ft_sig = np.concatenate([np.broadcast_to(np.asarray(ft.noise_force_std, float), (3,)),
                                       np.broadcast_to(np.asarray(ft.noise_torque_std, float), (3,))])
        self._ft_noisy = bool(np.any(self._ft_sig > 0))
        self._rng = np.random.default_rng(ft.seed)
        self._noise = self._rng.standard_normal((4096, 6)) * self._ft_sig
        self._noise_i = 0
        self._wrench = tuple(self._ft_reading())
        # camera exposures every period_ms of simulated time
        self.cam_period_steps = max(1, int(round(w.cfg.cam.period_s / w.m.opt.timestep)))
        self._cam_conn = None
        self._cam_proc = None
        self._cam_seq = 0
        self.snapshots_sent = 0
        self.snapshots_blocked = 0
        self._cam_status = None
        self.truth_every = max(1, int(truth_period_ms))
        self.truth: list = []
        self.netft = None
        self.can_ft = self.socketcand = None
        self.arm = None
        self.info: dict = {}
        self._stop_requested = False
        self.rt_priority = int(rt_priority)
        self.realtime: dict = {}
        # strict: leave open mode at the first reply later than 2 ms or missing, as the real controller does
        self.c4g_kw = dict(c4g_kw or {}, strict=bool(strict))

    # --- per cycle (called by the C4G loop) -------------------------------------------------------
    def _ft_reading(self) -> np.ndarray:
        sd = self.world.d.sensordata
        x = -np.asarray(sd[self._fa:self._fa + 6]) + self._ft_bias
        if self._ft_noisy:
            x += self._noise[self._noise_i]
            self._noise_i += 1
            if self._noise_i == self._noise.shape[0]:
                self._noise = self._rng.standard_normal((4096, 6)) * self._ft_sig
                self._noise_i = 0
        return x

    def step_world(self, q_target, n_steps: int, t_ns: int) -> None:
        w = self.world
        w.servo.set_target(np.asarray(q_target, dtype=float))
        w.step(n_steps)
        self._wrench = tuple(self._ft_reading().tolist())  # one reference swap: read by the RDT thread
        steps = w.steps
        # a boundary crossed within the n steps (an RSI cycle steps 4 at a time)
        if self._cam_conn is not None and steps // self.cam_period_steps != (steps - n_steps) // self.cam_period_steps:
            self._send_snapshot(t_ns)
        if steps // self.truth_every != (steps - n_steps) // self.truth_every:
            f, _ = w.true_contact_wrench()
            self.truth.append((int(t_ns), float(w.time), float(f[0]), float(f[1]), float(f[2]),
                               float(w.contact_depth())))

    def _send_snapshot(self, t_ns: int) -> None:
        d = self.world.d
        self._cam_seq += 1
        body = np.concatenate([d.qpos, d.mocap_pos.ravel(), d.mocap_quat.ravel()])
        try:
            self._cam_conn.send_bytes(_SNAP_HDR.pack(self._cam_seq, int(t_ns), float(self.world.time)) + body.tobytes())
            self.snapshots_sent += 1
        except BlockingIOError:
            self.snapshots_blocked += 1  # the worker is far behind: this exposure is lost
        except (OSError, ValueError):
            self._cam_conn = None  # the worker is gone

    def wrench_now(self, t: float = 0.0):
        return self._wrench

    def _start_ft(self, info: dict) -> None:
        if self.ft_kind == "netft":
            from drivers.emulators.netft_emulator import NetFTEmulator

            self.netft = NetFTEmulator(rate_hz=1000.0, wrench=self.wrench_now, host=self.host).start()
            info.update(netft_rdt_port=self.netft.rdt_port, netft_http_port=self.netft.http_port)
            return
        from drivers.emulators.can_ft_emulator import CanFTEmulator
        from drivers.emulators.socketcand_server import SocketcandServer

        bus = f"pbvic-cell-{os.getpid()}"  # the virtual bus of this process the board sits on
        self.can_ft = CanFTEmulator(bus, interface="virtual", wrench=self.wrench_now, log_replies=False).start()
        prio = max(1, self.rt_priority - 1)
        setup = None
        if self.rt_priority > 0:  # the server's threads relay each request and answer: as the RDT sender
            def setup():
                self.realtime["socketcand"] = set_fifo(prio)
        self.socketcand = SocketcandServer(bus, channel=CAN_CHANNEL, host=self.host, thread_setup=setup).start()
        info.update(can_interface="socketcand", can_channel=CAN_CHANNEL, can_host=self.host,
                    can_port=self.socketcand.port)

    # --- lifecycle --------------------------------------------------------------------------------
    def start(self) -> dict:
        info = {"arm": self.arm_kind, "ft": self.ft_kind, "arm_port": self.arm_port, "host": self.host,
                "robot": self.robot,
                "render": self.render, "zenoh_endpoint": None, "q_home": [float(x) for x in self.q_home],
                "tool_mass_kg": self.world.tool_mass, "contact_stiffness": self.world.contact_stiffness,
                "wrench_at_rest": list(self._wrench), "pid": os.getpid()}
        if self.arm_kind == "c4g":
            info["c4g_port"] = self.arm_port
        self._start_ft(info)
        if self.render or self.camera_features:
            import multiprocessing as mp

            from drivers.zenoh_frames import free_tcp_port

            port = self.zenoh_port or free_tcp_port()
            ep = f"tcp/{self.host}:{port}"
            os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe: one render thread, not one per core
            ctx = mp.get_context("spawn")
            # two one-way pipes: snapshots (one write of ~130 B < PIPE_BUF: atomic, so the write end can be
            # non-blocking: a stuck worker costs dropped snapshots, never a stalled 1 ms loop) and status back
            snap_r, snap_w = ctx.Pipe(duplex=False)
            stat_r, stat_w = ctx.Pipe(duplex=False)
            self._cam_proc = ctx.Process(target=_camera_worker, args=(snap_r, stat_w, self.world.cfg,
                                                                      list(self.q_home), ep, self.robot,
                                                                      self.camera_features, self.zenoh_connect,
                                                                      self.mjpeg_port),
                                         daemon=True, name="sim-camera")
            self._cam_proc.start()
            snap_r.close()
            stat_w.close()
            if not stat_r.poll(60.0):
                raise RuntimeError("camera worker did not start within 60 s")
            kind, payload = stat_r.recv()
            if kind != "ready":
                raise RuntimeError(f"camera worker failed: {payload}")
            os.set_blocking(snap_w.fileno(), False)
            self._cam_conn = snap_w
            self._cam_status = stat_r
            info["camera"] = payload
            if self.mjpeg_port is not None:
                info["camera_url"] = payload["url"]
            else:
                info["zenoh_endpoint"] = ep
        kind, kw = (WorldC4G, self.c4g_kw) if self.arm_kind == "c4g" else (WorldRSI, self.rsi_kw)
        self.arm = kind(self.arm_port, self, host=self.host, seconds=self.seconds, spin_us=self.spin_us,
                        late_threshold_us=self.late_threshold_us, **kw)
        if self._stop_requested:
            self.arm.stop("stop_requested")
        self.info = info
        return info

    def rsi_start(self) -> None:
        """The RSI program reaches RSI_ON: the controller starts its stream (thread-safe)."""
        if self.rsi_on is not None:
            self.rsi_on.set()

    def stop(self) -> None:
        """Ask the arm's loop to end (thread-safe); ``run`` then returns."""
        self._stop_requested = True
        if self.arm is not None:
            self.arm.stop("stop_requested")

    def run(self) -> dict:
        if self.arm is None:
            self.start()
        if self.rt_priority > 0:
            # the arm's loop (this thread) and the F/T's sender; the camera worker stays SCHED_OTHER, niced
            self.realtime[f"{self.arm_kind}_loop"] = set_fifo(self.rt_priority)
            if self.netft is not None:
                tx = [th for th in self.netft._threads if th.name == "netft-emu-tx"]
            else:
                tx = [self.can_ft._thread]  # the board answers each request from this thread
            for th in tx:
                if th.native_id is not None:
                    self.realtime[f"{self.ft_kind}_tx"] = set_fifo(max(1, self.rt_priority - 1), th.native_id)
        t0 = time.monotonic()
        arm_res = self.arm.run()
        wall = time.monotonic() - t0
        return self._finish(arm_res, wall)

    def _finish(self, arm_res: dict, wall: float) -> dict:
        for key in ("truth_keys", "truth_q"):
            arm_res.pop(key, None)
        late_keys = arm_res.pop("late_keys", [])
        late_sent, missing_sent = arm_res.pop("late_sent_ns", []), arm_res.pop("missing_sent_ns", [])
        cam = None
        snap, stat = self._cam_conn, self._cam_status
        self._cam_conn = None
        if snap is not None:
            try:
                snap.send_bytes(b"")  # end of stream (closing it below gives EOF if this did not fit)
            except OSError:
                pass
            snap.close()
        if stat is not None:
            try:
                deadline = time.monotonic() + 10.0
                while time.monotonic() < deadline and stat.poll(max(0.0, deadline - time.monotonic())):
                    kind, payload = stat.recv()
                    if kind == "final":
                        cam = payload
                        break
            except (EOFError, OSError):
                pass
        if self._cam_proc is not None:
            self._cam_proc.join(5.0)
            if self._cam_proc.is_alive():
                self._cam_proc.kill()
                self._cam_proc.join(2.0)
        netft = can_ft = None
        if self.netft is not None:
            netft = dict(self.netft.counters)
            self.netft.stop()
        if self.can_ft is not None:
            self.socketcand.stop()
            self.can_ft.stop()
            can_ft = {**self.can_ft.counters, "socketcand": dict(self.socketcand.counters)}
        arm_res.pop("ak_trace", None)
        cycles = int(arm_res.get("cycles", 0))
        return {
            "realtime": dict(self.realtime),
            "wall_s": wall,
            "sim_time_s": self.world.time,
            "cycles": cycles,
            "rate_hz": cycles / wall if wall > 0 else 0.0,
            "late_cycles": int(arm_res.get("late_cycles", 0)),
            "skipped_cycles": int(arm_res.get("skipped_cycles", 0)),
            "lateness_us": self.arm.lateness_percentiles_us(),
            "arm": self.arm_kind,
            self.arm_kind: arm_res,  # the controller's counters, under its kind ("c4g" / "rsi")
            "late_reply_count": len(late_keys),
            # sequence numbers of the packets answered late (= JointState.seq on the driver side; C4G: they
            # start at 13 after the handshake and wrap after 0x7FFF cycles; RSI: the IPOC)
            "late_reply_seqs": [int(x) for x in late_keys[:20000]],
            # when the packets answered late / never were sent (monotonic ns, this host's clock): the run's
            # report counts those of the task apart from before its activation and after its stop
            "late_reply_sent_ns": [int(x) for x in late_sent],
            "missing_reply_sent_ns": [int(x) for x in missing_sent],
            "netft": netft,
            "can_ft": can_ft,
            "camera": cam,
            "snapshots_sent": self.snapshots_sent,
            "snapshots_blocked": self.snapshots_blocked,
            "truth_fields": ["t_ns", "t_sim_s", "fx", "fy", "fz", "depth_m"],
            "truth": self.truth,
        }


# ------------------------------------------------------------------------------------------------ subprocess
class HardwareProcess:
    """Handle of a hardware subprocess: ``info`` (the ready line), ``stop()`` → the final counters."""

    def __init__(self, proc: subprocess.Popen, ready_timeout_s: float = 60.0):
        self.proc = proc
        self._lines: queue.Queue = queue.Queue()
        self._err: list = []
        self.final: dict | None = None
        threading.Thread(target=self._read_out, daemon=True, name="hw-stdout").start()
        threading.Thread(target=self._read_err, daemon=True, name="hw-stderr").start()
        self.info = self._wait_event("ready", ready_timeout_s)

    def _read_out(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _read_err(self) -> None:
        for line in self.proc.stderr:
            self._err.append(line.rstrip())
            del self._err[:-200]

    @property
    def stderr_tail(self) -> str:
        return "\n".join(self._err[-40:])

    def _wait_event(self, event: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"hardware process: no {event!r} line within {timeout_s} s\n{self.stderr_tail}")
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                time.sleep(0.2)
                raise RuntimeError(f"hardware process exited (rc {self.proc.poll()}) before {event!r}:\n"
                                   f"{self.stderr_tail}")
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if msg.get("event") == event:
                return msg

    def rsi_start(self) -> None:
        """Start the RSI stream of a process started with ``--rsi-wait-on`` (``rsi_on`` on stdin)."""
        try:
            self.proc.stdin.write("rsi_on\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            pass

    def stop(self, timeout_s: float = 20.0) -> dict:
        """Ask for a clean stop (``stop`` on stdin) and return the final counters."""
        if self.final is not None:
            return self.final
        try:
            self.proc.stdin.write("stop\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            pass
        try:
            self.final = self._wait_event("final", timeout_s)
        finally:
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.final

    def wait_final(self, timeout_s: float) -> dict:
        """Wait for the process to end by itself (``seconds`` elapsed or the driver closed the stream)."""
        if self.final is None:
            self.final = self._wait_event("final", timeout_s)
        return self.final

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self.final is None and self.proc.poll() is None:
                self.stop()
        finally:
            self.kill()


def start_hardware_process(arm_port: int, scenario=None, seconds: float = 30.0, render: bool = True,
                           robot: str = "sim", zenoh_port: int = 0, ready_timeout_s: float = 60.0,
                           rt_priority: int = 0, extra_args: tuple = (), env: dict | None = None,
                           arm: str = "c4g", ft: str = "netft") -> HardwareProcess:
    """Start ``python -m sim_backend.hardware`` for the ``arm`` driver (``"c4g"`` or ``"rsi"``) listening on
    ``arm_port`` (127.0.0.1), with the F/T of kind ``ft`` (``"netft"`` or ``"can_ft"``).

    ``scenario``: a :class:`pbvic.config.Scenario`, a dict, a TOML path or None (defaults). Returns once
    the process has printed its ready line (``handle.info``: ``netft_rdt_port`` / ``netft_http_port`` or
    ``can_port`` / ``can_channel``, ``zenoh_endpoint``, ``q_home``, ...); the arm's stream starts right
    after it. ``env``: the process's
    environment (default: this one's)."""
    from pbvic.config import Scenario

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("MUJOCO_GL", "egl")
    env["PYTHONUNBUFFERED"] = "1"
    args = [sys.executable, "-m", "sim_backend.hardware", "--arm", arm, "--arm-port", str(int(arm_port)),
            "--ft", ft, "--seconds",
            str(float(seconds)), "--robot", robot, "--zenoh-port", str(int(zenoh_port)), "--stdin-control",
            "--rt-priority", str(int(rt_priority))]
    if scenario is not None:
        if not isinstance(scenario, Scenario):
            scenario = _load_scenario(scenario)
        args += ["--scenario-json", scenario.model_dump_json()]
    if not render:
        args.append("--no-render")
    args += list(extra_args)
    proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, bufsize=1, env=env, cwd=root)
    try:
        return HardwareProcess(proc, ready_timeout_s)
    except BaseException:
        if proc.poll() is None:
            proc.kill()
        raise


# ------------------------------------------------------------------------------------------------ CLI
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="The MuJoCo world as the cell's hardware on loopback: a C4G Open or "
                                             "KUKA RSI controller, a Net F/T or Net CANbus F/T, a Zenoh camera")
    ap.add_argument("--arm", choices=ARM_KINDS, default="c4g", help="the controller the arm's driver talks to")
    ap.add_argument("--arm-port", "--c4g-port", dest="arm_port", type=int, required=True,
                    help="UDP port of the arm driver (C4GArm / RSIArm) on 127.0.0.1")
    ap.add_argument("--ft", choices=FT_KINDS, default="netft",
                    help="netft: RDT + HTTP on ephemeral ports; can_ft: the CAN board over socketcand (TCP)")
    ap.add_argument("--rsi-period-s", type=float, default=0.004, help="RSI cycle [s] (4 ms on KR C4)")
    ap.add_argument("--rsi-corr-deg", type=float, nargs=2, default=(-20.0, 20.0), metavar=("LOWER", "UPPER"),
                    help="the RSI AXISCORR limits of the corrections [deg]")
    ap.add_argument("--rsi-sen-type", default="ImFree", help="the <Sen Type> the RSI object expects")
    ap.add_argument("--rsi-wait-on", action="store_true",
                    help="the RSI stream starts at an 'rsi_on' line on stdin (with --stdin-control), as a KRL "
                         "program is started once the robot PC listens")
    ap.add_argument("--netft-port", type=int, default=0, help="only 0: the Net F/T ports are ephemeral, reported")
    ap.add_argument("--zenoh-port", type=int, default=0, help="TCP port of the camera's Zenoh listener (0: free)")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--scenario", help="scenario TOML (default: built-in defaults)")
    ap.add_argument("--scenario-json", help=argparse.SUPPRESS)
    ap.add_argument("--no-render", action="store_true", help="no camera")
    ap.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                    help="a Zenoh router the camera node also connects to (repeatable)")
    ap.add_argument("--camera-features", action="store_true",
                    help="the camera node sends landmark points (Features on camera/features), not images")
    ap.add_argument("--camera-mjpeg", action="store_true",
                    help="the camera is an IP camera: rendered frames as MJPEG over HTTP (URL in the ready line)")
    ap.add_argument("--mjpeg-port", type=int, default=0, help="TCP port of the MJPEG stream (0: free)")
    ap.add_argument("--robot", default="sim")
    ap.add_argument("--spin-us", type=float, default=150.0)
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the 1 ms loop and the RDT sender (0: off; where permitted)")
    ap.add_argument("--strict", action="store_true", help="C4G: leave open mode at the first late/missing reply; RSI: stop at 100 consecutive late "
                         "packets")
    ap.add_argument("--stdin-control", action="store_true", help="stop on a 'stop' line or EOF on stdin")
    ap.add_argument("--truth", action="store_true", help="keep the ground-truth series in the CLI's final line")
    a = ap.parse_args(argv)
    if a.netft_port != 0:
        ap.error("--netft-port: the Net F/T emulator binds ephemeral ports; pass 0 and read them from the ready line")
    scenario = json.loads(a.scenario_json) if a.scenario_json else a.scenario
    if not 0.001 <= a.rsi_period_s <= 0.012:
        ap.error("--rsi-period-s: expected 0.001..0.012 s (4 ms on KR C4, 12 ms on KR C2)")
    if a.rsi_corr_deg[0] >= a.rsi_corr_deg[1]:
        ap.error("--rsi-corr-deg: LOWER must be below UPPER")
    rsi_kw = {"period_s": a.rsi_period_s, "corr_lower_deg": a.rsi_corr_deg[0], "corr_upper_deg": a.rsi_corr_deg[1],
              "sen_type": a.rsi_sen_type}
    if a.rsi_wait_on and not (a.stdin_control and a.arm == "rsi"):
        ap.error("--rsi-wait-on: only with --arm rsi and --stdin-control")
    hw = SimHardware(a.arm_port, arm=a.arm, ft=a.ft, rsi_kw=rsi_kw, rsi_wait_on=a.rsi_wait_on, scenario=scenario,
                     seconds=a.seconds, render=not a.no_render, robot=a.robot,
                     zenoh_port=a.zenoh_port, spin_us=a.spin_us, rt_priority=a.rt_priority,
                     strict=a.strict, camera_features=a.camera_features, zenoh_connect=tuple(a.zenoh_connect),
                     camera_mjpeg=a.camera_mjpeg, mjpeg_port=a.mjpeg_port)
    info = hw.start()
    print(json.dumps({"event": "ready", **info}), flush=True)
    if a.stdin_control:
        def _watch():
            for line in sys.stdin:
                if line.strip() == "rsi_on":
                    hw.rsi_start()
                    continue
                if line.strip() == "stop":
                    break
            hw.stop()  # a stop line or EOF (the parent went away)

        threading.Thread(target=_watch, daemon=True, name="hw-stdin").start()
    import gc

    gc.collect()
    gc.freeze()
    gc.disable()  # keep the collector out of the 1 ms loop (allocation is small and short-lived)
    try:
        final = hw.run()
    finally:
        gc.enable()
    if not (a.truth or a.stdin_control):
        final.pop("truth", None)
    print(json.dumps({"event": "final", **final}, default=str), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
