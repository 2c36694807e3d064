"""Benchmark of one EKF estimation step, against the same step through filterpy's ExtendedKalmanFilter.

The step: constant-twist prediction, then one update with the 8 landmark points (raw pixels, undistorted
first), the force direction n_h (tangent-plane rows) and the contact constraint — models, Jacobians,
per-item gates, joint update. The baseline does the same arithmetic with the same model kernels and the
same gates, but lets ``filterpy.kalman.ExtendedKalmanFilter`` do ``predict`` and ``update(z, HJacobian, Hx, R)``
on the 12-dimensional error state (x reset to 0 before, injected into the nominal state after).
Ours is the step the stack runs (the compiled kernel of pbvic/estimation/compiled.py where numba serves),
timed beside the Python reference step. All run in the same process on the same measurement sequence, taking
turns by blocks of steps, with the garbage collector disabled in the timed loops.
"""

from __future__ import annotations

import gc
import math
import time

import numpy as np

from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import quat_exp_unchecked, quat_mul_unchecked, quat_to_rot_unchecked, rot_to_quat
from pbvic.stats import percentiles

from .ekf import EKFConfig, ObjectPoseEKF, propagate_unchecked
from .measurements import constraint_row_unchecked, force_normal_unchecked, image_points_unchecked
from .study import O_TRUE, R_TRUE, study_camera
from .surfaces import Plane

__all__ = ["bench_ekf_step", "time_both"]


def _measurements(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    cam = study_camera()
    uv0 = cam.project(O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T)
    uv = uv0 + rng.normal(0.0, math.sqrt(2.5), (n, 8, 2))
    nh = R_TRUE[:, 2] + rng.normal(0.0, math.sqrt(5e-4), (n, 3))
    nh /= np.linalg.norm(nh, axis=1)[:, None]
    pq = O_TRUE + rng.normal(0.0, 1e-3, (n, 3))
    return cam, uv0, uv, nh, pq


class _FilterpyStep:
    """The same error-state step, with filterpy doing predict/update."""

    def __init__(self, ekf_template: ObjectPoseEKF):
        from filterpy.kalman import ExtendedKalmanFilter

        t = ekf_template
        self.cfg, self.cam, self.surf, self.lm = t.cfg, t.camera, t.surface, t.landmarks_o
        self.kf = ExtendedKalmanFilter(dim_x=12, dim_z=19)
        self.kf.P = t.P.copy()
        self.kf.Q = t._Qd.copy()
        self.x = t.x.copy()
        self.thr1, self.thr2 = t._thr1, t._thr2
        self.F = np.eye(12)

    def step(self, uv, n_meas, p_q, dt):
        cfg, kf, x = self.cfg, self.kf, self.x
        # nominal propagation and F (as in ObjectPoseEKF.predict)
        F = self.F
        propagate_unchecked(x, dt, F)
        kf.F = F
        kf.x = np.zeros(12)
        kf.predict()
        P = kf.P[:6, :6]
        o, R = x[0:3], quat_to_rot_unchecked(x[3:7])
        # models and Jacobians (same kernels), gates (same formulas)
        meas = self.cam._undistort(uv)
        pred, J, z = image_points_unchecked(o, R, self.lm, self.cam, False)
        nu = meas - pred
        S = J @ P @ J.transpose(0, 2, 1) + cfg.pixel_var * np.eye(2)
        d2 = np.einsum("ni,nij,nj->n", nu, np.linalg.inv(S), nu)
        acc = (d2 <= self.thr2) & (z > cfg.z_min)
        rows, zs, hs, rv = [J[acc].reshape(-1, 6)], [meas[acc].ravel()], [pred[acc].ravel()], [np.full(2 * acc.sum(), cfg.pixel_var)]
        n_pred, Jh, r, _ = force_normal_unchecked(o, R, p_q, self.surf)
        B = np.linalg.svd(n_pred[None, :])[2][1:]
        Hn = B @ Jh
        Sn = Hn @ P @ Hn.T + cfg.normal_var * np.eye(2)
        e = B @ (n_meas - n_pred)
        if e @ np.linalg.solve(Sn, e) <= self.thr2:
            rows.append(Hn)
            zs.append(B @ n_meas)
            hs.append(B @ n_pred)
            rv.append(np.full(2, cfg.normal_var))
        hc = constraint_row_unchecked(n_pred, r)
        g = self.surf._signed_distance(R.T @ r)
        if (cfg.tip_radius - g) ** 2 / (hc @ P @ hc + cfg.contact_var) <= self.thr1:
            rows.append(hc[None, :])
            zs.append(np.array([cfg.tip_radius]))
            hs.append(np.array([g]))
            rv.append(np.array([cfg.contact_var]))
        Hp = np.vstack(rows)
        H = np.hstack([Hp, np.zeros((Hp.shape[0], 6))])
        zv, hv = np.concatenate(zs), np.concatenate(hs)
        kf.update(zv, lambda _x: H, lambda _x: hv, R=np.diag(np.concatenate(rv)))
        kf.P = 0.5 * (kf.P + kf.P.T)
        dx = kf.x
        x[0:3] += dx[0:3]
        x[7:13] += dx[6:12]
        q = quat_mul_unchecked(quat_exp_unchecked(dx[3:6]), x[3:7])
        x[3:7] = q / np.linalg.norm(q)


def _timed(steps: dict, reps: int, warmup: int, block: int = 100) -> dict:
    """µs per call of each ``steps[name](k)`` (k: the measurement index), taking turns by ``block`` calls so that a
    change of the shared machine's load falls on all of them alike; the garbage collector off while timed."""
    clock = time.perf_counter_ns
    ts = {name: np.empty(reps) for name in steps}
    gc_was = gc.isenabled()
    try:
        for fn in steps.values():
            for k in range(warmup):
                fn(k)
        gc.collect()
        gc.disable()
        for start in range(0, reps, block):
            for name, fn in steps.items():
                t = ts[name]
                for i in range(start, min(start + block, reps)):
                    t0 = clock()
                    fn(warmup + i)
                    t[i] = clock() - t0
    finally:
        if gc_was:
            gc.enable()
    return {name: t * 1e-3 for name, t in ts.items()}


def _filter(cam, camera_bias: str = "none", compiled: bool | None = None) -> ObjectPoseEKF:
    ekf = ObjectPoseEKF(cam, Plane(), PAPER_LANDMARKS_O, EKFConfig(camera_bias=camera_bias), compiled=compiled)
    ekf.initialize(O_TRUE + np.array([0.004, -0.003, 0.006]), rot_to_quat(R_TRUE))
    return ekf


def _step_of(ekf, uv, nh, pq):
    dt = ekf.cfg.dt
    return lambda k: ekf.step(uv[k], n_h=nh[k], p_q=pq[k], dt=dt)


def time_both(reps: int = 2000, warmup: int = 200, seed: int = 0):
    """Time both steps on the same sequence; returns (ours µs, filterpy µs, final states, final Ps). Ours is
    the step the stack runs (compiled where numba serves)."""
    cam, _, uv, nh, pq = _measurements(reps + warmup, seed)
    ekf = _filter(cam)
    base = _FilterpyStep(ekf)
    dt = ekf.cfg.dt
    out = _timed({"ours": _step_of(ekf, uv, nh, pq), "filterpy": lambda k: base.step(uv[k], nh[k], pq[k], dt)},
                 reps, warmup)
    return out["ours"], out["filterpy"], (ekf.x.copy(), base.x.copy()), (ekf.P.copy(), base.kf.P.copy())


def bench_ekf_step(reps: int = 2000, warmup: int = 200) -> dict:
    """``{"ekf_step_us": {"p50","p99","n"}, "ekf_step_filterpy_us": …, "ekf_step_camera_bias_us": …}``: the step
    the stack runs (compiled where numba serves, ``"compiled"`` says which), the filterpy baseline, the 18-state
    step; beside each of ours its ``"reference"`` (the Python step) in the same interleaved run, and
    ``"vs_filterpy"``: filterpy's p50 over its p50. ``python_ref_us``: the interpreter's speed right now."""
    from pbvic.control.bench import python_ref_us

    reps, warmup = int(reps), int(warmup)
    cam, _, uv, nh, pq = _measurements(reps + warmup, 0)
    ours = _filter(cam)
    base = _FilterpyStep(ours)
    dt = ours.cfg.dt
    t = _timed({"ours": _step_of(ours, uv, nh, pq), "reference": _step_of(_filter(cam, compiled=False), uv, nh, pq),
                "filterpy": lambda k: base.step(uv[k], nh[k], pq[k], dt)}, reps, warmup)
    fp = percentiles(t["filterpy"])
    step, ref = percentiles(t["ours"]), percentiles(t["reference"])
    step.update(compiled=ours.compiled, vs_filterpy=fp["p50"] / step["p50"], python_ref_us=python_ref_us(),
                reference={**ref, "vs_filterpy": fp["p50"] / ref["p50"]})
    # the same step with the 6 camera-bias states (18 error states), as the simulation runs it
    cam, _, uv, nh, pq = _measurements(reps + warmup, 1)
    tb = _timed({"ours": _step_of(_filter(cam, "pose"), uv, nh, pq),
                 "reference": _step_of(_filter(cam, "pose", compiled=False), uv, nh, pq)}, reps, warmup)
    bias = {**percentiles(tb["ours"]), "reference": percentiles(tb["reference"])}
    return {"ekf_step_us": step, "ekf_step_filterpy_us": fp, "ekf_step_camera_bias_us": bias}


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench_ekf_step(), indent=2))
