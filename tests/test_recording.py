import numpy as np

from pbvic.telemetry.recording import Recorder, read_recording


def test_round_trip_in_log_time_order(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, {"scenario": "x"}) as rec:
        for i in range(5):
            rec.write("control/state", 1000 * i, {"q": np.arange(3) * i, "phase": "approach"})
        rec.write("estimator/pose", 2500, {"o": np.array([1.0, 2.0, 3.0])})
    msgs = list(read_recording(path))
    assert [t for _, t, _ in msgs] == sorted(t for _, t, _ in msgs)
    assert msgs[0] == ("control/state", 0, {"q": [0, 0, 0], "phase": "approach"})
    assert ("estimator/pose", 2500, {"o": [1.0, 2.0, 3.0]}) in msgs
    assert len(list(read_recording(path, topics=["estimator/pose"]))) == 1
