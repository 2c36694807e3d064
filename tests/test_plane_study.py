"""The static-plane study of MATH §4.2 (fixed seeds): what vision, n_h and the contact row do to the
plane-offset error when the filter's camera is badly calibrated, outlier gating, and consistency with
half of the landmarks hidden. Prints its numbers (pytest -s)."""

import numpy as np
import pytest
from scipy.stats import chi2

from pbvic.estimation.study import plane_study_table, run_plane_study

SEEDS = range(5)


@pytest.fixture(scope="module")
def table():
    t = plane_study_table(seeds=SEEDS, n_frames=200)
    print("\nplane study, filter camera +1 % focal, 0.15° rotation (mean of 5 seeds):")
    for k, v in t.items():
        print(f"  {k:14s} offset {v['offset_err_mm']:6.2f} mm (filter 3σ {v['offset_3sigma_mm']:5.2f})  "
              f"tilt {v['tilt_err_deg']:5.2f}°  contact rejected {v['contact_rows_rejected']:4d}  "
              f"disabled steps {v['contact_disabled_steps']:4d}")
    return t


def test_vision_only_leaves_millimetres_of_offset(table):
    assert table["vision"]["offset_err_mm"] > 3.0
    # the calibration bias is not in the filter's covariance: the error exceeds the filter's 3σ
    assert table["vision"]["offset_err_mm"] > table["vision"]["offset_3sigma_mm"]


def test_constraint_brings_offset_under_a_millimetre(table):
    c = table["constraint"]
    assert c["offset_err_mm"] < 1.0
    assert c["offset_err_mm"] < 0.2 * table["vision"]["offset_err_mm"]
    assert c["contact_disabled_steps"] == 0
    # gate false alarms at the nominal 1 %: 5 runs × 200 steps × 2 contact items
    assert c["contact_rows_rejected"] < 0.02 * 2000


def test_paper_delta_hq_variant(table):
    """[P]'s δ_hq (correct prediction n̂ᵀô + r_s, measured n_measᵀp_q with Π = 1e-6): its true variance is
    ~3.7e-4 m² at 0.86 m from the base axis (MATH §4.2), so with the gate on it is rejected and the
    contact rows are disabled after 4 steps; without the gate (as in [P]) it lies between vision and the
    constraint."""
    p, pu = table["paper"], table["paper_ungated"]
    assert p["contact_disabled_steps"] > 0.9 * 1000
    assert table["constraint"]["offset_err_mm"] < pu["offset_err_mm"] < table["vision"]["offset_err_mm"]
    assert pu["offset_err_mm"] > 3 * table["constraint"]["offset_err_mm"]


def test_paper_variant_is_worse_than_vision_with_perfect_calibration():
    t = {m: np.mean([abs(run_plane_study(m, seed=s, calib_error=False, **kw).offset_err_m) for s in SEEDS]) * 1e3
         for m, kw in (("vision", {}), ("constraint", {}))}
    from pbvic.estimation.ekf import EKFConfig

    t["paper_ungated"] = 1e3 * np.mean([abs(run_plane_study("paper", seed=s, calib_error=False,
                                                            config=EKFConfig(gate_contact_rows=False)).offset_err_m)
                                        for s in SEEDS])
    print("\nperfect calibration offsets [mm]:", {k: round(v, 2) for k, v in t.items()})
    assert t["constraint"] < t["vision"] < t["paper_ungated"]


def test_outliers_are_rejected_by_the_gate():
    rs = [run_plane_study("constraint", seed=s, outlier_every=37, outlier_px=40.0) for s in SEEDS]
    inj = sum(r.outliers_injected for r in rs)
    rej = sum(r.outliers_rejected for r in rs)
    false = sum(r.false_rejections for r in rs)
    print(f"\noutliers: {rej}/{inj} rejected, {false} clean point items rejected of {5 * 200 * 8}")
    assert inj == 25 and rej == inj
    assert false < 0.02 * 5 * 200 * 8
    assert max(abs(r.offset_err_m) for r in rs) < 1e-3


@pytest.mark.parametrize("mode", ["vision", "constraint"])
def test_consistent_with_half_the_points_hidden(mode):
    """Correct calibration, landmarks 0–3 hidden from frame 20: NIS per dof over the run matches a gated
    χ² (the 0.99 gate removes the tail: E[d²|d² ≤ 9.21]/2 = 0.944 for a 2-dof item) and the final NEES
    averaged over seeds is not overconfident; the offset error lies within the filter's 3σ."""
    rs = [run_plane_study(mode, seed=s, calib_error=False, hide=[0, 1, 2, 3], hide_from=20) for s in range(10)]
    nis = sum(r.nis_sum for r in rs)
    dof = sum(r.dof_sum for r in rs)
    nees = np.mean([r.nees_final for r in rs])
    print(f"\n{mode}: NIS/dof {nis / dof:.3f} over {dof} rows, mean final NEES {nees:.2f} (6 dof)")
    assert 0.90 < nis / dof < 1.0 + 3 * np.sqrt(2.0 / dof)
    assert nees < chi2.ppf(0.995, 60) / 10
    assert all(abs(r.offset_err_m) < 3 * r.offset_sigma_m for r in rs)


def test_hidden_points_with_calibration_error_report():
    """With the unknown calibration error the pose is biased (NEES far above 6: the bias is not in P), but
    the contact rows keep the offset at the contact point within the filter's 3σ."""
    rs = [run_plane_study("constraint", seed=s, hide=[0, 1, 2, 3], hide_from=20) for s in SEEDS]
    print("\ncalibration error, 4 hidden: offset [mm] / 3σ / NEES:",
          [(round(1e3 * r.offset_err_m, 2), round(3e3 * r.offset_sigma_m, 2), round(r.nees_final, 1)) for r in rs])
    assert all(abs(r.offset_err_m) < 3 * r.offset_sigma_m for r in rs)
    assert all(r.false_rejections < 0.03 * 200 * 8 for r in rs)
