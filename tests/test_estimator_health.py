"""The estimator's health verdict on synthetic EKF step reports: innovation statistics over the window,
covariance bounds, fewer than 4 landmarks for longer than the configured time."""

import math

import numpy as np
import pytest

from pbvic.estimation.ekf import StepReport
from pbvic.estimation.health import EstimatorHealth, HealthParams
from pbvic.types import EstimatorVerdict

T = 0.038  # camera period [s]
P_OK = np.diag([1e-6] * 3 + [1e-4] * 3)  # σ 1 mm, 0.57°


def report(points=8, nis_per_row=1.0, rejected=(), contact=False):
    used = [f"pt{i}" for i in range(points)] + (["n_h", "contact"] if contact else [])
    dof = 2 * points + (3 if contact else 0)
    d2 = {u: 1.0 for u in used}
    d2.update({r: 30.0 for r in rejected})
    return StepReport(used=used, rejected=list(rejected), d2=d2, nis=nis_per_row * dof, dof=dof)


def feed(h, n, t0=0.0, P=P_OK, **kw):
    v = None
    for k in range(n):
        v = h.update(t0 + k * T, report(**kw), P)
    return v


def test_a_consistent_filter_is_ok():
    h = EstimatorHealth()
    assert h.verdict is EstimatorVerdict.OK  # before any step
    assert feed(h, 100, nis_per_row=1.1) is EstimatorVerdict.OK
    assert h.nis_per_row == pytest.approx(1.1) and h.rejected_share == 0.0
    assert h.counts == {"OK": 100, "DEGRADED": 0, "FAILED": 0}


def test_innovations_too_large_over_the_window_fail_and_recover_once_out_of_it():
    h = EstimatorHealth()
    feed(h, 50)
    v = feed(h, 4, t0=50 * T, nis_per_row=12.0)  # a burst: 4 of the 27 steps in the 1 s window
    assert v is EstimatorVerdict.OK and h.nis_per_row == pytest.approx((4 * 12.0 + 23) / 27)
    v = feed(h, 2, t0=54 * T, nis_per_row=12.0)  # 6 of 27: 3.4 per row
    assert v is EstimatorVerdict.FAILED and "NIS 3.44 per row over 1 s > 3" in h.reason
    assert h.worst is EstimatorVerdict.FAILED and "NIS" in h.worst_reason
    v = feed(h, 30, t0=56 * T)  # the burst leaves the 1 s window
    assert v is EstimatorVerdict.OK and h.nis_per_row == pytest.approx(1.0)


def test_too_few_rows_are_not_judged():
    h = EstimatorHealth(HealthParams(min_rows=20))
    assert feed(h, 2, points=4, nis_per_row=9.0) is EstimatorVerdict.OK  # 16 rows in the window


def test_most_items_rejected_fail():
    h = EstimatorHealth()
    feed(h, 30)
    v = feed(h, 30, t0=30 * T, points=3, rejected=("pt3", "pt4", "pt5", "pt6", "pt7"))
    assert v is EstimatorVerdict.FAILED and "rejected" in h.reason and h.rejected_share > 0.5


def test_fewer_than_four_landmarks_for_longer_than_the_time_degrade_then_recover():
    h = EstimatorHealth(HealthParams(landmark_loss_time=1.0))
    feed(h, 10)
    t0 = 10 * T
    # contact rows and 3 points: still consistent, but the pose is not observable from the image
    verdicts = [h.update(t0 + k * T, report(points=3, contact=True), P_OK) for k in range(40)]
    k_first = verdicts.index(EstimatorVerdict.DEGRADED)
    assert (k_first + 1) * T > 1.0 >= k_first * T  # the first step more than 1 s after the last good one
    assert "fewer than 4 landmarks" in h.reason
    assert h.update(t0 + 40 * T, report(points=4), P_OK) is EstimatorVerdict.OK


def test_the_covariance_bounds():
    h = EstimatorHealth(HealthParams(position_std_max=0.02, orientation_std_max=math.radians(5.0)))
    assert feed(h, 3, P=np.diag([1e-4] * 3 + [1e-4] * 3)) is EstimatorVerdict.OK  # 10 mm, 0.57°
    P = np.diag([1e-6, 1e-6, 0.03**2, 1e-4, 1e-4, 1e-4])
    assert h.update(1.0, report(), P) is EstimatorVerdict.FAILED and "position σ 30.0 mm > 20 mm" in h.reason
    P = np.diag([1e-6] * 3 + [math.radians(6.0) ** 2, 1e-4, 1e-4])
    assert h.update(1.1, report(), P) is EstimatorVerdict.FAILED and "orientation σ 6.00° > 5°" in h.reason
    P = P_OK.copy()
    P[0, 0] = np.nan
    assert h.update(1.2, report(), P) is EstimatorVerdict.FAILED and "not finite" in h.reason
    assert h.update(1.3, report(), P_OK) is EstimatorVerdict.OK


def test_reset_forgets_the_history():
    h = EstimatorHealth()
    feed(h, 40, nis_per_row=10.0)
    assert h.verdict is EstimatorVerdict.FAILED
    h.reset()
    assert h.verdict is EstimatorVerdict.OK and h.steps == 0 and h.worst is EstimatorVerdict.OK


@pytest.mark.parametrize("kw, name", [({"window": 0.0}, "window"), ({"nis_max": -1.0}, "nis_max"),
                                      ({"rejected_max": 1.5}, "rejected_max"), ({"min_landmarks": 9}, "min_landmarks"),
                                      ({"min_rows": 2.5}, "min_rows"), ({"landmark_loss_time": float("inf")},
                                                                        "landmark_loss_time")])
def test_bad_params_name_the_field(kw, name):
    with pytest.raises(ValueError, match=name):
        HealthParams(**kw)


def test_the_verdict_is_a_small_int():
    assert [int(v) for v in EstimatorVerdict] == [0, 1, 2]
    assert EstimatorVerdict(2) is EstimatorVerdict.FAILED
