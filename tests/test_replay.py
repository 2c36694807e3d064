"""`pbvic replay` of a lockstep recording: the recorded raw inputs through the same stack again give the
same joint commands and estimates, bit for bit (feature-level camera); a rendered run replays its
controller; bad paths are clear errors."""

import subprocess
import sys

import pytest


from pbvic.cli import main
from pbvic.config import ConfigError
from pbvic.runtime.replay import replay_recording

SCENARIO = """name = "short"
seed = 11
[task]
start_height_m = 0.02
depth_m = 0.02
cruise_speed_m_per_s = 0.02
acceleration_m_per_s2 = 0.05
hold_s = 1.0
retract = false
settle_s = 0.3
[camera.calibration_error]
translation_mm = [0.0, 0.0, -12.0]
rotation_deg = [0.3, 0.0, 0.0]
focal_pct = 1.0
[[experiments]]
name = "vision"
measurements = ["vision"]
[[experiments]]
name = "fusion"
measurements = ["vision", "force", "joint"]
"""


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    (d / "short.toml").write_text(SCENARIO)
    assert main(["sim", str(d / "short.toml"), "--no-render", "--no-progress", "--out", str(d / "out")]) == 0
    return d / "out" / "recording.mcap"


def test_a_lockstep_recording_replays_bit_exact(recording):
    results = replay_recording(recording)
    assert [r.prefix for r in results] == ["short/vision", "short/fusion"]
    for r in results:
        assert r.ticks > 3000 and r.commands_compared == r.ticks
        assert r.estimator_replayed and r.estimates_compared > 100
        assert r.max_command_diff_rad == 0.0 and r.max_estimate_diff_m == 0.0 and r.max_estimate_diff_quat == 0.0
        assert r.exact and not r.notes


def test_the_command_reports_bit_exact(recording):
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "replay", str(recording)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("bit-exact") == 2


def test_a_rendered_run_replays_its_controller(tmp_path):
    (tmp_path / "short.toml").write_text(SCENARIO.split("[[experiments]]")[0])
    assert main(["sim", str(tmp_path / "short.toml"), "--no-progress", "--duration", "4", "--out", str(tmp_path / "o")]) == 0
    (r,) = replay_recording(tmp_path / "o" / "recording.mcap")
    assert not r.estimator_replayed and "not replayed" in r.notes[0]
    assert r.max_command_diff_rad == 0.0 and r.commands_compared == 4000


def test_bad_paths_are_clear_errors(tmp_path, capsys):
    with pytest.raises(ConfigError, match="no such file"):
        replay_recording(tmp_path / "none.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    assert main(["replay", str(tmp_path / "junk.mcap")]) == 2
    assert "not a readable MCAP recording" in capsys.readouterr().err
    assert main(["replay", str(tmp_path)]) == 2  # a folder without a run
    assert "not a pbvic run folder" in capsys.readouterr().err


TASK = SCENARIO[SCENARIO.index("[task]"):SCENARIO.index("[camera.")]  # the short press
TWO_CAMERAS = 'name = "two"\nseed = 5\n' + TASK + """[[cameras]]
azimuth_deg = -90.0
[cameras.calibration_error]
translation_mm = [0.0, 0.0, -12.0]
rotation_deg = [0.3, 0.0, 0.0]
[[cameras]]
azimuth_deg = 90.0
phase_ms = PHASE
[cameras.calibration_error]
translation_mm = [6.0, 8.0, -6.9]
[[experiments]]
name = "fusion"
measurements = ["vision", "force", "joint"]
"""


@pytest.mark.parametrize("phase_ms", [19.0, 0.0])  # interleaved exposures, and both at the same instants
def test_a_two_camera_recording_replays_bit_exact(tmp_path, phase_ms):
    """Each camera's frames are recorded on their own topic (camera 0 on input/frame, camera i on
    input/frame/i) and replayed in lockstep's order: by exposure, the lower index first at the same instant."""
    (tmp_path / "two.toml").write_text(TWO_CAMERAS.replace("PHASE", str(phase_ms)))
    args = ["sim", str(tmp_path / "two.toml"), "--no-render", "--no-progress", "--out", str(tmp_path / "out")]
    assert main(args) == 0
    from pbvic.telemetry.recording import read_messages

    path = tmp_path / "out" / "recording.mcap"
    topics = {t for t, *_ in read_messages(path) if "/input/frame" in t}
    assert topics == {"two/fusion/input/frame", "two/fusion/input/frame/1"}, topics
    [r] = replay_recording(path)
    assert r.estimator_replayed and r.estimates_compared > 200  # both cameras' frames: ~52 estimates a second
    assert r.max_command_diff_rad == 0.0 and r.max_estimate_diff_m == 0.0 and r.max_estimate_diff_quat == 0.0
    assert r.exact and not r.notes, r.notes


def test_frames_of_a_camera_the_scenario_does_not_have_are_a_clear_error(tmp_path, capsys):
    """A recording whose frame topics name a camera beyond its scenario's (edited, or two recordings mixed):
    refused, naming the topic, exit 2 — not a traceback from the filter."""
    from pbvic.telemetry.recording import Recorder, read_messages, recording_metadata

    (tmp_path / "two.toml").write_text(TWO_CAMERAS.replace("PHASE", "19.0"))
    args = ["sim", str(tmp_path / "two.toml"), "--no-render", "--no-progress", "--duration", "2",
            "--out", str(tmp_path / "out")]
    main(args)  # 2 s: recorded, though it ends before its hold (exit 1)
    src = tmp_path / "out" / "recording.mcap"
    bad = tmp_path / "bad.mcap"
    with Recorder(bad) as rec:  # the same recording with camera 1's frames renamed camera 5's
        for name, meta in recording_metadata(src).items():
            rec.add_metadata(name, meta)
        for topic, t, _pub, msg in read_messages(src):
            rec.write(topic.replace("input/frame/1", "input/frame/5"), t, msg)
    with pytest.raises(ConfigError, match=r"input/frame/5: frames of camera 5, but the recorded scenario has 2"):
        replay_recording(bad)
    assert main(["replay", str(bad)]) == 2
    assert "input/frame/5" in capsys.readouterr().err
