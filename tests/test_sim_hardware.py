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
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("zenoh")
pytest.importorskip("mujoco")

from drivers.c4g import C4GArm  # noqa: E402
from drivers.netft import NetFTSensor  # noqa: E402
from drivers.zenoh_frames import ZenohFrameGrabber, zenoh_config  # noqa: E402
from pbvic.config import parse_scenario  # noqa: E402
from pbvic.interfaces import LifecycleState  # noqa: E402
from pbvic.runtime.lockstep import _expected_force, build_experiment  # noqa: E402
from pbvic.runtime.tasks import ControlTask  # noqa: E402
from pbvic.types import Status  # noqa: E402
from sim_backend.hardware import start_hardware_process  # noqa: E402

ROBOT = "simhw"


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
        self.hw = start_hardware_process(self.arm.port, scenario=scn, seconds=seconds, robot=ROBOT)
        info = self.hw.info
        self.ft = NetFTSensor(host="127.0.0.1", rdt_port=info["netft_rdt_port"], http_port=info["netft_http_port"],
                              local_host="127.0.0.1")
        self.cam = ZenohFrameGrabber(ROBOT, config=zenoh_config(connect=[info["zenoh_endpoint"]]),
                                     expect_shape=(480, 640))
        self.final = None

    def activate(self):
        self.arm.activate()  # configured (bound) before the hardware process started: it needs the port
        for dev in (self.ft, self.cam):
            dev.configure()
            dev.activate()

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
    world, (sarm, sft, _), _, _, _, _ = build_experiment(scn, render=False)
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
    assert final["c4g"]["exit_reason"] == "exit"  # the driver's close() sent 504
    assert final["camera"]["error"] is None and final["camera"]["frames"] >= 10
    assert final["netft"]["starts"] >= 1 and final["netft"]["sent"] > 300


@pytest.mark.slow
def test_contact_loop_over_the_wire():
    """Real drivers + ControlTask (controller built as lockstep builds it) + EstimationTask on rendered frames,
    paced by the C4G driver's wait_state(), against the hardware process: approach, press 2 cm, hold 1 s.

    The estimation task runs in a thread of this process (it takes ~2–15 ms a frame on this machine: inline it
    would make the C4G replies late every frame; a thread lets the control loop go on while numpy/OpenCV
    release the GIL). Its estimate is handed to the control task through a one-slot box, gated as lockstep
    gates it (after the tare and the settle time)."""
    scn = _scenario()
    world, _, control_sim, estimation, _, _ = build_experiment(scn, render=False)
    controller = control_sim.controller
    wp = controller.wrench
    f_exp = _expected_force(scn)
    rig = _Rig(scn, seconds=45.0)
    control = ControlTask(rig.arm, rig.ft, controller, control_sim.history)
    est_box = [None]
    est_times = []
    stop = threading.Event()

    def estimate_loop():
        seq = -1
        while not stop.is_set():
            fr = rig.cam.wait_for(seq, 0.2)
            if fr.status is not Status.OK or fr.seq == seq:
                continue
            seq = fr.seq
            t0 = time.perf_counter()
            est = estimation.step(fr)
            est_times.append(time.perf_counter() - t0)
            if est is not None:
                est_box[0] = est

    rows = []  # t_ns, phase, in_contact, h_e (3)
    tared = False
    t_first = None
    hold_t = []
    arm_stats = None
    th = threading.Thread(target=estimate_loop, name="estimation", daemon=True)
    try:
        rig.activate()
        th.start()
        gc.collect()
        gc.disable()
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
            est = est_box[0]
            if est is not None and tared and not wp.tare_pending and t >= scn.task.settle_s:
                control.estimate = est
            control.tick()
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
        arm_stats = rig.arm.stats()
        arm_fault = rig.arm.fault
        arm_state = rig.arm.state
    finally:
        gc.enable()
        stop.set()
        th.join(2.0)
        final = rig.close()
    print("\n" + _summary(final, arm_stats or rig.arm.stats()))
    et = np.array(est_times) * 1e3
    print(f"estimation: {estimation.seq} estimates from {len(et)} frames, step {np.median(et):.1f} ms median, "
          f"{et.max():.1f} ms max; init failures {estimation.init_failures}; control ticks {len(rows)}, "
          f"commands rejected {control.commands_rejected}; holds {dict(controller.status.holds)}")
    assert arm_fault is None and arm_state is LifecycleState.ACTIVE, arm_fault
    assert final["c4g"]["validation_failures"] == 0, final["c4g"]["failures"]
    assert final["c4g"]["exit_reason"] == "exit"
    assert estimation.seq > 20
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
    assert final["late_cycles"] < 0.1 * final["cycles"]
    assert final["c4g"]["missing_replies"] < 0.02 * final["cycles"]
    assert math.isfinite(f_true.mean())
