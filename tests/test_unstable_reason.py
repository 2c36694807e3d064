"""A run that fails says why by its first cause, not by a consequence of it (lockstep, the features camera):
an estimator that never produced an estimate is not "contact lost during the hold"; a run that ends before
its hold is not stable."""

from __future__ import annotations

from pbvic.config import parse_scenario
from pbvic.report import summarise
from pbvic.runtime.lockstep import run_experiment

TASK = {"start_height_m": 0.03, "depth_m": 0.03, "cruise_speed_m_per_s": 0.01, "acceleration_m_per_s2": 0.02,
        "hold_s": 1.0, "retract": False, "settle_s": 0.3}


def _scenario(**extra):
    data = {"name": "reason", "seed": 11, "task": dict(TASK), "camera": {"render": False}}
    data.update(extra)
    return parse_scenario(data)


def test_an_estimator_that_never_initialises_is_named_as_the_cause():
    # every landmark hidden from the start: frames arrive, no first frame initialises the filter
    scn = _scenario(duration_s=4.0, faults=[{"kind": "occlusion", "start_s": 0.0, "end_s": 100.0,
                                             "landmarks": list(range(8))}])
    log = run_experiment(scn)
    s = summarise(log)
    assert s["stable"] is False
    reason = s["unstable_reason"]
    assert reason.startswith("the estimator never produced an estimate: "), reason
    fails = log.extra["estimator"]["init_failures"]
    assert fails > 50 and f"{fails} first frames failed to initialise it" in reason, reason
    # and why the last one failed
    assert reason.endswith("(the last: 0 landmarks in view (4 needed))"), reason
    assert log.extra["estimator"]["init_failure_reason"] == "0 landmarks in view (4 needed)"
    assert "hold" not in reason


def test_why_a_rendered_first_frame_failed_is_kept():
    """On images: a frame without the pattern (every dot occluded) names the blobs it found."""
    import numpy as np

    from pbvic.runtime.lockstep import build_experiment
    from pbvic.types import CameraFrame, Status

    scn = _scenario(duration_s=1.0, camera={"render": True})
    task = build_experiment(scn, True).estimation
    blank = np.full((scn.camera.height, scn.camera.width), 200, dtype=np.uint8)
    assert task.step(CameraFrame(1, 1, Status.OK, blank)) is None
    assert task.init_failures == 1 and task.init_failure_reason.startswith("0 blobs found in the image"), (
        task.init_failure_reason)


def test_a_run_that_ends_before_its_hold_is_not_stable_and_says_where_it_was():
    log = run_experiment(_scenario(duration_s=3.0))  # the hold starts at about 5.6 s
    s = summarise(log)
    assert s["stable"] is False
    assert s["unstable_reason"].startswith("the task did not reach the hold (phase "), s["unstable_reason"]
    assert "at the end, t = 3.0 s" in s["unstable_reason"], s["unstable_reason"]


def test_a_run_that_holds_is_stable():
    s = summarise(run_experiment(_scenario()))
    assert s["stable"] is True, s["unstable_reason"]


def test_a_trip_is_the_first_cause_unless_it_tripped_on_the_estimate_that_never_came():
    import numpy as np

    from pbvic.report import RunLog, never_held

    # "wait" throughout
    log = RunLog("r", "r", ["vision"], "constraint", 30.0, t=np.linspace(0.0, 4.0, 5), phase=np.ones(5, dtype=int))
    arm = {"reason": "arm_stale", "detail": "no valid arm state for 0.053 s > arm_max_age 0.05 s"}
    log.extra = {"safety": {"trip": arm}, "estimator": {"frames": 0, "init_failures": 0}}
    assert never_held(log) == ("the task did not reach the hold: safety trip (arm_stale: no valid arm state for "
                               "0.053 s > arm_max_age 0.05 s)")
    log.extra["safety"]["trip"] = {"reason": "estimate_stale", "detail": "no estimate"}
    assert never_held(log) == "the estimator never produced an estimate: no camera frame reached it"
    log.extra = {"task": "idle"}
    log.t_est = np.zeros(3)
    assert never_held(log) == "the task did not reach the hold: it was never started (start_task)"
    log.extra = {"tared": False}
    assert "the F/T was never tared" in never_held(log)
    log.extra = {"controller_holds": {"estimate_stale": 12}}
    assert never_held(log) == ("the task did not reach the hold (phase wait at the end, t = 4.0 s): the controller "
                               "held 12 ticks for a stale estimate (3 estimates reached it)")


import pytest  # noqa: E402


@pytest.mark.parametrize("kind,radius,rpy", [("plane", 0.1, [10, 0, 0]), ("sphere", 0.05, [10, 0, 0]),
                                             ("sphere", 0.05, [-30, 0, 0]), ("sphere", 0.02, [21, -21, 0]),
                                             ("sphere", 0.05, [0, 30, 0])])
def test_tilted_plates_and_small_spheres_initialise_from_rendered_images(kind, radius, rpy):
    """Issue 17: a 5 cm sphere tilted 10° never initialised (every first frame failed): the planar PnP (IPPE) of
    OpenCV 5.1 returns NaN for that view of the pattern, and the first frame now falls back to SQPnP. Rendered
    images, the detector and the association as a run uses them; the first estimate within a second, near the
    truth."""
    import math

    import numpy as np
    from scipy.spatial.transform import Rotation

    scn = _scenario(duration_s=1.2, camera={"render": True},
                    object={"kind": kind, "radius_m": radius, "rpy_deg": rpy})
    log = run_experiment(scn, render=True)
    assert log.t_est.size and log.t_est[0] <= 1.0, log.extra["estimator"]
    assert log.extra["estimator"]["init_failures"] <= 2
    assert np.linalg.norm(log.o_est[0] - log.o_true[0]) < 0.03
    rot = Rotation.from_quat(log.q_est[0][[1, 2, 3, 0]]).inv() * Rotation.from_quat(log.q_true[0][[1, 2, 3, 0]])
    # tilted 30° away from the camera the first pose is the weakest (measured 5.6 mm, 3.1°); the filter then
    # corrects it frame by frame
    assert math.degrees(rot.magnitude()) < 4.0
