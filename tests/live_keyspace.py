"""A stand-in for a running robot in tests: publishes the runtime's whole key space over a ZenohBus.

Run as a child process (``python tests/live_keyspace.py --listen EP --robot R``): it listens on EP, declares
the liveliness tokens ``control`` and ``estimation``, waits until a subscriber matches (so a recorder gets
the stream from its first message), prints ``ready`` and publishes at the runtime's rates for
``--seconds``. Every message is a deterministic function of its key, number and stamp (:func:`message`), so
a test checks what it received against what was sent. ``--malformed`` adds a payload that is not a pbvic
message on ``ft/wrench`` every 50th sample; ``--images`` publishes small camera frames.

The story it tells: free space until 1 s (phase ``wait``, then ``approach`` from 0.5 s), contact and
``hold`` from 1 s on with 30 N on the tip (sensor ``f_z`` −30 N on top of its bias), the estimate 0.5 mm
off the true plane along its normal.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pbvic.wire import messages as m  # noqa: E402
from pbvic.types import Status  # noqa: E402

#: key -> rate [Hz]
RATES = {"arm/state": 100, "ft/wrench": 500, "arm/command": 250, "control/rows": 100, "control/status": 50,
         "estimator/pose": 26, "camera/features": 26, "timing/control": 2, "timing/estimation": 2,
         "sim/truth": 100}
IMAGE_RATE = 10
CONTACT_S = 1.0
BIAS_F = np.array([0.8, -0.4, 2.5])  # the sensor's bias and the tool's weight: what a tare removes
BIAS_T = np.array([0.02, 0.01, -0.005])
PRESS_N = 30.0
P_OBJ = np.array([0.86, 0.0, 0.30])
EST_OFFSET_M = 5e-4
MALFORMED = b"not a pbvic message, and long enough for a header"


def _time(key: str, seq: int) -> float:
    return seq / RATES[key]


def message(key: str, seq: int, t_ns: int):
    """Message number ``seq`` on ``key`` stamped ``t_ns``."""
    t = _time(key, seq)
    contact = t >= CONTACT_S
    if key == "arm/state":
        return m.ArmState(t_ns, seq, Status.OK, 0.01 * np.arange(1, 7) + 1e-4 * seq, np.full(6, 0.01))
    if key == "arm/command":
        return m.JointCommand(t_ns, seq, 0.01 * np.arange(1, 7) + 1e-4 * seq)
    if key == "ft/wrench":
        ripple = 0.01 * math.sin(seq)
        f = BIAS_F + [ripple, 0.0, -PRESS_N if contact else 0.0]
        tq = BIAS_T + [0.0, 0.001 if contact else 0.0, 0.0]
        return m.WrenchSample(t_ns, seq, Status.OK, f, tq)
    if key == "control/rows":
        rows_t = t_ns - 1_000_000 * np.arange(9, -1, -1)
        p = np.tile([0.80, 0.0, 0.30 - (1e-3 if contact else -0.02)], (10, 1))
        h = np.tile([0.0, 0.0, PRESS_N if contact else 0.0], (10, 1))
        return m.ControlRows(t_ns, seq, rows_t, p, h, np.full(10, contact))
    if key == "control/status":
        phase = "hold" if contact else ("approach" if t >= 0.5 else "wait")
        return m.ControlStatus(t_ns, seq, "running", phase, contact, "", False, [0.80, 0.0, 0.27], [0.80, 0.0, 0.299],
                               [0.0, 0.0, PRESS_N if contact else 0.0], [0.0, 0.001 if contact else 0.0, 0.0],
                               1.0, 0.5, 20.0 + seq % 7)
    if key == "estimator/pose":
        P = np.diag([1e-6, 4e-6, 9e-6, 1e-4, 4e-4, 9e-4])
        return m.Estimate(t_ns, seq, Status.OK, P_OBJ + [0.0, 0.0, EST_OFFSET_M], [1.0, 0, 0, 0], P, frame_seq=seq,
                          points_used=7, contact_rows=38 if contact else 0)
    if key == "camera/features":
        pts = np.column_stack([100.0 + 10 * np.arange(8), 200.0 + np.arange(8) + 0.5 * (seq % 3)])
        pts[3] = np.nan
        return m.Features(t_ns, seq, Status.OK, pts)
    if key.startswith("timing/"):
        task = key.split("/")[1]
        return m.Timing(t_ns, seq, task, 1000 * (seq + 1), seq % 2, 0, 40.0, 300.0, 800.0, 1200.0, 0.1, 25.0, 60.0)
    if key == "sim/truth":
        return m.SimTruth(t_ns, seq, [0.0, 0.0, PRESS_N if contact else 0.0], P_OBJ, [1.0, 0, 0, 0])
    raise KeyError(key)


def image(seq: int) -> np.ndarray:
    img = np.zeros((24, 32, 3), np.uint8)
    img[:, :, 0] = seq % 256
    img[2:6, 3:9, 2] = 255
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    ap.add_argument("--robot", default="live")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--malformed", action="store_true")
    ap.add_argument("--images", action="store_true")
    a = ap.parse_args(argv)
    from pbvic.wire.bus import ZenohBus

    with ZenohBus(a.robot, listen=[a.listen]) as bus:
        tokens = [bus.alive("control"), bus.alive("estimation")]
        pubs = {k: bus.publisher(k) for k in RATES}
        frames = bus.publisher("camera/frame") if a.images else None
        if not pubs["ft/wrench"].matched(20.0):
            print("no subscriber matched within 20 s", file=sys.stderr, flush=True)
            return 1
        time.sleep(0.2)  # let every subscription of the newcomer reach us, not only the first
        print("ready", flush=True)
        t0 = time.monotonic()
        seqs = dict.fromkeys(RATES, 0)
        img_seq = 0
        while (now := time.monotonic() - t0) < a.seconds:
            for k, pub in pubs.items():
                while seqs[k] / RATES[k] <= now:
                    s = seqs[k]
                    pub.put(message(k, s, time.monotonic_ns()).encode())
                    if a.malformed and k == "ft/wrench" and s % 50 == 25:
                        pub.put(MALFORMED)
                    seqs[k] += 1
            if frames is not None and img_seq / IMAGE_RATE <= now:
                from drivers import frames_codec

                frames.put(frames_codec.encode(image(img_seq), img_seq, time.monotonic_ns()))
                img_seq += 1
            time.sleep(0.001)
        for t in tokens:
            t.close()
        time.sleep(0.2)
    print("done " + " ".join(f"{k}={n}" for k, n in seqs.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
