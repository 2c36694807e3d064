"""The simulation as hardware (sim_backend/hardware.py): the MuJoCo world in wall-clock time in a separate
process, serving the C4G Open protocol, the Net F/T RDT stream + calibration XML and Zenoh camera frames on
loopback, driven by the *real* drivers (C4GArm, NetFTSensor, ZenohFrameGrabber) and the real tasks.

Timing is real (2 shared cores): the assertions on timing are loose bounds that catch a broken loop, not a
slow machine; the figures are printed (``pytest -s``) for the record.
"""

from __future__ import annotations

import gc
import math
import os
import sys
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from drivers.c4g import C4GArm  # noqa: E402
from drivers.netft import NetFTSensor  # noqa: E402
from drivers.zenoh_frames import ZenohFrameGrabber, zenoh_config  # noqa: E402
from pbvic.config import parse_scenario  # noqa: E402
from pbvic.interfaces import LifecycleState  # noqa: E402
from pbvic.runtime.lockstep import _expected_force, build_experiment  # noqa: E402
from pbvic.runtime.history import ControlHistory  # noqa: E402
from pbvic.runtime.tasks import ControlTask, ObjectEstimate  # noqa: E402
from pbvic.types import Status  # noqa: E402
from sim_backend.hardware import set_fifo, start_hardware_process  # noqa: E402

ROBOT = "simhw"
#: GIL switch interval during the contact loop (default 5 ms: a thread holding the GIL would delay the C4G
#: driver's responder by up to that much)
SWITCH_INTERVAL_S = float(os.environ.get("PBVIC_TEST_SWITCH_S", "0.0005"))
#: SCHED_FIFO priority of the 1 ms threads on both sides where permitted (0: off). The loops sleep between
#: cycles (the hardware spins 150 µs a cycle), and the kernel's RT throttling leaves the rest of the machine
#: its share, so this is safe on a shared host; without it the shared 2 cores make the figures much worse.
RT_PRIORITY = int(os.environ.get("PBVIC_TEST_RT", "20"))


def _scenario():
    """Start 2.5 cm above the plane, press 2 cm at 1 cm/s, hold 1 s, fusion measurements, no retraction."""
    return parse_scenario({
        "name": "hardware_press",
        "seed": 3,
        "task": {"start_height_m": 0.025, "depth_m": 0.02, "cruise_speed_m_per_s": 0.01,
                 "acceleration_m_per_s2": 0.02, "hold_s": 1.0, "retract": False, "settle_s": 0.5},
        "estimator": {"measurements": ["vision", "force", "joint"]},
    })


class _Rig:
    """The real drivers against a hardware process."""

    def __init__(self, scn, seconds: float):
        self.arm = C4GArm(port=0, handshake_timeout_s=30.0)
        self.arm.configure()
        self.hw = start_hardware_process(self.arm.port, scenario=scn, seconds=seconds, robot=ROBOT,
                                         rt_priority=RT_PRIORITY)
        info = self.hw.info
        self.ft = NetFTSensor(host="127.0.0.1", rdt_port=info["netft_rdt_port"], http_port=info["netft_http_port"],
                              local_host="127.0.0.1")
        self.cam = ZenohFrameGrabber(ROBOT, config=zenoh_config(connect=[info["zenoh_endpoint"]]),
                                     expect_shape=(480, 640))
        self.final = None

    def activate(self, camera: bool = True):
        for dev in (self.ft, self.cam) if camera else (self.ft,):
            dev.configure()
            dev.activate()
        self.arm.activate()  # configured (bound) before the hardware process started: it needs the port
        self.realtime = {}
        if RT_PRIORITY > 0:  # the drivers' receive threads: the C4G responder must answer within 2 ms
            self.realtime["c4g_responder"] = set_fifo(RT_PRIORITY, self.arm.server._thread.native_id)
            self.realtime["netft_rx"] = set_fifo(RT_PRIORITY - 1, self.ft._thread.native_id)

    def close(self):
        for dev in (self.arm, self.ft, self.cam):
            try:
                dev.close()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.final = self.hw.stop()
        finally:
            self.hw.kill()
        return self.final


def _summary(final: dict, arm_stats: dict) -> str:
    c = final["c4g"]
    return (
        f"hardware: {final['cycles']} cycles in {final['wall_s']:.2f} s ({final['rate_hz']:.0f} Hz), late cycles "
        f"{final['late_cycles']} (> 0.5 ms), skipped {final['skipped_cycles']}, lateness {final['lateness_us']}; "
        f"controller-side replies late {c['late_replies']} missing {c['missing_replies']} "
        f"(reply latency {c.get('latency_us')}); driver: late replies {arm_stats['late_replies']}, app_late "
        f"{arm_stats['app_late']}, missed {arm_stats['missed']}; F/T records {final['netft']['sent']}; frames "
        f"{final['camera']['frames']} (dropped snapshots {final['camera']['dropped_snapshots']}, render max "
        f"{final['camera']['render_max_s'] * 1e3:.1f} ms)"
    )


def test_hardware_smoke():
    scn = _scenario()
    # the reference: the same world in this process (lockstep composition), its home pose and F/T at rest
    ex = build_experiment(scn, render=False)
    world, (sarm, sft, _) = ex.world, ex.devices
    q_home = world.q()
    f_rest = np.asarray(sft.read().force)
    rig = _Rig(scn, seconds=20.0)
    try:
        assert np.allclose(rig.hw.info["q_home"], q_home, atol=1e-9)
        rig.activate()
        assert rig.arm.commandable
        t_ns = []
        for _ in range(500):
            s = rig.arm.wait_state(0.05)
            t_ns.append(s.t_ns)
        assert s.status is Status.OK
        # joint states: the simulated home pose through the motor-side units and the announced transmission
        assert np.abs(np.asarray(s.q) - q_home).max() < 1e-5
        assert np.abs(np.asarray(s.dq)).max() < 1e-3
        rate = (len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) * 1e-9)
        assert 700 < rate < 1300, rate
        # F/T: the tool's weight, sign and size as SimForceTorque reads it (sensor z along the stick, down)
        time.sleep(0.05)
        w = rig.ft.read()
        assert w.status is Status.OK
        f = np.asarray(w.force)
        weight = world.tool_mass * 9.81
        assert abs(np.linalg.norm(f) - weight) < 0.15 * weight
        assert f[2] > 0.9 * weight
        assert np.abs(f - f_rest).max() < 0.6  # noise 0.1 N per axis
        # camera frames: rendered 640×480 grey at ~26 Hz, stamped on the driver's clock
        fr = rig.cam.wait_for(-1, 3.0)
        assert fr.status is Status.OK and fr.image.shape == (480, 640) and fr.image.dtype == np.uint8
        seq0, t0 = fr.seq, time.monotonic()
        time.sleep(0.6)
        fr2 = rig.cam.read()
        fps = (fr2.seq - seq0) / (time.monotonic() - t0)
        assert 10 < fps < 40, fps
        assert abs(fr2.t_ns - time.monotonic_ns()) < 0.5e9
        arm_stats = rig.arm.stats()
        assert rig.arm.fault is None
    finally:
        final = rig.close()
    print("\n" + _summary(final, arm_stats))
    assert final["c4g"]["validation_failures"] == 0, final["c4g"]["failures"]
    assert final["c4g"]["exit_reason"] == "exit"  # the driver's close() left open mode (status byte 1)
    assert final["camera"]["error"] is None and final["camera"]["frames"] >= 10
    assert final["netft"]["starts"] >= 1 and final["netft"]["sent"] > 300


#: where the estimation task runs in the contact-loop test: "process" (default) or "thread"
ESTIMATION_MODE = os.environ.get("PBVIC_TEST_ESTIMATION", "process")
_ROW = np.dtype([("t", "<i8"), ("p", "<f8", 3), ("h", "<f8", 3), ("c", "?")])


class _ForwardingHistory(ControlHistory):
    """The control task's history that also batches its rows for an estimation process."""

    def __init__(self, capacity: int):
        super().__init__(capacity)
        self.batch = np.zeros(64, dtype=_ROW)
        self.n_batch = 0

    def append(self, t_ns, p_tip, h_e, in_contact) -> None:
        super().append(t_ns, p_tip, h_e, in_contact)
        if self.n_batch < self.batch.size:
            r = self.batch[self.n_batch]
            r["t"], r["p"], r["h"], r["c"] = t_ns, p_tip, h_e, in_contact
            self.n_batch += 1

    def take(self) -> bytes:
        out = self.batch[: self.n_batch].tobytes()
        self.n_batch = 0
        return out


def _estimation_worker(conn, scn_json: str, endpoint: str, robot: str) -> None:
    """Estimation process: its own EstimationTask (built as lockstep builds it), frames from Zenoh, the
    control rows from the pipe; each estimate goes back over the pipe."""
    import json

    os.environ.setdefault("MUJOCO_GL", "egl")
    scn = parse_scenario(json.loads(scn_json))
    estimation = build_experiment(scn, render=False).estimation
    hist = estimation.history
    cam = ZenohFrameGrabber(robot, config=zenoh_config(connect=[endpoint]), expect_shape=(480, 640))
    cam.configure()
    cam.activate()
    conn.send(("ready", None))
    seq, t_rows, times = -1, -1, []
    try:
        while True:
            while conn.poll(0):
                msg = conn.recv_bytes()
                if msg == b"stop":
                    conn.send(("final", {"estimates": int(estimation.seq), "frames": len(times), "times": times,
                                         "init_failures": int(estimation.init_failures),
                                         "frames_skipped": int(estimation.frames_skipped)}))
                    return
                rows = np.frombuffer(msg, dtype=_ROW)
                for r in rows:
                    hist.append(int(r["t"]), r["p"], r["h"], bool(r["c"]))
                if rows.size:
                    t_rows = int(rows["t"][-1])
            fr = cam.read()
            # a frame is processed once the control rows up to its exposure are here (or to initialise)
            if fr.status is Status.OK and fr.seq != seq and (t_rows >= fr.t_ns or not estimation.ekf.initialized):
                seq = fr.seq
                t0 = time.perf_counter()
                est = estimation.step(fr)
                times.append(time.perf_counter() - t0)
                if est is not None:
                    conn.send(("est", (est.t_ns, est.seq, est.p, est.q, est.P)))
            else:
                conn.poll(0.002)
    finally:
        cam.close()


class _EstimatorRunner:
    """The estimation task beside the control loop: ``latest()`` (non-blocking) and ``pump()`` each tick."""

    def __init__(self, mode, rig, scn, estimation, history):
        self.mode, self.rig, self.estimation = mode, rig, estimation
        self.history = history
        self.box = None
        self.times: list = []
        self.stats: dict = {}
        if mode == "thread":
            self._stop = threading.Event()
            self._th = threading.Thread(target=self._thread_loop, name="estimation", daemon=True)
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            self.conn, child = ctx.Pipe(duplex=True)
            self.proc = ctx.Process(target=_estimation_worker, daemon=True, name="estimation",
                                    args=(child, scn.model_dump_json(), rig.hw.info["zenoh_endpoint"], ROBOT))

    def start(self):
        if self.mode == "thread":
            self._th.start()
            return
        self.proc.start()
        if not self.conn.poll(60.0) or self.conn.recv()[0] != "ready":
            raise RuntimeError("estimation process did not start")

    def _thread_loop(self):
        seq = -1
        while not self._stop.is_set():
            fr = self.rig.cam.wait_for(seq, 0.2)
            if fr.status is not Status.OK or fr.seq == seq:
                continue
            seq = fr.seq
            t0 = time.perf_counter()
            est = self.estimation.step(fr)
            self.times.append(time.perf_counter() - t0)
            if est is not None:
                self.box = est

    def pump(self, k: int):
        if self.mode == "thread":
            return
        if k % 10 == 0 and self.history.n_batch:
            self.conn.send_bytes(self.history.take())
        if self.conn.poll(0):
            kind, v = self.conn.recv()
            if kind == "est":
                self.box = ObjectEstimate(v[0], v[1], Status.OK, v[2], v[3], v[4])

    def latest(self):
        if self.mode != "thread" and self.box is None and self.conn.poll(0):
            self.pump(1)
        return self.box

    def stop(self) -> dict:
        if self.mode == "thread":
            self._stop.set()
            self._th.join(2.0)
            e = self.estimation
            return {"estimates": e.seq, "frames": len(self.times), "times": self.times,
                    "init_failures": e.init_failures, "frames_skipped": e.frames_skipped}
        out = {}
        try:
            self.conn.send_bytes(b"stop")
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and self.conn.poll(max(0.0, deadline - time.monotonic())):
                kind, v = self.conn.recv()
                if kind == "final":
                    out = v
                    break
        except (OSError, EOFError):
            pass
        self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)
        return out


@pytest.mark.slow
def test_contact_loop_over_the_wire(record_property):
    """Real drivers + ControlTask (controller built as lockstep builds it) + EstimationTask on rendered frames,
    paced by the C4G driver's wait_state(), against the hardware process: approach, press 2 cm, hold 1 s.

    The estimation task (4–15 ms a frame here, ~0.2 s for the PnP initialisation) runs in its own process by
    default: inline it would block the control loop for whole cycles every frame, and in a thread of this
    process the GIL delays the C4G driver's responder (measured: 5–8 % of the loop's replies later than 2 ms
    at the controller in a thread, 0.02–0.2 % in a process, both with SCHED_FIFO). The process builds its
    EstimationTask as lockstep does, subscribes to the frames itself, receives the control rows (t, p_tip,
    h_e, contact) in 10 ms batches over a pipe and sends each estimate back; the control loop takes the
    newest one, gated as lockstep gates it (after the tare and the settle time).
    ``PBVIC_TEST_ESTIMATION=thread`` runs the thread variant instead."""
    scn = _scenario()
    ex = build_experiment(scn, render=False)
    world, estimation = ex.world, ex.estimation
    controller = ex.control.controller
    wp = controller.wrench
    f_exp = _expected_force(scn)
    rig = _Rig(scn, seconds=45.0)
    history = _ForwardingHistory(estimation.history.capacity) if ESTIMATION_MODE == "process" else estimation.history
    control = ControlTask(rig.arm, rig.ft, controller, history)
    runner = _EstimatorRunner(ESTIMATION_MODE, rig, scn, estimation, history)
    est_stats = {}

    rows = []  # t_ns, phase, in_contact, h_e (3)
    tared = False
    t_first = None
    hold_t = []
    arm_stats = None
    try:
        # an estimation process subscribes to the frames itself: no grabber (and its GIL-held callback) here
        rig.activate(camera=ESTIMATION_MODE == "thread")
        runner.start()
        # the estimator initialises from the first frame (PnP, ~0.2 s): wait for it before the control loop
        t_wait = time.monotonic() + 15.0
        while runner.latest() is None and time.monotonic() < t_wait:
            time.sleep(0.01)
        assert runner.latest() is not None, "no initial estimate from the frames"
        gc.collect()
        gc.disable()
        switch0 = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        if RT_PRIORITY > 0:
            rig.realtime["control_loop"] = set_fifo(RT_PRIORITY - 2)
        seq0 = rig.arm.read().seq
        t_wall0 = time.monotonic()
        while time.monotonic() - t_wall0 < 25.0:
            js = rig.arm.wait_state(0.05)
            if rig.arm.state is LifecycleState.ERROR or rig.arm.fault is not None:
                break
            if js.status is not Status.OK:
                continue
            if t_first is None:
                t_first = js.t_ns
            t = (js.t_ns - t_first) * 1e-9
            est = runner.latest()
            if est is not None and tared and not wp.tare_pending and t >= scn.task.settle_s:
                control.estimate = est
            control.tick()
            runner.pump(len(rows))
            if not tared and t >= 0.1 and wp.accepted > 0:
                controller.tare(samples=300)
                tared = True
            st = controller.status
            rows.append((js.t_ns, st.phase, bool(st.in_contact), *np.asarray(st.h_e, dtype=float)[:3]))
            if st.phase == "hold":
                hold_t.append(js.t_ns)
                if (hold_t[-1] - hold_t[0]) * 1e-9 >= scn.task.hold_s - 0.02:
                    break
            elif hold_t:
                break  # the hold ended
        seq1 = rig.arm.read().seq
        arm_stats = rig.arm.stats()
        arm_fault = rig.arm.fault
        arm_state = rig.arm.state
    finally:
        est_stats = runner.stop()
        final = rig.close()
        if "switch0" in locals():
            sys.setswitchinterval(switch0)
        set_fifo(0)  # this (pytest's) thread back to SCHED_OTHER
        gc.enable()
    print("\n" + _summary(final, arm_stats or rig.arm.stats()))
    print(f"SCHED_FIFO: hardware {final.get('realtime')}, test process {rig.realtime}")
    late = np.array(final["late_reply_seqs"], dtype=int)
    late_in_loop = int(((late >= seq0) & (late <= seq1)).sum())
    n_loop = seq1 - seq0 + 1
    print(f"control loop: C4G seq {seq0}..{seq1} ({n_loop} cycles), replies late at the controller (> 2 ms) "
          f"{late_in_loop} ({100.0 * late_in_loop / n_loop:.2f} %); outside the loop (start-up, shut-down) "
          f"{late.size - late_in_loop}")
    et = np.array(est_stats.get("times") or [math.nan]) * 1e3
    print(f"estimation ({ESTIMATION_MODE}): {est_stats.get('estimates')} estimates from {est_stats.get('frames')} "
          f"frames, step {np.median(et):.1f} ms median, {et.max():.1f} ms max; init failures "
          f"{est_stats.get('init_failures')}; control ticks {len(rows)}, "
          f"commands rejected {control.commands_rejected}; holds {dict(controller.status.holds)}")
    for key in ("cycles", "rate_hz", "late_cycles", "skipped_cycles"):
        record_property(f"hardware_{key}", final[key])
    record_property("controller_late_replies_in_loop", late_in_loop)
    record_property("driver_app_late", (arm_stats or {}).get("app_late"))
    assert arm_fault is None and arm_state is LifecycleState.ACTIVE, arm_fault
    assert final["c4g"]["validation_failures"] == 0, final["c4g"]["failures"]
    assert final["c4g"]["exit_reason"] == "exit"
    assert est_stats["estimates"] > 20
    assert hold_t, f"never reached the hold (phases {sorted(set(r[1] for r in rows))})"
    # the hold window: its last 0.6 s, on the driver's clock (shared with the hardware's truth stamps)
    h1 = hold_t[-1]
    h0 = h1 - int(0.6e9)
    hold_rows = [r for r in rows if h0 <= r[0] <= h1]
    assert all(r[2] for r in hold_rows), "contact lost in the hold"
    truth = np.array(final["truth"], dtype=float)
    sel = (truth[:, 0] >= h0) & (truth[:, 0] <= h1)
    assert sel.sum() > 30
    f_true = truth[sel, 4]  # plane normal = base z: the normal force on the tip
    f_meas = np.array([r[5] for r in hold_rows])  # the controller's tared F/T force in base, z
    print(f"hold: expected {f_exp:.2f} N; true contact force {f_true.mean():.2f} N (p-p {np.ptp(f_true):.2f}), "
          f"F/T {f_meas.mean():.2f} N; depth {truth[sel, 5].mean() * 1e3:.2f} mm")
    assert f_true.min() > 0.3 * f_exp
    assert abs(f_true.mean() - f_exp) < 0.25 * f_exp
    assert abs(f_meas.mean() - f_true.mean()) < 0.1 * f_exp + 1.0
    # timing: a broken loop (not a slow VM) fails these
    assert final["rate_hz"] > 700
    assert final["c4g"]["missing_replies"] < 0.02 * final["cycles"]
    fifo = rig.realtime.get("c4g_responder") == "ok" and (final.get("realtime") or {}).get("c4g_loop") == "ok"
    if fifo:
        # with SCHED_FIFO on both sides: the VM's floor (measured 0.02–0.4 % late replies, ~0.1 % late cycles)
        assert final["late_cycles"] < 0.05 * final["cycles"]
        assert late_in_loop < 0.05 * n_loop
    else:
        # without it the shared cores dominate (measured here: 30 % late cycles, 45 % late replies, and the
        # contact loop still closed): the figures are printed, not bounded
        print("SCHED_FIFO not in force on both sides: lateness not asserted")
    assert math.isfinite(f_true.mean())
