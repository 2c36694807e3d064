import math

import numpy as np
import pytest

from pbvic.control.planner import PlannerParams, TaskPlanner, TrapezoidProfile
from pbvic.spatial import quat_exp, quat_mul, quat_to_rot, rot_to_quat

DT = 1e-3


def test_paper_profile_timing():
    prof = TrapezoidProfile(0.10, 0.01, 0.01)
    assert not prof.triangular
    assert prof.L == pytest.approx(0.10)
    assert prof.t_c == pytest.approx(1.0)
    assert prof.t_f == pytest.approx(11.0)
    # the surface (half way, s = 0.05) is reached at 5.5 s
    assert prof.eval(5.5)[0] == pytest.approx(0.05, abs=1e-12)
    assert prof.eval(11.0) == (pytest.approx(0.10), 0.0)


@pytest.mark.parametrize("L,v,a", [(0.10, 0.01, 0.01), (0.02, 0.05, 0.1), (1.0, 0.3, 2.0), (1e-4, 0.01, 0.01)])
def test_profile_continuity_and_speed_bound(L, v, a):
    prof = TrapezoidProfile(L, v, a)
    ts = np.linspace(-0.1, prof.t_f + 0.1, 20001)
    s, sd = np.array([prof.eval(t) for t in ts]).T
    h = ts[1] - ts[0]
    assert np.all(sd <= v * (1 + 1e-12)) and np.all(sd >= 0.0)
    assert np.all(np.abs(np.diff(s)) <= v * h * (1 + 1e-9))  # continuous position
    assert np.all(np.abs(np.diff(sd)) <= a * h * (1 + 1e-9))  # continuous speed (bounded accel)
    # ṡ is the derivative of s
    np.testing.assert_allclose(np.gradient(s, h)[1:-1], sd[1:-1], atol=a * h * 2)
    assert s[0] == 0.0 and s[-1] == pytest.approx(L)
    assert np.all(np.diff(s) >= 0.0)


def test_triangular_fallback():
    prof = TrapezoidProfile(0.004, 0.01, 0.01)  # needs L ≥ v²/a = 0.01 for a cruise phase
    assert prof.triangular
    assert prof.t_c == pytest.approx(math.sqrt(0.004 / 0.01))
    assert prof.t_f == pytest.approx(2 * prof.t_c)
    assert prof.v_peak < 0.01
    assert prof.eval(prof.t_c) == (pytest.approx(0.002), pytest.approx(prof.v_peak))


@pytest.mark.parametrize("args", [(0.1, 0.0, 0.01), (0.1, -1.0, 0.01), (0.1, 0.01, 0.0), (-0.1, 0.01, 0.01),
                                  (float("nan"), 0.01, 0.01), (0.1, float("inf"), 0.01)])
def test_profile_rejects_bad_params(args):
    with pytest.raises(ValueError):
        TrapezoidProfile(*args)


@pytest.mark.parametrize("kw,name", [(dict(v_c=0.0), "v_c"), (dict(a_c=-1.0), "a_c"), (dict(t_hold=-1.0), "t_hold"),
                                     (dict(tau_filter=float("nan")), "tau_filter"), (dict(p_i_o=(0, 0)), "p_i_o"),
                                     (dict(R_o_d=np.eye(3) * 2), "R_o_d"), (dict(dt=0.0), "dt"),
                                     (dict(v_filter_max=-0.1), "v_filter_max")])
def test_planner_params_validated(kw, name):
    with pytest.raises(ValueError, match=name):
        PlannerParams(**kw)


def _run(planner, t_end, t0=0.0):
    out = []
    n = int(round(t_end / DT))
    for k in range(n + 1):
        t = t0 + k * DT
        ph = planner.step(t)
        out.append((t, ph, list(planner.p_d), list(planner.q_d), list(planner.v_d), list(planner.w_d)))
    return out


def test_phases_and_base_mapping():
    q_o = quat_exp([0.1, -0.2, 0.3])
    o = np.array([0.9, 0.1, 0.2])
    pl = TaskPlanner(PlannerParams(tau_filter=0.0, goto=False))
    assert pl.step(0.0) == "wait"
    pl.set_estimate(o, q_o)
    pl.start(1.0)
    R_o = quat_to_rot(q_o)
    out = _run(pl, 16.0, t0=1.0)
    phases = {ph: [r[0] for r in out if r[1] == ph] for ph in ("approach", "hold", "retract", "done")}
    assert min(phases["approach"]) == pytest.approx(1.0)
    # without a force to settle the hold begins as the braking reference comes within target_tol of the
    # target, √(2·tol/a_c) before the end of the motion at 12 s, and lasts t_hold from then
    t_hold0 = 12.0 - math.sqrt(2.0 * pl.params.target_tol / pl.params.a_c)
    assert min(phases["hold"]) == pytest.approx(t_hold0, abs=1.5 * DT)
    assert min(phases["retract"]) == pytest.approx(t_hold0 + 2.0, abs=1.5 * DT)
    assert min(phases["done"]) == pytest.approx(t_hold0 + 13.0, abs=1.5 * DT) if phases["done"] else True
    for t, ph, p_d, q_d, v_d, w_d in out[::250]:
        p_o = R_o.T @ (np.array(p_d) - o)
        assert abs(p_o[0]) < 1e-12 and abs(p_o[1]) < 1e-12
        assert w_d == [0.0, 0.0, 0.0]
        np.testing.assert_allclose(quat_to_rot(q_d), R_o @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
        v_o = R_o.T @ np.array(v_d)
        assert v_o[2] <= 1e-12 if ph == "approach" else True
        assert np.linalg.norm(v_d) <= 0.01 * (1 + 1e-12)
    # in object coordinates: start 0.05 above, 0 (the surface) at 5.5 s, −0.05 from 11 s (end of motion)
    z_o = {round(r[0] - 1.0, 6): (R_o.T @ (np.array(r[2]) - o))[2] for r in out}
    assert z_o[0.0] == pytest.approx(0.05)
    assert z_o[5.5] == pytest.approx(0.0, abs=1e-12)
    assert z_o[11.0] == pytest.approx(-0.05)
    assert z_o[12.5] == pytest.approx(-0.05)
    # velocity is the derivative of position
    P = np.array([r[2] for r in out])
    V = np.array([r[4] for r in out])
    np.testing.assert_allclose(np.gradient(P, DT, axis=0)[1:-1], V[1:-1], atol=2e-5)


def test_estimate_filter_time_constant_and_raw_kept():
    tau = 0.2
    pl = TaskPlanner(PlannerParams(tau_filter=tau, filter_order=1, goto=False))
    pl.set_estimate([0.0, 0.0, 0.0], [1, 0, 0, 0])
    pl.start(0.0)
    step = np.array([0.01, -0.02, 0.005])
    pl.set_estimate(step, [1, 0, 0, 0])
    n_tau = int(round(tau / DT))
    traj = []
    for k in range(5 * n_tau):
        pl.filter_step()
        traj.append(list(pl.filt_p))
    traj = np.array(traj)
    # first-order step response: 1 − e^{−t/τ} at t = τ, 2τ, ...
    for m in (1, 2, 3):
        np.testing.assert_allclose(traj[m * n_tau - 1], step * (1 - math.exp(-m)), rtol=1e-9)
    assert tuple(pl.raw_p) == tuple(step.tolist())


def test_estimate_filter_speed_limit():
    """A jump of the estimate moves the filtered estimate at most at v_filter_max, along the jump's
    direction, and it still arrives; without a limit the same jump is followed at the filter's own pace."""
    v_max = 0.003
    jump = np.array([0.0, 0.006, 0.012])  # 13.4 mm, as the first contact corrects a vision-only estimate
    fast = []
    for v in (v_max, 0.0):
        pl = TaskPlanner(PlannerParams(tau_filter=0.3, filter_order=2, v_filter_max=v, goto=False))
        pl.set_estimate([0.0, 0.0, 0.0], [1, 0, 0, 0])
        pl.start(0.0)
        pl.set_estimate(jump, [1, 0, 0, 0])
        traj = []
        for _ in range(8000):
            pl.filter_step()
            traj.append(list(pl.filt_p))
        traj = np.array(traj)
        speed = np.linalg.norm(np.diff(traj, axis=0), axis=1) / DT
        fast.append(speed.max())
        np.testing.assert_allclose(traj[-1], jump, atol=1e-9)  # converged after 8 s
        if v > 0.0:
            assert speed.max() <= v_max * (1 + 1e-9)
            assert pl.filter_limited > 1000  # 13.4 mm at 3 mm/s: most of 4.5 s
            off_line = traj - np.outer(traj @ jump / (jump @ jump), jump)
            assert np.abs(off_line).max() < 1e-12  # the limit scales the step, keeps its direction
        else:
            assert pl.filter_limited == 0
    assert fast[1] > 5 * v_max  # the unlimited filter follows much faster


def test_orientation_filter_stays_unit_and_converges():
    pl = TaskPlanner(PlannerParams(tau_filter=0.1, filter_order=1, goto=False))
    q0 = np.array([1.0, 0, 0, 0])
    pl.set_estimate([0, 0, 0], q0)
    q1 = quat_exp([0.0, 0.0, 2.5])  # large rotation: the slerp branch, not the nlerp one
    pl.set_estimate([0, 0, 0], q1)
    angles = []
    for _ in range(1500):
        pl.filter_step()
        q = np.array(pl.filt_q)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        angles.append(2 * math.atan2(np.linalg.norm(q[1:]), q[0]))
    a = np.array(angles)
    assert np.all(np.diff(a) >= -1e-12)
    assert abs(abs(np.array(pl.filt_q) @ q1) - 1.0) < 1e-10
    # geodesic first order: remaining angle after τ is e^{-1} of the initial one
    assert a[99] == pytest.approx(2.5 * (1 - math.exp(-1)), rel=1e-6)


def test_goto_phase_is_continuous_from_the_current_pose():
    pl = TaskPlanner(PlannerParams(tau_filter=0.0))
    o = np.array([0.8, 0.0, 0.1])
    pl.set_estimate(o, [1, 0, 0, 0])
    p0 = np.array([0.9, 0.1, 0.4])
    q0 = rot_to_quat(np.diag([1.0, -1.0, -1.0]))
    q0 = quat_mul(quat_exp([0.3, 0.0, 0.0]), q0)
    pl.start(0.0, p0, q0)
    assert pl.t_goto > 0
    out = _run(pl, pl.t_goto + 0.5)
    assert out[0][1] == "goto"
    np.testing.assert_allclose(out[0][2], p0, atol=1e-12)
    np.testing.assert_allclose(abs(np.array(out[0][3]) @ q0), 1.0, atol=1e-12)
    P = np.array([r[2] for r in out])
    Q = np.array([r[3] for r in out])
    assert np.all(np.linalg.norm(np.diff(P, axis=0), axis=1) <= 0.05 * DT * (1 + 1e-9))
    assert np.all(np.abs(np.abs(np.sum(Q[1:] * Q[:-1], axis=1)) - 1.0) < 1e-6)  # no orientation jump
    # at the end of goto the reference is the approach start, then the approach continues smoothly
    after = [r for r in out if r[1] == "approach"][0]
    np.testing.assert_allclose(after[2], o + [0, 0, 0.05], atol=1e-6)
    np.testing.assert_allclose(quat_to_rot(after[3]), np.diag([1.0, -1.0, -1.0]), atol=1e-9)
    # ω_d during goto is consistent with the orientation change
    k = len(out) // 3
    from pbvic.spatial import rot_log

    w_fd = rot_log(quat_to_rot(Q[k + 1]) @ quat_to_rot(Q[k - 1]).T) / (2 * DT)
    np.testing.assert_allclose(w_fd, out[k][5], atol=1e-6)


def test_start_without_estimate_rejected():
    with pytest.raises(ValueError, match="estimate"):
        TaskPlanner().start(0.0)
    with pytest.raises(ValueError, match="quaternion"):
        TaskPlanner().set_estimate([0, 0, 0], [2, 0, 0, 0])
    with pytest.raises(ValueError, match="position"):
        TaskPlanner().set_estimate([0, np.nan, 0], [1, 0, 0, 0])


def test_nonfinite_time_rejected():
    with pytest.raises(ValueError, match="t"):
        TrapezoidProfile(0.1, 0.01, 0.01).eval(float("nan"))
    pl = TaskPlanner(PlannerParams(goto=False))
    pl.set_estimate([0, 0, 0], [1, 0, 0, 0])
    pl.start(0.0)
    pl.step(1.0)
    p = list(pl.p_d)
    assert pl.step(float("nan")) == "approach" and pl.p_d == p and pl.rejected == 1


def _press(planner, t_end, o, q_o, force=None, jump_at=None, jump=None):
    """Run the task from t = 0; at ``jump_at`` the estimate moves by ``jump`` (base frame). ``force(t)``
    gives h_e (None: no force). Returns rows (t, phase, p_d, v_d)."""
    out = []
    for k in range(int(round(t_end / DT)) + 1):
        t = k * DT
        if jump_at is not None and abs(t - jump_at) < 0.5 * DT:
            planner.set_estimate(np.asarray(o) + jump, q_o)
        ph = planner.step(t, None if force is None else force(t))
        out.append((t, ph, list(planner.p_d), list(planner.v_d)))
    return out


@pytest.mark.parametrize("dz", [0.014, -0.014, 0.025])
def test_estimate_jump_in_the_approach_replans_the_rest_of_the_press(dz):
    """The first contact corrects the surface by dz along its normal: the base-frame reference does not
    jump or reverse, it never moves faster than v_c, and the press ends at the target in the corrected
    estimate |dz|/v_c earlier (surface higher: dz > 0) or later, where the hold begins."""
    q_o = quat_exp([0.05, -0.04, 0.3])
    o = np.array([0.86, 0.0, 0.3])
    R_o = quat_to_rot(q_o)
    n = R_o[:, 2]
    P = PlannerParams(tau_filter=0.0, goto=False)
    pl = TaskPlanner(P)
    pl.set_estimate(o, q_o)
    pl.start(0.0)
    out = _press(pl, 18.0, o, q_o, jump_at=4.0, jump=dz * n)
    p = np.array([r[2] for r in out])
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert steps.max() <= P.v_c * DT * (1 + 1e-9)  # no jump at the correction, never faster than v_c
    approach = [i for i, r in enumerate(out) if r[1] == "approach"]
    assert all(np.array(out[i][3]) @ n <= 1e-12 for i in approach)  # never away from the surface
    t_hold = next(r[0] for r in out if r[1] == "hold")
    t_nominal = pl.profile.t_f - math.sqrt(2.0 * P.target_tol / P.a_c)  # as when nothing moves
    assert t_hold == pytest.approx(t_nominal - dz / P.v_c, abs=0.05)
    hold = [r for r in out if r[1] == "hold"]
    target = o + dz * n + R_o @ np.array(P.p_f_o)
    assert np.abs(np.array([r[2] for r in hold]) - target).max() <= P.target_tol
    assert hold[-1][0] - hold[0][0] == pytest.approx(P.t_hold, abs=1.5 * DT)


def test_the_hold_waits_for_the_force_to_settle_and_lasts_t_hold_from_then():
    P = PlannerParams(tau_filter=0.0, goto=False, t_hold=2.0, settle_pp=1.0, settle_window=0.3)
    pl = TaskPlanner(P)
    o, q_o = np.zeros(3), np.array([1.0, 0, 0, 0])
    pl.set_estimate(o, q_o)
    pl.start(0.0)
    t_ramp_end = P.t_hold + 13.0  # the force keeps rising 2 s after the motion has ended (at 11 s)
    out = _press(pl, 20.0, o, q_o, force=lambda t: (0.0, 0.0, 5.0 * min(t, t_ramp_end) - 25.0))
    phases = [r[1] for r in out]
    seq = [ph for i, ph in enumerate(phases) if i == 0 or ph != phases[i - 1]]
    assert seq == ["approach", "settle", "hold", "retract"]
    t_settle = next(r[0] for r in out if r[1] == "settle")
    t_hold = next(r[0] for r in out if r[1] == "hold")
    assert t_settle == pytest.approx(pl.profile.t_f - math.sqrt(2.0 * P.target_tol / P.a_c), abs=2 * DT)
    # 5 N/s ramps 1.5 N over the 0.3 s window: settled once the window holds the constant force only
    assert t_ramp_end < t_hold <= t_ramp_end + P.settle_window + 0.06
    assert pl.t_hold_start == pytest.approx(t_hold, abs=DT)
    assert phases.count("hold") == pytest.approx(P.t_hold / DT, abs=1)
    assert not pl.hold_timeout


def test_a_press_that_never_settles_times_out_and_retracts():
    P = PlannerParams(tau_filter=0.0, goto=False, t_wait_max=1.5)
    pl = TaskPlanner(P)
    o, q_o = np.zeros(3), np.array([1.0, 0, 0, 0])
    pl.set_estimate(o, q_o)
    pl.start(0.0)
    out = _press(pl, 14.0, o, q_o, force=lambda t: (0.0, 0.0, 30.0 + 3.0 * math.sin(2 * math.pi * 5 * t)))
    phases = [r[1] for r in out]
    assert "hold" not in phases
    assert pl.hold_timeout
    t_retract = next(r[0] for r in out if r[1] == "retract")
    assert t_retract == pytest.approx(pl.profile.t_f + P.t_wait_max, abs=2 * DT)


@pytest.mark.parametrize("kw,name", [(dict(settle_pp=0.0), "settle_pp"), (dict(settle_window=-1.0), "settle_window"),
                                     (dict(t_wait_max=float("nan")), "t_wait_max"), (dict(target_tol=0.0), "target_tol")])
def test_hold_params_validated(kw, name):
    with pytest.raises(ValueError, match=name):
        PlannerParams(**kw)


def test_a_start_plans_on_the_newest_estimate_and_forget_drops_the_old_one():
    """Issue 15: a new task (after a finished or aborted one) is planned on the estimate of then, not on
    where the filter had got to; ``forget`` (an aborted task) drops the estimate and the start."""
    pl = TaskPlanner(PlannerParams(tau_filter=0.3, goto=False))
    pl.set_estimate([0.8, 0.0, 0.3], [1, 0, 0, 0])
    pl.start(0.0)
    for k in range(10):
        pl.step(k * DT)
    pl.set_estimate([0.85, 0.02, 0.3], [1, 0, 0, 0])  # the object moved: the filter lags behind
    pl.step(0.011)
    assert abs(pl.filt_p[0] - 0.85) > 0.04
    pl.start(1.0)  # a new task: the filter starts at the newest estimate
    assert pl.filt_p == [0.85, 0.02, 0.3] and pl.filt_q == (1.0, 0.0, 0.0, 0.0)
    pl.forget()
    assert not pl.has_estimate and not pl.started and pl.phase == "wait"
    assert pl.step(1.1) == "wait"
    with pytest.raises(ValueError, match="no object estimate"):
        pl.start(1.2)
    pl.set_estimate([0.7, -0.1, 0.25], [1, 0, 0, 0])
    pl.start(1.2)
    assert pl.filt_p == [0.7, -0.1, 0.25] and pl.started


# --- a moving object: the estimate's twist carries the filter and the path (MATH §6.5 ṗ_d) -----------------------
def _press_on_a_moving_object(v, w, ff: bool, center=(0.0, 0.0, 0.0), t_end=20.0):
    """The paper's press on a surface moving by ``v`` and turning by ``w`` (base frame, about ``center`` of the
    object frame), estimated exactly at 26 Hz and received 40 ms after its exposure. Returns per tick: time,
    phase, p_d, the true desired point (the target fixed to the true surface), w_d and v_d."""
    P = PlannerParams(velocity_feedforward=ff, goto=False, t_hold=30.0)
    pl = TaskPlanner(P)
    v, w, c = np.asarray(v, float), np.asarray(w, float), np.asarray(center, float)
    o0 = np.array([0.8, 0.0, 0.3])

    def truth(t):
        q = quat_exp(w * t)
        R = quat_to_rot(q)
        return o0 + v * t + c - R @ c, q  # the origin turns about o0 + c

    out = []
    t_est = None
    for k in range(int(t_end / DT)):
        t = k * DT
        if k % 38 == 0 and t >= 0.04:
            t_est = t - 0.04
            o, q = truth(t_est)
            w_o = w
            v_o = v + np.cross(w, o - (o0 + v * t_est + c))  # the origin's velocity about the turning point
            if not pl.has_estimate:
                pl.set_estimate(o, q, v_o, w_o, 0.04)
                pl.start(t)
            else:
                pl.set_estimate(o, q, v_o, w_o, 0.04)
        if not pl.has_estimate:
            continue
        ph = pl.step(t)
        o, q = truth(t)
        out.append((t, ph, list(pl.p_d), o + quat_to_rot(q) @ np.array(P.p_f_o), list(pl.w_d), list(pl.v_d)))
    return out


def _hold_error(out) -> np.ndarray:
    """‖p_d − the true target‖ after 15 s (in the hold)."""
    return np.array([np.linalg.norm(np.subtract(r[2], r[3])) for r in out if r[0] > 15.0])


@pytest.mark.parametrize("v", [(0.0, 0.0, 0.002), (0.0, 0.0, -0.004), (0.003, 0.0, 0.0)])
def test_the_hold_follows_a_moving_surface_without_the_filters_lag(v):
    """Carried by the estimate's velocity the reference sits on the moving target (the filter's lag v·τ and the
    path's tracking error are gone); without it, it lags by about v·τ (0.6 mm at 2 mm/s) and the online path
    never lands on the target."""
    on = _press_on_a_moving_object(v, (0.0, 0.0, 0.0), True)
    off = _press_on_a_moving_object(v, (0.0, 0.0, 0.0), False)
    assert _hold_error(on).max() < 2e-6, _hold_error(on).max()
    assert _hold_error(off).min() > 0.5 * np.linalg.norm(v) * 0.3
    assert {r[1] for r in on if r[0] > 15.0} == {"hold"}
    np.testing.assert_allclose(on[-1][5], v, atol=1e-9)  # v_d: the surface's velocity


def test_the_hold_follows_a_turning_surface_and_w_d_is_its_turn():
    """A plate turning at 3°/s about its normal through a point 5 cm from the pressed one: the reference stays
    on the turning target and turns with it."""
    w = (0.0, 0.0, math.radians(3.0))
    on = _press_on_a_moving_object((0.0, 0.0, 0.0), w, True, center=(0.05, 0.0, 0.0))
    off = _press_on_a_moving_object((0.0, 0.0, 0.0), w, False, center=(0.05, 0.0, 0.0))
    assert _hold_error(on).max() < 5e-6 < 1e-4 < _hold_error(off).max(), (_hold_error(on).max(), _hold_error(off).max())
    np.testing.assert_allclose(on[-1][4], w, atol=1e-12)
    assert off[-1][4] == [0.0, 0.0, 0.0]


def test_the_twist_is_clipped_smoothed_and_validated():
    P = PlannerParams(v_object_max=0.01, w_object_max=0.1, tau_velocity=0.5)
    pl = TaskPlanner(P)
    pl.set_estimate([0, 0, 0], [1, 0, 0, 0], [0.0, 0.03, 0.04], [0.0, 0.0, 1.0], 0.0)
    assert pl._ff_v == pytest.approx([0.0, 0.006, 0.008]) and pl._ff_w == pytest.approx([0.0, 0.0, 0.1])
    pl._set_estimate((0, 0, 0), (1, 0, 0, 0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.5)  # one τ later
    assert pl._ff_v == pytest.approx([0.0, 0.006 * math.exp(-1), 0.008 * math.exp(-1)])
    pl.set_estimate([0, 0, 0], [1, 0, 0, 0])  # no velocity: the static-scene planner
    assert not pl._ff_on and pl._ff_v == [0.0, 0.0, 0.0]
    pl.set_estimate([0, 0, 0], [1, 0, 0, 0], [0.001, 0, 0], [0, 0, 0], 0.1)
    assert pl.raw_p == pytest.approx((0.99e-4, 0.0, 0.0))  # carried from its exposure to the last tick
    for kw, match in ((dict(v=[0, 0, 0]), "both"), (dict(v=[0, np.nan, 0], w=[0, 0, 0]), "velocity"),
                      (dict(v=[0, 0, 0], w=[0, 0]), "angular velocity"), (dict(age=-1.0), "age")):
        with pytest.raises(ValueError, match=match):
            pl.set_estimate([0, 0, 0], [1, 0, 0, 0], **kw)
    with pytest.raises(ValueError, match="tau_velocity"):
        PlannerParams(tau_velocity=-1.0)
