"""Recordings, `pbvic record`, `pbvic monitor` and `pbvic plot`: typed MCAP channels whose messages equal what
was published, malformed payloads counted and never fatal, a live monitor session, figures from a lockstep
recording and from a recorded live stream, and a clean MCAP after SIGTERM.

The live tests run ``tests/live_keyspace.py`` in a child process: it publishes the runtime's whole key space
over a ZenohBus listening on an ephemeral loopback port (see its docstring for the story it tells)."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from rich.console import Console

import live_keyspace as live
from pbvic import cli
from pbvic.wire import messages as m
from pbvic.wire.zenoh_config import free_tcp_port
from pbvic.telemetry.monitor import MonitorState
from pbvic.telemetry.plot import load_runs, plot_recording, tare
from pbvic.telemetry.record import BusRecorder
from pbvic.telemetry.recording import (UNTYPED_SCHEMA, Recorder, read_messages, read_recording, recording_channels,
                                       recording_metadata)
from pbvic.telemetry.topics import BUS_KEYS, SIM_CONTROL, SIM_ESTIMATE, SIM_RUN

ROOT = Path(__file__).resolve().parents[1]
PUBLISHER = str(Path(live.__file__).resolve())
ALL_KEYS = list(BUS_KEYS)


def pbvic(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pbvic.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def publisher(ep: str, *extra: str, seconds: float = 2.5) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, PUBLISHER, "--listen", ep, "--robot", "live", "--seconds", str(seconds),
                             *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"{proc.args} did not finish in {timeout} s:\n{out}\n{err}")
    return proc.returncode, out, err


def published(stdout: str) -> dict[str, int]:
    """The publisher's last line: messages sent per key."""
    line = [ln for ln in stdout.splitlines() if ln.startswith("done ")][-1]
    return {k: int(n) for k, n in (kv.split("=") for kv in line.split()[1:])}


# --- Recorder ----------------------------------------------------------------------------------------------------
def test_recorder_typed_schema_per_topic(tmp_path):
    path = tmp_path / "typed.mcap"
    est = m.Estimate.json_schema()
    with Recorder(path, {"who": "test", "n": 3}) as rec:
        rec.write("a/estimate", 10, {"x": 1}, schema=est, publish_ns=99)
        rec.write("a/estimate", 20, {"x": 2})  # the topic keeps its schema
        rec.write("b/plain", 15, {"y": np.float64(2.5), "v": np.arange(2), "ok": np.bool_(True)})
        rec.write("c/estimate", 30, {"x": 3}, schema=m.Estimate.json_schema())  # equal schema: shared
        with pytest.raises(ValueError, match="'a/estimate'.*pbvic.Estimate.*pbvic.Timing"):
            rec.write("a/estimate", 40, {}, schema=m.Timing.json_schema())
        with pytest.raises(ValueError, match="JSON schema of an object"):
            rec.channel("d", {"type": "array"})
    ch = recording_channels(path)
    assert ch["a/estimate"].schema_name == "pbvic.Estimate" and ch["a/estimate"].schema == json.loads(json.dumps(est))
    assert ch["a/estimate"].message_count == 2 and ch["a/estimate"].message_encoding == "json"
    assert ch["b/plain"].schema_name == "pbvic.json" and ch["b/plain"].schema == UNTYPED_SCHEMA
    assert ch["c/estimate"].schema_name == "pbvic.Estimate"
    msgs = list(read_messages(path))
    assert [t for _, t, _, _ in msgs] == [10, 15, 20, 30]
    assert msgs[0] == ("a/estimate", 10, 99, {"x": 1}) and msgs[2][2] == 20  # publish time defaults to t_ns
    assert msgs[1][3] == {"y": 2.5, "v": [0, 1], "ok": True}
    assert list(read_recording(path, topics=["c/estimate"])) == [("c/estimate", 30, {"x": 3})]
    assert recording_metadata(path)["pbvic"] == {"who": "test", "n": "3"}


def test_recording_channels_needs_a_closed_file(tmp_path):
    rec = Recorder(tmp_path / "open.mcap")
    rec.write("x", 1, {"a": 1})
    rec._file.flush()
    with pytest.raises(ValueError, match="not closed"):
        recording_channels(tmp_path / "open.mcap")
    rec.close()
    assert recording_channels(tmp_path / "open.mcap")["x"].message_count == 1


# --- BusRecorder, in process --------------------------------------------------------------------------------------
def keyspace_messages(n_per_key: int = 3):
    """(key, message) of every type, deterministic (the live publisher's), stamped 1 ms apart."""
    out = []
    t = 1_000_000_000
    for key in ALL_KEYS:
        for seq in range(n_per_key):
            t += 1_000_000
            out.append((key, live.message(key, seq, t)))
    return out


def test_bus_recorder_types_values_and_rejects(tmp_path):
    from drivers import frames_codec

    path = tmp_path / "bus.mcap"
    msgs = keyspace_messages()
    with Recorder(path) as rec:
        br = BusRecorder(rec, "r1", images=True)
        for i, (key, msg) in enumerate(msgs):
            assert br.ingest(key, msg.encode(), receive_ns=5 + i)
        assert not br.ingest("ft/wrench", b"garbage that is long enough to have a header", 0)
        assert not br.ingest("ft/wrench", msgs[0][1].encode(), 0)  # an ArmState on the wrench key
        assert not br.ingest("estimator/pose", msgs[-1][1].encode()[:-1], 0)  # truncated
        img = live.image(7)
        assert br.ingest("camera/frame", frames_codec.encode(img, 7, 123_456_789_012), 0)
        assert not br.ingest("camera/frame", frames_codec.encode(img, 8, 1)[:-3], 0)
        assert not br.ingest("camera/frame", frames_codec.encode(np.zeros((2, 2, 3), np.uint16), 9, 1), 0)
        assert br.ingest("custom/thing", msgs[0][1].encode(), 0)  # an unknown key keeps its first type
        assert not br.ingest("custom/thing", msgs[-1][1].encode(), 0)
        br.on_alive("control", True)
        br.flush_alive()
        report = br.report
    ch = recording_channels(path)
    for key in ALL_KEYS:
        info = ch[f"pbvic/r1/{key}"]
        assert info.schema_name == f"pbvic.{BUS_KEYS[key].__name__}" and info.message_count == 3
        assert info.schema == json.loads(json.dumps(BUS_KEYS[key].json_schema()))
    assert ch["pbvic/r1/camera/frame"].schema_name == "foxglove.RawImage"
    assert ch["pbvic/r1/alive"].schema_name == "pbvic.Alive"
    got = {}
    for topic, t, pub, doc in read_messages(path):
        got.setdefault(topic, []).append((t, pub, doc))
    for i, (key, msg) in enumerate(msgs):
        t, pub, doc = [g for g in got[f"pbvic/r1/{key}"] if g[2].get("seq") == msg.seq][0]
        assert doc == json.loads(json.dumps(msg.to_dict())) and t == msg.t_ns and pub == 5 + i
        jsonschema.validate(doc, BUS_KEYS[key].json_schema())
        assert type(msg).from_dict(doc).encode() == msg.encode()  # the recording is exact
    (t, _, frame), = got["pbvic/r1/camera/frame"]
    assert t == 123_456_789_012 and frame["timestamp"] == {"sec": 123, "nsec": 456_789_012}
    assert (frame["width"], frame["height"], frame["encoding"], frame["step"]) == (32, 24, "bgr8", 96)
    assert base64.b64decode(frame["data"]) == img.tobytes()
    assert report.decode["ft/wrench"].rejected == {"magic": 1, "msgtype": 1}
    assert report.decode["estimator/pose"].rejected == {"size": 1}
    assert report.decode["camera/frame"].rejected == {"size": 1, "encoding": 1}
    assert report.decode["custom/thing"].rejected == {"msgtype": 1}
    assert report.total_rejected == 6 and report.written["ft/wrench"] == 3
    assert "ft/wrench" in report.text() and "magic: 1, msgtype: 1" in report.text()


def test_bus_recorder_skips_images_unless_asked(tmp_path):
    from drivers import frames_codec

    with Recorder(tmp_path / "noimg.mcap") as rec:
        br = BusRecorder(rec, "r1")
        assert not br.ingest("camera/frame", frames_codec.encode(live.image(0), 0, 1), 0)
    assert br.report.images_skipped == 1 and "--images" in br.report.text()
    assert "pbvic/r1/camera/frame" not in recording_channels(tmp_path / "noimg.mcap")


# --- MonitorState, in process -------------------------------------------------------------------------------------
def flat(text: str) -> str:
    """Whitespace runs as one space: the columns' widths are the view's business."""
    return " ".join(text.split())


def render_text(state: MonitorState) -> str:
    with open(os.devnull, "w") as sink:
        console = Console(width=160, record=True, file=sink)
        console.print(state.render())
    return flat(console.export_text())


def test_monitor_state_shows_every_stream():
    clock = [100.0]
    state = MonitorState("r1", "tcp/127.0.0.1:1", clock=lambda: clock[0])
    state.alive_changed("control", True)
    for key in ALL_KEYS:
        for seq in (0, 1, 60):  # 60: in contact, holding; 2..59 missing: gaps
            clock[0] += 0.001
            state.ingest(key, live.message(key, seq, 10**9 + seq).encode())
    state.ingest("ft/wrench", b"garbage that is long enough to have a header")
    state.ingest("ft/wrench", b"x")
    state.alive_changed("control", False)
    text = render_text(state)
    for needle in ("phase hold", "contact yes", "[+0.00, +0.00, +30.00] |f| = 30.00 N",
                   "σ [mm] [1.00, 2.00, 3.00]", "σ [deg] [0.573, 1.146, 1.719]", "error vs truth 0.50 mm",
                   "7 of 8 seen", "control DOWN", "process control DOWN", "ft/wrench: rejected (magic)",
                   "decode failures 2", "control 61000 0 0 40/300/800/1200 0.10 25/60", "estimation 61000",
                   "arm/state ArmState", "3 0 58", "F/T raw [N, N·m] [+0.80, -0.40, +2.50]"):
        assert needle in text, (needle, text)
    assert state.gaps["arm/state"] == 58 and state.stats["ft/wrench"].rejected == {"magic": 1, "short": 1}
    assert "2 (magic 1, short 1)" in text
    with open(os.devnull, "w") as sink:  # a wide terminal: control and estimate side by side
        console = Console(width=200, record=True, file=sink)
        console.print(state.render(width=200))
    lines = console.export_text().splitlines()
    assert any(ln.startswith("Control ") and "Estimate" in ln for ln in lines)
    assert any("phase" in ln and "position [m]" in ln for ln in lines)


def test_monitor_counts_holds_and_faults():
    state = MonitorState("r1")
    base = live.message("control/status", 60, 1)
    for i, (reason, fault) in enumerate([("", False), ("estimate_stale", False), ("estimate_stale", False), ("", False),
                                         ("estimate_stale", False), ("shutdown", True)]):
        s = m.ControlStatus(i, i, base.lifecycle, base.phase, True, reason, fault, base.p_d, base.p_r, base.h_e,
                            base.m_e)
        state.ingest("control/status", s.encode())
    assert state.holds == {"estimate_stale": 2, "shutdown": 1} and state.faults == 1
    text = render_text(state)
    assert "estimate_stale ×2" in text and "controller fault" in text and "held shutdown fault YES" in text


def test_monitor_serves_foxglove_over_websocket():
    """A Foxglove client (the WebSocket protocol, subprotocol foxglove.sdk.v1) sees one channel per key with
    its schema, the frame transforms and the image channel, and receives the monitor's messages."""
    import asyncio
    import struct

    import websockets

    from pbvic.telemetry.foxglove_bridge import FoxgloveBridge

    bridge = FoxgloveBridge("r1", port=0)
    state = MonitorState("r1", bridge=bridge)
    try:
        for key in ALL_KEYS:
            state.ingest(key, live.message(key, 0, 10**9).encode())
        est = live.message("estimator/pose", 5, 2_000_000_123)

        async def client():
            async with websockets.connect(f"ws://127.0.0.1:{bridge.port}", subprotocols=["foxglove.sdk.v1"]) as ws:
                channels = {}
                while len(channels) < len(ALL_KEYS) + 2:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
                    if msg["op"] == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
                pose = channels["/pbvic/r1/estimator/pose"]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": pose["id"]}]}))
                for _ in range(200):  # until the subscription is in place: then a message arrives
                    await asyncio.sleep(0.01)
                    state.ingest("estimator/pose", est.encode())
                    try:
                        data = await asyncio.wait_for(ws.recv(), 0.05)
                    except asyncio.TimeoutError:
                        continue
                    if isinstance(data, bytes):
                        return channels, data
                raise AssertionError("no message on the subscription")

        channels, data = asyncio.run(client())
    finally:
        bridge.close()
    for key, cls in BUS_KEYS.items():
        c = channels[f"/pbvic/r1/{key}"]
        assert c["schemaName"] == f"pbvic.{cls.__name__}" and c["encoding"] == "json"
        assert json.loads(c["schema"]) == json.loads(json.dumps(cls.json_schema()))
    assert channels["/pbvic/r1/tf"]["schemaName"] == "foxglove.FrameTransform"
    assert channels["/pbvic/r1/camera/image"]["schemaName"] == "foxglove.RawImage"
    op, sub_id, log_time = struct.unpack_from("<BIQ", data)
    assert (op, sub_id, log_time) == (1, 7, est.t_ns)
    assert json.loads(data[13:]) == json.loads(json.dumps(est.to_dict()))
    assert state.bridge_errors == 0 and bridge.logged > len(ALL_KEYS)


# --- plot, in process ---------------------------------------------------------------------------------------------
def test_tare_uses_the_first_free_samples():
    t = np.arange(0, 2, 0.01)
    v = np.tile([1.0, 2.0, 3.0], (t.size, 1))
    v[t >= 1.0] += [0, 0, -30]
    free = (t >= 0.2) & (t < 1.0)
    v[t < 0.2] += 100.0  # not free: never used
    f0, window = tare(t, v, free)
    assert np.allclose(f0, [1, 2, 3]) and window == pytest.approx((0.2, 0.5))
    assert tare(t, v, np.zeros(t.size, bool)) == (None, None)


def synthetic_live_recording(path: Path, seconds: float = 2.0) -> None:
    """What `pbvic record` writes for the live publisher's story, made in process."""
    with Recorder(path) as rec:
        br = BusRecorder(rec, "live")
        items = []
        for key, rate in live.RATES.items():
            for seq in range(int(seconds * rate)):
                t_ns = 5 * 10**9 + int(round(seq / rate * 1e9))
                items.append((t_ns, key, live.message(key, seq, t_ns).encode()))
        for t_ns, key, payload in sorted(items, key=lambda x: x[0]):
            br.ingest(key, payload, t_ns)


def test_live_run_from_a_recording(tmp_path):
    path = tmp_path / "live.mcap"
    synthetic_live_recording(path)
    (log,) = load_runs(path, force_expected_N=30.0)
    assert log.extra["live"] and log.name == "live" and log.measurements == ["vision", "contact"]
    assert np.allclose(log.extra["tare"]["force_N"], live.BIAS_F, atol=0.01)  # the ripple averages out
    assert np.allclose(log.extra["tare"]["torque_Nm"], live.BIAS_T)
    assert log.extra["tare"]["window_s"][0] == 0.0 and log.extra["tare"]["window_s"][1] == pytest.approx(0.3, abs=0.0021)
    hold = log.t >= 1.0
    assert np.allclose(log.f_sensor[hold], [0, 0, -30], atol=0.011) and np.allclose(log.f_sensor[~hold], 0, atol=0.011)
    assert set(log.phase[hold].tolist()) == {m.PHASES.index("hold")} and log.phase[0] == m.PHASES.index("wait")
    assert log.hold_window == pytest.approx((1.0, 1.98)) and log.force_expected_N == 30.0
    assert log.t_est.size == int(2.0 * live.RATES["estimator/pose"])
    assert np.allclose(log.offset_err, live.EST_OFFSET_M) and np.allclose(log.normal_err, 0.0)
    written = plot_recording(path, tmp_path / "fig")
    assert [p.name for p in written] == ["live_force_moment.png", "estimate_error.png"]
    assert all(p.stat().st_size > 10_000 for p in written)


def test_live_run_without_the_sensor_uses_the_status(tmp_path):
    path = tmp_path / "status_only.mcap"
    with Recorder(path) as rec:
        br = BusRecorder(rec, "r2")
        for seq in range(100):
            br.ingest("control/status", live.message("control/status", seq, 10**9 + seq * 20_000_000).encode(), 0)
    (log,) = load_runs(path)
    assert "control/status" in log.extra["force_source"] and math.isnan(log.force_expected_N)
    assert np.allclose(log.f_sensor[log.t >= 1.0], [0, 0, 30]) and log.t_est.size == 0
    assert [p.name for p in plot_recording(path, tmp_path)] == ["r2_force_moment.png"]


# --- plot from a pbvic sim recording ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory):
    from test_sim_closed_loop import short

    from pbvic.runtime.lockstep import run_experiment

    path = tmp_path_factory.mktemp("sim") / "recording.mcap"
    with Recorder(path) as rec:
        log = run_experiment(short(["vision", "force", "joint"]), name="fusion", recorder=rec,
                             topic_prefix="short/fusion", duration_s=9.0)
    return path, log


def test_sim_recording_is_typed_and_carries_the_run(sim_recording):
    path, log = sim_recording
    ch = recording_channels(path)
    assert {t: c.schema_name for t, c in ch.items()} == {
        "short/fusion/run": "pbvic.sim.Run", "short/fusion/control": "pbvic.sim.Control",
        "short/fusion/estimate": "pbvic.sim.Estimate",
        # what pbvic replay runs again: the raw inputs and the outputs, as the bus's typed messages
        "short/fusion/input/joint": "pbvic.ArmState", "short/fusion/input/wrench": "pbvic.WrenchSample",
        "short/fusion/input/frame": "pbvic.Features", "short/fusion/output/command": "pbvic.JointCommand",
        "short/fusion/output/estimate": "pbvic.Estimate"}
    assert ch["short/fusion/control"].message_count == log.t.size == 9000
    (_, t, run), = read_recording(path, topics=["short/fusion/run"])
    assert t == 0 and run["name"] == "fusion" and run["measurements"] == ["vision", "force", "joint"]
    assert run["force_expected_N"] == log.force_expected_N and run["hold_window_s"] == list(log.hold_window)
    assert run["hold_start_s"] == log.extra["hold_start_s"] is not None
    for topic, schema in (("short/fusion/run", SIM_RUN), ("short/fusion/control", SIM_CONTROL),
                          ("short/fusion/estimate", SIM_ESTIMATE)):
        jsonschema.Draft202012Validator.check_schema(schema)
        for _, _, doc in list(read_recording(path, topics=[topic]))[:50]:
            jsonschema.validate(doc, schema)


def test_sim_recording_gives_back_the_run(sim_recording, tmp_path):
    path, ref = sim_recording
    (log,) = load_runs(path)
    assert (log.name, log.scenario, log.measurements, log.force_expected_N) == (
        ref.name, ref.scenario, ref.measurements, ref.force_expected_N)
    assert np.allclose(log.t, ref.t, rtol=0, atol=1e-9) and np.array_equal(log.phase, ref.phase)
    for k in ("f_sensor", "m_sensor", "f_contact_true", "n_true", "o_est", "q_est", "offset_err", "normal_err"):
        assert np.array_equal(getattr(log, k), getattr(ref, k)), k  # JSON floats round-trip exactly
    assert log.hold_window == ref.hold_window
    out = tmp_path / "figs"
    assert cli.main(["plot", str(path), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["estimate_error.png", "short__fusion_force_moment.png"]


# --- command-line errors ------------------------------------------------------------------------------------------
def test_plot_errors_exit_2(tmp_path, capsys):
    assert cli.main(["plot", str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap: no such file" in capsys.readouterr().err
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all" * 10)
    assert cli.main(["plot", str(tmp_path / "junk.mcap")]) == 2
    assert "not a readable MCAP recording" in capsys.readouterr().err
    with Recorder(tmp_path / "empty.mcap") as rec:
        rec.write("something/else", 1, {"a": 1})
    assert cli.main(["plot", str(tmp_path / "empty.mcap")]) == 2
    assert "no run to plot" in capsys.readouterr().err
    assert cli.main(["plot", str(tmp_path / "empty.mcap"), "--force-expected", "nan"]) == 2
    assert "--force-expected" in capsys.readouterr().err


def test_record_and_monitor_usage_errors_exit_2(tmp_path, capsys):
    assert cli.main(["record", str(tmp_path / "x.mcap"), "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert cli.main(["monitor", "--once", "--window", "0"]) == 2
    assert "--window" in capsys.readouterr().err
    assert cli.main(["monitor", "--once", "--connect", "tcp/10.1.2.3:7447"]) == 2
    assert "not loopback" in capsys.readouterr().err and not (tmp_path / "x.mcap").exists()
    assert cli.main(["record", str(tmp_path / "x.mcap"), "--connect", "nonsense"]) == 2
    assert "bad zenoh endpoint 'nonsense'" in capsys.readouterr().err
    kept = tmp_path / "kept.mcap"
    kept.write_bytes(b"an earlier recording")
    assert cli.main(["record", str(kept), "--duration", "1"]) == 2
    assert "not overwritten without --force" in capsys.readouterr().err
    assert kept.read_bytes() == b"an earlier recording"
    assert cli.main(["monitor", "--robot", "a/b", "--once"]) == 2
    assert "robot name" in capsys.readouterr().err
    assert cli.main(["monitor", "--once", "--foxglove", "70000"]) == 2
    assert "--foxglove: expected a TCP port" in capsys.readouterr().err
    assert cli.main(["monitor", "--once", "--foxglove", "0", "--foxglove-host", "0.0.0.0"]) == 2
    assert "not loopback" in capsys.readouterr().err
    import socket

    with socket.socket() as busy:  # a port taken: the Foxglove server cannot start, said so
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        from pbvic.wire.bus import ZenohBus

        with ZenohBus("fx", listen=[ep]):
            port = str(busy.getsockname()[1])
            assert cli.main(["monitor", "--once", "--connect", ep, "--robot", "fx", "--foxglove", port]) == 2
    assert f"cannot serve Foxglove on 127.0.0.1:{port}" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["record", "monitor"])
def test_an_endpoint_that_does_not_answer_is_named_within_5_s(command, tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    args = [str(tmp_path / "x.mcap"), "--duration", "1"] if command == "record" else ["--once"]
    t0 = time.monotonic()
    code, _, err = finish(pbvic(command, *args, "--connect", ep), 30)
    assert code == 1 and ep in err and "did not answer" in err, err
    assert time.monotonic() - t0 < 5.0 + 3.0  # + the interpreter's start on a loaded machine
    assert not (tmp_path / "x.mcap").exists()


# --- live: a child process publishes the key space ----------------------------------------------------------------
def test_monitor_session_shows_live_values():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = publisher(ep, "--malformed", "--images", seconds=6.0)
    try:
        code, out, err = finish(pbvic("monitor", "--once", "--window", "3", "--connect", ep, "--robot", "live",
                                      "--foxglove", "0"), 60)
    finally:
        pub.kill()
        pub.communicate()
    assert code == 0, err
    text = flat(out)
    assert "Foxglove WebSocket on ws://127.0.0.1:" in err
    for needle in ("robot live", "Foxglove ws://127.0.0.1:", "control up", "estimation up", "phase hold", "contact yes",
                   "|f| = 30.00 N", "F/T raw", "-27.50]", "position [m] [+0.8600, +0.0000, +0.3005]",
                   "σ [mm] [1.00, 2.00, 3.00]", "error vs truth 0.50 mm", "7 of 8 seen", "32×24",
                   "control/status ControlStatus", "ft/wrench: rejected (magic)", "40/300/800/1200"):
        assert needle in text, (needle, out)


@pytest.fixture(scope="module")
def live_recording(tmp_path_factory):
    """`pbvic record` of the live publisher (with malformed payloads and images): path, stderr, sent counts."""
    path = tmp_path_factory.mktemp("live") / "live.mcap"
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = publisher(ep, "--malformed", "--images", seconds=2.5)
    rec = pbvic("record", str(path), "--connect", ep, "--robot", "live", "--duration", "7", "--images")
    code_pub, out_pub, err_pub = finish(pub, 60)
    code, _, err = finish(rec, 60)
    assert code_pub == 0, err_pub
    assert code == 0, err
    return path, err, published(out_pub)


def test_record_read_back_typed_and_equal(live_recording):
    path, err, sent = live_recording
    ch = recording_channels(path)
    for key in ALL_KEYS:
        info = ch[f"pbvic/live/{key}"]
        assert info.schema_name == f"pbvic.{BUS_KEYS[key].__name__}" and info.schema["type"] == "object"
        assert info.schema["properties"].keys() == BUS_KEYS[key].json_schema()["properties"].keys()
    assert ch["pbvic/live/camera/frame"].schema_name == "foxglove.RawImage"
    by_key: dict[str, list] = {}
    for topic, t, pub_ns, doc in read_messages(path):
        by_key.setdefault(topic.removeprefix("pbvic/live/"), []).append((t, pub_ns, doc))
    for key in ALL_KEYS:
        docs = sorted(by_key[key], key=lambda x: x[2]["seq"])
        seqs = [d["seq"] for _, _, d in docs]
        # the publisher waited for the recorder: the stream is there from its first message, in order
        assert seqs[0] == 0 and seqs == sorted(set(seqs)) and seqs[-1] == sent[key] - 1, key
        assert len(seqs) >= 0.9 * sent[key], (key, len(seqs), sent[key])  # DROP under load may lose a few
        for t, pub_ns, doc in docs:
            assert doc == json.loads(json.dumps(live.message(key, doc["seq"], doc["t_ns"]).to_dict())), key
            assert t == doc["t_ns"] and 0 <= pub_ns - t < 10 * 10**9  # publish time: received after the stamp
    frames = by_key["camera/frame"]
    assert frames and all(base64.b64decode(d["data"]) == live.image(d["seq"]).tobytes() for _, _, d in frames)
    alive = [(d["name"], d["alive"]) for _, _, d in by_key["alive"]]
    assert set(alive) == {("control", True), ("estimation", True), ("control", False), ("estimation", False)}
    # the malformed payloads: counted per key in the report and the file's metadata, the stream went on
    stats = json.loads(recording_metadata(path)["pbvic.record"]["rejected"])
    n_bad = sum(1 for s in range(sent["ft/wrench"]) if s % 50 == 25)
    assert set(stats) == {"ft/wrench"} and 0.9 * n_bad <= stats["ft/wrench"]["magic"] <= n_bad
    assert "ft/wrench" in err and "magic:" in err and "sequence gaps" in err


def test_plot_from_a_recorded_live_stream(live_recording, tmp_path):
    path, _, _ = live_recording
    (log,) = load_runs(path)
    assert np.allclose(log.extra["tare"]["force_N"], live.BIAS_F, atol=0.01)
    assert np.allclose(log.f_sensor[log.phase == m.PHASES.index("hold")], [0, 0, -30], atol=0.011)
    assert np.allclose(log.offset_err, live.EST_OFFSET_M)
    code, out, err = finish(pbvic("plot", str(path), "--out", str(tmp_path), "--force-expected", "30"), 120)
    assert code == 0, err
    assert out.split() == [str(tmp_path / "live_force_moment.png"), str(tmp_path / "estimate_error.png")]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_leaves_a_complete_mcap(sig, tmp_path):
    path = tmp_path / "stopped.mcap"
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = publisher(ep, seconds=30.0)
    rec = pbvic("record", str(path), "--connect", ep, "--robot", "live")
    try:
        assert pub.stdout.readline().strip() == "ready", pub.stderr.read() if pub.poll() is not None else ""
        time.sleep(1.5)
        assert rec.poll() is None
        rec.send_signal(sig)
        code, _, err = finish(rec, 20)
    finally:
        pub.kill()
        pub.communicate()
    assert code == 0, err
    ch = recording_channels(path)  # the summary is there: the file was finished
    assert ch["pbvic/live/ft/wrench"].message_count > 100 and ch["pbvic/live/estimator/pose"].message_count > 5
    assert sum(1 for _ in read_messages(path)) == sum(c.message_count for c in ch.values())
    assert "wrote" in err and str(path) in err
