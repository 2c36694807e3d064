"""The simulation as hardware (sim_backend/hardware.py): the MuJoCo world in wall-clock time in a separate
process, serving the C4G Open protocol, the Net F/T RDT stream + calibration XML and Zenoh camera frames on
loopback, driven by the *real* drivers (C4GArm, NetFTSensor, ZenohFrameGrabber) and the real tasks.

Timing is real (2 shared cores): the assertions on timing are loose bounds that catch a broken loop, not a
slow machine; the figures are printed (``pytest -s``) for the record.
"""

from __future__ import annotations

import os
import time


import numpy as np

from drivers.c4g import C4GArm
from drivers.netft import NetFTSensor
from drivers.zenoh_frames import ZenohFrameGrabber, zenoh_config
from pbvic.config import parse_scenario
from pbvic.runtime.lockstep import build_experiment
from pbvic.types import Status
from sim_backend.hardware import set_fifo, start_hardware_process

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
    world, (_, sft, _) = ex.world, ex.devices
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


# The contact loop over the wire — the real drivers, the controller and the estimator in its own process
# against this hardware — is the product now: `pbvic run` (pbvic/runtime/processes/supervisor.py), tested end to end
# in tests/test_run.py.


def test_hardware_rsi_and_can_ft():
    """The other arm and F/T kinds: the real RSIArm answering the simulated KUKA controller (4 ms, IPOC, AK
    corrections) and the real CanFTSensor over python-can's socketcand interface to the cell's CAN board."""
    from drivers.can_ft import CanFTSensor
    from drivers.rsi import RSIArm
    from pbvic.types import JointCommand

    scn = _scenario()
    ex = build_experiment(scn, render=False)
    q_home = ex.world.q()
    arm = RSIArm(port=0, connect_timeout_s=30.0)
    arm.configure()
    hw = start_hardware_process(arm.port, scenario=scn, seconds=30.0, render=False, robot=ROBOT, arm="rsi",
                                ft="can_ft", rt_priority=RT_PRIORITY)
    info = hw.info
    assert info["arm"] == "rsi" and info["ft"] == "can_ft" and info["can_interface"] == "socketcand"
    ft = CanFTSensor(interface=info["can_interface"], channel=info["can_channel"], poll="thread",
                     bus_kwargs={"host": info["can_host"], "port": info["can_port"], "tcp_tune": True})
    try:
        ft.configure()
        ft.activate()
        arm.activate()
        seqs = []
        for _ in range(100):
            s = arm.wait_state(0.1)
            seqs.append(s.seq)
        assert s.status is Status.OK
        assert np.abs(np.asarray(s.q) - q_home).max() < 1e-5  # AIPos = the world's start pose (degrees on the wire)
        assert np.allclose(arm.start_deg, np.degrees(q_home), atol=1e-5)  # ASPos
        assert arm.ipoc_step == 4  # the emulator's IPOC counts milliseconds, one 4 ms cycle apart
        # a correction moves the simulated arm: joint 1 by 0.05 rad, joint 6 by -0.1 rad (AK in degrees)
        target = np.array(q_home, dtype=float)
        target[0] += 0.05
        target[5] -= 0.1
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            assert arm.write(JointCommand(time.monotonic_ns(), target))
            s = arm.wait_state(0.1)
            if np.abs(np.asarray(s.q) - target).max() < 2e-3:
                break
        assert np.abs(np.asarray(s.q) - target).max() < 2e-3, (s.q, target)
        # the F/T over TCP: the tool's weight as the world reads it, once the arm is at rest (while it still
        # moves the tool's inertia is in the reading: 11 N seen right after the correction)
        deadline, still = time.monotonic() + 10.0, 0
        while still < 50 and time.monotonic() < deadline:
            s = arm.wait_state(0.1)
            still = still + 1 if np.abs(np.asarray(s.dq)).max() < 1e-3 else 0
        assert still >= 50, s.dq
        deadline = time.monotonic() + 10.0
        while ft.counters.received < 300 and time.monotonic() < deadline:
            time.sleep(0.01)
        w = ft.read()
        assert ft.counters.received >= 300, ft.counters
        f = np.asarray(w.force)
        weight = ex.world.tool_mass * 9.81
        assert abs(np.linalg.norm(f) - weight) < 0.15 * weight and f[2] > 0.9 * weight, f
        arm_stats = arm.stats()
    finally:
        for dev in (arm, ft):
            try:
                dev.close()
            except Exception:  # noqa: BLE001
                pass
        final = hw.stop()
        hw.kill()
    r = final["rsi"]
    print(f"\nRSI cell: {final['cycles']} cycles in {final['wall_s']:.2f} s ({final['rate_hz']:.0f} Hz), late packets "
          f"{r['late_packets']}, replies {r['replies']}, applied {r['applied']}, max AK {r['max_ak_deg']}; driver "
          f"{arm_stats}; CAN {final['can_ft']}")
    assert final["arm"] == "rsi" and 200 < final["rate_hz"] < 300
    assert r["validation_failures"] == 0, r["failures"]
    assert r["applied"] > 100 and r["max_ak_deg"][0] > 2.0 and r["max_ak_deg"][5] > 5.0  # 0.05 rad, 0.1 rad
    assert final["can_ft"]["calibration_queries"] >= 9 and final["can_ft"]["requests"] >= 300
    assert final["can_ft"]["socketcand"]["malformed"] == 0
