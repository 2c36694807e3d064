"""The compiled estimation step (pbvic/estimation/compiled.py) against the Python reference of
pbvic/estimation/ekf.py: the same state, covariance and step report (items used, rejected and dropped, d², NIS,
rows, the contact rows' state) to 1e-12 over sequences of steps — vision alone, with force and contact (plane,
sphere, both contact models), with the camera-bias states, with a gated-out landmark, with landmarks missing
or invalid, after initialisation from points; which configurations it covers. The closed-loop press in lockstep
with PBVIC_COMPILED on and off, for every kernel at once, is in tests/test_compiled.py."""

import math

import numpy as np
import pytest

from pbvic.estimation import compiled
from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF
from pbvic.estimation.study import O_TRUE, R_TRUE, study_camera
from pbvic.estimation.surfaces import Ellipsoid, Plane, Sphere
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import rot_exp, rot_to_quat

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")

SPHERE = Sphere(center_o=(0.0, 0.0, -0.1), radius=0.1)  # through the object origin, outward normal +z_o there


def _pair(surface=None, **cfg):
    cam = study_camera()
    surf = surface or Plane()
    comp = ObjectPoseEKF(cam, surf, PAPER_LANDMARKS_O, EKFConfig(**cfg), compiled=True)
    ref = ObjectPoseEKF(cam, surf, PAPER_LANDMARKS_O, EKFConfig(**cfg), compiled=False)
    assert comp.compiled and not ref.compiled
    for f in (comp, ref):
        f.initialize(O_TRUE + np.array([0.004, -0.003, 0.006]), rot_to_quat(rot_exp([0.01, -0.005, 0.0]) @ R_TRUE))
    return comp, ref, cam


def _same(comp, ref, rc, rr):
    """State, covariance (relative to its largest entry), camera bias and report equal to 1e-12."""
    assert (rc.used, rc.rejected, rc.dropped, rc.dof) == (rr.used, rr.rejected, rr.dropped, rr.dof)
    assert (rc.contact_enabled, rc.n_h_reversed, rc.contact_model) == (rr.contact_enabled, rr.n_h_reversed,
                                                                      rr.contact_model)
    assert rc.d2.keys() == rr.d2.keys()
    for k, v in rr.d2.items():
        assert abs(rc.d2[k] - v) <= 1e-12 * max(1.0, abs(v)), (k, rc.d2[k], v)
    assert abs(rc.nis - rr.nis) <= 1e-12 * max(1.0, rr.nis)
    assert np.abs(comp.x - ref.x).max() <= 1e-12
    dP = np.abs(comp.P - ref.P)
    assert dP.max() <= 1e-12 * np.abs(ref.P).max(), dP.max()
    # entry by entry, relative to its standard deviations: rounding differences amplified by cancellation
    assert (dP <= 1e-10 * np.sqrt(np.outer(np.diag(ref.P), np.diag(ref.P)))).all()
    assert np.abs(comp.b_t - ref.b_t).max() <= 1e-12 and np.abs(comp.R_b - ref.R_b).max() <= 1e-12
    assert (comp._contact_enabled, comp._contact_reject_run, comp.n_h_reversed) == (
        ref._contact_enabled, ref._contact_reject_run, ref.n_h_reversed)


def _truth_uv(cam):
    return cam.project(O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T)


def _run(comp, ref, steps, seed=0, points=True, contact=True, dt=None, edit=None):
    """``steps`` steps of both filters on the same noisy measurements; ``edit(k, uv, n_h, p_q)`` may change
    them. Returns the reference's reports."""
    rng = np.random.default_rng(seed)
    uv0 = _truth_uv(comp.camera)
    reps = []
    for k in range(steps):
        uv = uv0 + rng.normal(0.0, math.sqrt(2.5), uv0.shape) if points else None
        n_h = R_TRUE[:, 2] + rng.normal(0.0, math.sqrt(5e-4), 3)
        n_h = n_h / np.linalg.norm(n_h) if contact else None
        p_q = O_TRUE + rng.normal(0.0, 1e-3, 3) if contact else None
        if edit is not None:
            uv, n_h, p_q = edit(k, uv, n_h, p_q)
        step_dt = dt(k) if callable(dt) else dt
        rc = comp.step(uv, n_h=n_h, p_q=p_q, dt=step_dt)
        rr = ref.step(uv, n_h=n_h, p_q=p_q, dt=step_dt)
        _same(comp, ref, rc, rr)
        reps.append(rr)
    return reps


def test_vision_only():
    comp, ref, _ = _pair()
    reps = _run(comp, ref, 40, contact=False)
    assert np.mean([r.n_points for r in reps]) > 7.5 and all(r.dof == 2 * r.n_points for r in reps)


@pytest.mark.parametrize("surface", [None, SPHERE], ids=["plane", "sphere"])
@pytest.mark.parametrize("model", ["constraint", "paper"])
def test_vision_force_and_contact(surface, model):
    comp, ref, _ = _pair(surface, contact_model=model)
    reps = _run(comp, ref, 40, seed=1)
    both = sum("n_h" in r.used and "contact" in r.used for r in reps)
    # the paper's δ_hq reuses the noisy normal at the tip's 0.86 m lever: it soon fails its gate, then is disabled
    assert both > 30 if model == "constraint" else both >= 1 and any("contact" in r.rejected for r in reps)


@pytest.mark.parametrize("bias", ["pose", "translation"])
def test_camera_bias_filter(bias):
    comp, ref, _ = _pair(camera_bias=bias)
    assert comp.P.shape == ((18, 18) if bias == "pose" else (15, 15))
    _run(comp, ref, 30, seed=2)
    _run(comp, ref, 20, seed=3, contact=False)  # the bias learnt in contact kept after it
    assert np.abs(ref.b_t).max() > 0.0


def test_a_gated_out_landmark():
    def outlier(k, uv, n_h, p_q):
        uv[3] += 40.0  # far outside its gate
        return uv, n_h, p_q

    comp, ref, _ = _pair(camera_bias="pose")
    reps = _run(comp, ref, 20, seed=4, edit=outlier)
    assert all("pt3" in r.rejected and "pt3" not in r.used and r.d2["pt3"] > ref._thr2 for r in reps)


def test_missing_and_invalid_landmarks_and_measurements():
    def holes(k, uv, n_h, p_q):
        uv[[1, 6]] = np.nan  # not seen
        if k % 3 == 0:
            uv[2, 0] = np.inf  # invalid
        if k % 4 == 1:
            n_h = np.array([np.nan, 0.0, 1.0])
        if k % 5 == 2:
            p_q = np.array([np.nan, 0.0, 0.0])
        if k % 7 == 3:
            p_q = None  # contact lost
        if k % 9 == 4:
            uv = None
        return uv, n_h, p_q

    for model in ("constraint", "paper"):
        comp, ref, _ = _pair(contact_model=model)
        reps = _run(comp, ref, 40, seed=5, edit=holes)
        assert reps[0].dropped["pt1"] == "not_seen" and reps[0].dropped["pt2"] == "invalid"
        assert {r.dropped.get("n_h") for r in reps} >= {"invalid", "no_tip_point"}


def test_rejected_contact_rows_disable_them_until_the_contact_is_lost():
    def faults(k, uv, n_h, p_q):
        if 5 <= k < 12:
            n_h = -n_h  # reversed
        if 8 <= k < 14:
            p_q = p_q + 0.02 * R_TRUE[:, 2]  # 2 cm off the surface: the contact row fails its gate
        if k == 16:
            p_q = None
        return uv, n_h, p_q

    comp, ref, _ = _pair()
    reps = _run(comp, ref, 24, seed=6, edit=faults)
    assert any(r.n_h_reversed for r in reps) and not reps[10].contact_enabled
    assert reps[12].dropped["contact"] == "disabled" and reps[20].contact_enabled
    assert ref.n_h_reversed > 0


def test_intervals_updates_alone_and_undistorted_points():
    comp, ref, cam = _pair(camera_bias="pose")
    _run(comp, ref, 12, seed=7, dt=lambda k: (0.038, 0.076, 0.0, 0.02)[k % 4])
    uv = cam.undistort_points(_truth_uv(cam))
    for _ in range(3):
        _same(comp, ref, comp.update(uv, points_undistorted=True), ref.update(uv, points_undistorted=True))
        _same(comp, ref, comp.update(n_h=R_TRUE[:, 2], p_q=O_TRUE), ref.update(n_h=R_TRUE[:, 2], p_q=O_TRUE))
        _same(comp, ref, comp.step(), ref.step())  # a prediction alone
    far = _truth_uv(cam) + 1e4  # every landmark out of view
    _same(comp, ref, comp.step(far), ref.step(far))
    # arrays of another kind (a Fortran-ordered P, read-only or strided measurements) are copied, not compiled for
    for f in (comp, ref):
        f.P = np.asfortranarray(f.P)
    uv = np.asfortranarray(_truth_uv(cam))
    uv.flags.writeable = False
    n_h = np.array([[R_TRUE[0, 2], 0.0], [R_TRUE[1, 2], 0.0], [R_TRUE[2, 2], 0.0]])[:, 0]
    _same(comp, ref, comp.step(uv, n_h=n_h, p_q=O_TRUE), ref.step(uv, n_h=n_h, p_q=O_TRUE))
    assert len(compiled.ekf_step.signatures) == 1


@pytest.mark.parametrize("bias", ["none", "pose"])
def test_after_initialisation_from_points(bias):
    comp, ref, cam = _pair(camera_bias=bias)
    uv = _truth_uv(cam) + np.random.default_rng(8).normal(0.0, math.sqrt(2.5), (8, 2))
    uv[5] = np.nan
    for f in (comp, ref):
        f.initialize_from_points(uv, pose_cov_from_pnp=True)
    _run(comp, ref, 25, seed=9)


def test_validation_is_the_references():
    comp, ref, cam = _pair()
    uv = _truth_uv(cam)
    for f in (comp, ref):
        for bad in (dict(points_uv=uv[:7]), dict(n_h=[0.0, 1.0], p_q=O_TRUE), dict(p_q=np.zeros((3, 1))),
                    dict(dt=-0.01), dict(dt=float("nan"))):
            with pytest.raises(ValueError):
                f.step(**bad)
    fresh = ObjectPoseEKF(cam, Plane(), PAPER_LANDMARKS_O, compiled=True)
    with pytest.raises(ValueError):
        fresh.step(uv)


def test_which_filters_the_kernel_covers(monkeypatch):
    cam = study_camera()
    make = lambda surf=Plane(), compiled=None, **cfg: ObjectPoseEKF(cam, surf, PAPER_LANDMARKS_O,  # noqa: E731
                                                                     EKFConfig(**cfg), compiled=compiled)
    assert make().compiled and make(SPHERE).compiled and make(camera_bias="pose").compiled
    # outside the kernel: the reference, or a refusal when the kernel is required
    for kw in (dict(surf=Ellipsoid(semi_axes=(0.1, 0.2, 0.3))), dict(normal_mode="full"),
               dict(undistort_first=False)):
        assert not make(**kw).compiled
        with pytest.raises(ValueError, match="compiled EKF"):
            make(compiled=True, **kw)
    assert not make(compiled=False).compiled
    monkeypatch.setenv("PBVIC_COMPILED", "0")
    assert not make().compiled
    assert make(compiled=True).compiled
    monkeypatch.delenv("PBVIC_COMPILED")
    monkeypatch.setattr(compiled, "AVAILABLE", False)  # a machine without numba runs the reference
    assert not make().compiled
    with pytest.raises(ValueError, match="numba is not installed"):
        make(compiled=True)
