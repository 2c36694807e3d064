"""The compiled kernels of the tick (pbvic/control/compiled.py) against their references: the chain's FK and
Jacobian against Pinocchio and against finite differences, the CLIK step against pbvic.control.clik's Python
step (the same state, counters and diagnostics to 1e-12), regular, near the wrist singularity, rate- and
position-limited."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from pbvic.control import compiled
from pbvic.control.clik import Clik, ClikParams
from pbvic.kinematics import Kinematics

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is a dependency: it must be installed")


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


@pytest.fixture(scope="module")
def chain(kin):
    return compiled.chain_of(kin)


def _fk(chain, q):
    p, R, J = np.zeros(3), np.zeros((3, 3)), np.zeros((6, chain.n))
    compiled.fk_jacobian(np.asarray(q, dtype=float), chain.R_pl, chain.p_pl, chain.axis, chain.R_tip, chain.p_tip,
                         p, R, J)
    return p, R, J


def test_fk_and_jacobian_equal_pinocchios(kin, chain):
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.uniform(kin.q_min, kin.q_max)
        p, R, J = _fk(chain, q)
        J_ref = kin.update_tip_jacobian(q)
        assert np.abs(p - kin.p_tip).max() < 1e-12
        assert np.abs(R - kin.R_tip).max() < 1e-12
        assert np.abs(J - J_ref).max() < 1e-12


def test_jacobian_against_finite_differences(kin, chain):
    rng = np.random.default_rng(4)
    h = 1e-6
    for _ in range(20):
        q = rng.uniform(kin.q_min, kin.q_max)
        p, R, J = _fk(chain, q)
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            p1, R1, _ = _fk(chain, q + dq)
            p0, R0, _ = _fk(chain, q - dq)
            v = (p1 - p0) / (2 * h)
            W = (R1 - R0) / (2 * h) @ R.T  # Ṙ Rᵀ = [ω]×
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            assert np.abs(v - J[:3, i]).max() < 1e-8
            assert np.abs(w - J[3:, i]).max() < 1e-8


def test_the_kernels_quaternion_is_spatials_on_every_branch():
    """The kernel's copy of pbvic.spatial.rot_to_quat_floats (numba cannot call it: it takes nested lists),
    on rotations that take each of Shepperd's four branches, and near 180° turns."""
    from pbvic.spatial import quat_to_rot, rot_to_quat_floats

    rng = np.random.default_rng(5)
    qs = [rng.normal(size=4) for _ in range(400)]
    qs += [np.array(v, float) for v in ([1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
                                        [1e-9, 1, 1e-9, 0], [0, 1e-9, 1, 1e-9], [1e-9, 0, 1e-9, 1])]
    branches = set()
    for q in qs:
        R = np.ascontiguousarray(quat_to_rot(q / np.linalg.norm(q)))
        out = np.empty(4)
        compiled._rot_to_quat(R, out)
        assert np.abs(out - np.array(rot_to_quat_floats(R.tolist()))).max() < 1e-15
        tr = np.trace(R)
        branches.add(0 if tr > R.diagonal().max() else int(np.argmax(R.diagonal())) + 1)
    assert branches == {0, 1, 2, 3}


def test_a_model_that_is_not_a_chain_of_revolute_joints_is_refused(kin):
    m = pin.Model()
    j = m.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slide")
    m.addFrame(pin.Frame("tip", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    m.addFrame(pin.Frame("ft_site", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    m.addFrame(pin.Frame("flange", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(ValueError, match="single-axis revolute"):
        compiled.chain_of(Kinematics(model=m))
    with pytest.raises(ValueError, match="not on the last joint"):
        compiled.chain_of(kin, "link1" if kin.model.existFrame("link1") else kin.model.frames[1].name)


class CompiledClik:
    """The compiled step driven with a Clik's parameters and state (what Clik does on its compiled path)."""

    def __init__(self, clik: Clik, chain):
        P = clik.params
        self.chain = chain
        self.q = clik.q_c.copy()
        dq = np.broadcast_to(np.asarray(P.dq_max, dtype=float), (6,)).astype(float)
        uniform = float(dq[0]) if np.all(dq == dq[0]) else -1.0
        self.par = np.array([P.K_P, P.K_O, P.dt, P.eps_s ** 2, P.lambda_max ** 2, P.char_length, uniform,
                             float(dq.max()) * P.dt])
        self.dq_inv = 1.0 / dq
        self.lo, self.hi = clik.q_lo.copy(), clik.q_hi.copy()
        self.skip = np.zeros(1, dtype=np.int64)
        self.p, self.R, self.J = np.zeros(3), np.zeros((3, 3)), np.zeros((6, 6))
        self.dq, self.diag, self.counts = np.zeros(6), np.zeros(8), np.zeros(4, dtype=np.int64)
        self.work = np.zeros((6, 13))

    def step(self, p_r, q_r, v_r, w_r):
        ref = np.concatenate([p_r, q_r, v_r, w_r]).astype(float)
        c = self.chain
        return compiled.clik_step(self.q, ref, c.R_pl, c.p_pl, c.axis, c.R_tip, c.p_tip, self.par, self.dq_inv,
                                  self.lo, self.hi, self.skip, self.p, self.R, self.J, self.dq, self.diag,
                                  self.counts, self.work)


def _compare(kin, chain, q0, refs, params=None):
    ref_clik = Clik(kin, params, q0=q0)
    comp = CompiledClik(ref_clik, chain)
    for p_r, q_r, v_r, w_r in refs:
        ref_clik._step(list(p_r), list(q_r), list(v_r), list(w_r))
        assert comp.step(p_r, q_r, v_r, w_r)
        assert np.abs(comp.q - ref_clik.q_c).max() < 1e-12
        assert np.abs(comp.dq - np.array(ref_clik._dq_l)).max() < 1e-9
        s_ref, s = ref_clik.sigma_min, comp.diag[0]
        # σ² is what the eigen-solvers give (to ~1e-16 of ‖J_s J_sᵀ‖): near the singularity σ itself differs more
        assert (math.isnan(s_ref) and math.isnan(s)) or abs(s * s - s_ref * s_ref) < 1e-14, (s, s_ref)
        assert abs(comp.diag[1] - ref_clik.lambda2) < 1e-15
        assert np.abs(comp.diag[2:5] - np.array(ref_clik.e_P)).max() < 1e-12
        assert np.abs(comp.diag[5:8] - np.array(ref_clik.e_O)).max() < 1e-12
    assert list(comp.counts) == [ref_clik.rate_limited, ref_clik.pos_limited, ref_clik.eig_evals, ref_clik.steps]
    return ref_clik


def _circle(kin, q0, n, radius, speed_hz=0.5, tilt=0.0):
    p0, R0 = kin.tip_pose(q0)
    from pbvic.spatial import rot_to_quat

    qr = rot_to_quat(R0)
    refs = []
    for k in range(n):
        t = k * 1e-3
        a = 2 * math.pi * speed_hz * t
        p = p0 + radius * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])
        v = radius * 2 * math.pi * speed_hz * np.array([-math.sin(a), math.cos(a), 0.0])
        th = tilt * math.sin(a)
        dq_ = np.array([math.cos(th / 2), math.sin(th / 2), 0.0, 0.0])
        q = np.array([qr[0] * dq_[0] - qr[1] * dq_[1], qr[0] * dq_[1] + qr[1] * dq_[0],
                      qr[2] * dq_[0] + qr[3] * dq_[1], qr[3] * dq_[0] - qr[2] * dq_[1]])
        refs.append((p, q / np.linalg.norm(q), v, np.zeros(3)))
    return refs


def test_clik_step_equals_the_reference_on_a_regular_path(kin, chain):
    q0 = np.array([0.1, -0.6, 1.2, 0.2, 0.9, -0.3])
    c = _compare(kin, chain, q0, _circle(kin, q0, 1500, 0.05, tilt=0.2))
    assert c.steps == 1500


def test_clik_step_equals_the_reference_near_the_wrist_singularity_and_under_the_limits(kin, chain):
    q0 = np.array([0.0, -0.5, 1.0, 0.0, 1e-4, 0.0])  # q5 ≈ 0: axes 4 and 6 aligned, the damped solve
    c = _compare(kin, chain, q0, _circle(kin, q0, 800, 0.03, tilt=0.5))
    assert c.eig_evals > 0 and c.lambda2 >= 0.0
    # a far reference: the rate limit scales q̇; a joint pushed to its limit is clipped
    q1 = kin.q_max - np.array([0.0, 0.0, 0.0, 0.0, 0.0005, 0.0]) - 0.01
    q1[4] = kin.q_max[4] - 0.0005
    far = [(np.array([0.4, 0.3, 0.2]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3))] * 300
    c2 = _compare(kin, chain, q1, far, ClikParams(dq_max=[3.0, 3.0, 2.0, 3.0, 3.0, 1.0]))
    assert c2.rate_limited > 0
    c3 = _compare(kin, chain, q1, far)
    assert c3.rate_limited > 0


def _press(compiled_env: str):
    """The shortened press in lockstep (feature-level camera) with every kernel compiled or every reference, in
    a process of its own (``PBVIC_COMPILED``): its force in the hold, the CLIK's class, and the signatures after
    the run of each kernel of the tick and of the filter's (1: no compilation in the loop)."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import json, sys, tomllib\n"
        "sys.path.insert(0, 'tests')\n"
        "from conftest import press_scenario\n"
        "from pbvic.config import parse_scenario\n"
        "from pbvic.runtime.lockstep import build_experiment, run_experiment\n"
        "from pbvic.report import summarise\n"
        "from pbvic.control import compiled\n"
        "from pbvic.estimation import compiled as ekf_compiled\n"
        "scn = parse_scenario(tomllib.loads(press_scenario('compiled')))\n"
        "s = summarise(run_experiment(scn, render=False))\n"
        "clik = type(build_experiment(scn, False).control.controller.clik).__name__\n"
        "from pbvic.control import compiled_tick as ct\n"
        "kernels = compiled.TICK_KERNELS + (ct.tick_packed, ct.planner_step_packed, ct.contact_update_packed)\n"
        "sigs = {k.__name__: len(k.signatures) for k in kernels} if compiled.AVAILABLE else {}\n"
        "ekf_sigs = len(ekf_compiled.ekf_step.signatures) if ekf_compiled.AVAILABLE else 0\n"
        "print(json.dumps({'force': s['steady_state']['force_normal_N'], 'clik': clik, 'sigs': sigs, "
        "'ekf_sigs': ekf_sigs}))\n")
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PBVIC_COMPILED": compiled_env, "MUJOCO_GL": "egl"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_the_closed_loop_press_with_the_compiled_kernels_equals_the_reference():
    """The controller and the estimator use their compiled kernels by default; the paper's shortened press in
    lockstep gives the references' force to 1e-9 N, and the loop never compiled anything (one signature per
    kernel: warm_up's; none of the filter's with the reference)."""
    comp, ref = _press("1"), _press("0")
    assert comp["clik"] == "CompiledClik" and ref["clik"] == "Clik"
    assert len(comp["sigs"]) == 6 and set(comp["sigs"].values()) == {1}, comp
    assert comp["ekf_sigs"] == 1 and ref["ekf_sigs"] == 0, (comp, ref)
    assert abs(comp["force"] - ref["force"]) < 1e-9, (comp, ref)
    assert abs(comp["force"] - 29.76) < 0.5  # the press itself (expected 29.94 N)


def test_the_steps_return_whether_the_set_point_is_finite(kin):
    """The tick's finiteness check is the step's return value, the reference's and the compiled one's alike."""
    from pbvic.control.clik import CompiledClik

    q0 = np.array([0.1, -0.6, 1.2, 0.2, 0.9, -0.3])
    p0, _ = kin.tip_pose(q0)
    for clik in (Clik(kin, q0=q0), CompiledClik(kin, q0=q0)):
        z = np.zeros(3)
        assert clik._step(p0.copy(), np.array([1.0, 0.0, 0.0, 0.0]), z, z)
        assert clik.q_finite()
        assert not clik._step(np.array([np.nan, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]), z, z)
        assert not clik.q_finite()


def _impedance_pair(params, steps, rng, ramp_to=None):
    """The reference impedance step and the compiled one on the same inputs, their states compared each step."""
    from pbvic.control.impedance import (GainRamp, ImpedanceState, PackedImpedanceState,
                                         impedance_step_unchecked)

    g = dict(params._g)
    ref, packed = ImpedanceState(), PackedImpedanceState()
    packed.load_gains(g, 0.001)
    ramp = GainRamp(g, params.matrices(), ramp_to, steps // 2) if ramp_to is not None else None
    worst = 0.0
    for k in range(steps):
        if ramp is not None and not ramp.done:
            ramp.step()
            packed.load_gains(g, 0.001)
        q = rng.normal(size=4)
        x = [rng.normal(size=3).tolist(), (q / np.linalg.norm(q)).tolist(), rng.normal(size=3).tolist(),
             rng.normal(size=3).tolist(), (50.0 * rng.normal(size=3)).tolist(), rng.normal(size=3).tolist()]
        if k % 7 == 0:  # a rest tick: Δω stays tiny, the small-angle branch of Exp
            x[4], x[5] = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        impedance_step_unchecked(ref, g, 0.001, *x)
        packed.step_unchecked(*x)
        for name in ("e", "de", "Q_rd", "dw", "p_r", "q_r", "v_r", "w_r"):
            a, b = np.array(getattr(ref, name)), getattr(packed, name)
            worst = max(worst, float(np.abs(a - b).max()))
    return worst


def test_the_compiled_impedance_step_equals_the_reference():
    """Isotropic (the paper's scalar path) and full SPD gains (the matrix path), a gain ramp between them, and
    rest ticks that take the small-angle branch: the packed state equals the reference's to 1e-12."""
    from pbvic.control.impedance import ImpedanceParams

    rng = np.random.default_rng(11)
    A = rng.normal(size=(3, 3))
    spd = A @ A.T + 3.0 * np.eye(3)
    iso = ImpedanceParams()
    full = ImpedanceParams(M_p=spd, D_p=np.diag([900.0, 1000.0, 1100.0]), K_p=800.0 * spd / 3.0, M_o=[10.0, 15.0, 20.0],
                           D_o=spd * 5.0, K_o=[2.0, 3.0, 4.0])
    assert iso._g["iso"] and not full._g["iso"]
    assert _impedance_pair(iso, 600, rng) < 1e-12
    assert _impedance_pair(full, 600, rng) < 1e-12
    assert _impedance_pair(iso, 600, rng, ramp_to=full) < 1e-12
    assert _impedance_pair(full, 600, rng, ramp_to=ImpedanceParams(K_p=2000.0)) < 1e-12


@pytest.mark.parametrize("params", [dict(), dict(cutoff_hz=0.0, sensor_sign=-1.0, deadband_force=0.0),
                                    dict(deadband_force=40.0, deadband_moment=3.0, tool_mass=0.0)])
def test_the_compiled_wrench_pipeline_equals_the_reference(params):
    """Sample by sample, bit for bit: the outputs, the compensated reading, the filter and the counters, with
    a single-reading tare, an averaged one completing mid-run, a bias set, a filter reset and non-finite samples
    (rejected, the state kept)."""
    from pbvic.control.wrench import CompiledWrenchPipeline, WrenchParams, WrenchPipeline
    from pbvic.spatial import rot_exp

    P = WrenchParams(bias_force=(0.5, -0.2, 0.1), bias_torque=(0.01, 0.0, -0.02), **params)
    ref, comp = WrenchPipeline(P), CompiledWrenchPipeline(P)
    rng = np.random.default_rng(12)
    names = ("h_e", "m_e", "h_e_unfiltered", "m_e_unfiltered", "f_s_comp", "m_s_comp", "bias_force", "bias_torque")
    for k in range(400):
        if k == 50:
            for p in (ref, comp):
                p.tare()
        elif k == 120:
            for p in (ref, comp):
                p.tare(25)
        elif k == 200:
            for p in (ref, comp):
                p.set_bias([1.0, 2.0, 3.0], [0.1, 0.2, 0.3])
        elif k == 260:
            for p in (ref, comp):
                p.reset_filter()
        R = np.asfortranarray(rot_exp(rng.normal(size=3)))
        f, t = (30.0 * rng.normal(size=3)).tolist(), rng.normal(size=3).tolist()
        ps, pt = rng.normal(size=3), rng.normal(size=3)
        if k % 37 == 5:
            f[k % 3] = (np.nan, np.inf, -np.inf)[k % 3]
        a = ref._step(f, t, R.tolist(), ps.tolist(), pt.tolist())
        b = comp._step(f, t, R, ps, pt)
        assert a == b
        for n in names:
            assert getattr(ref, n) == getattr(comp, n), (k, n)
        assert (ref.accepted, ref.rejected_nonfinite, ref.tare_pending, ref._primed) == \
            (comp.accepted, comp.rejected_nonfinite, comp.tare_pending, comp._primed)
    assert comp.rejected_nonfinite > 0 and comp.accepted > 0
    # the validated entry takes any rotation's layout through the one compiled signature
    assert comp.step(f, t, np.eye(3), ps, pt) == ref.step(f, t, np.eye(3), ps, pt)
    assert len(compiled.wrench_step_packed.signatures) == 1


def _pipeline_tests():
    import test_wrench

    # the averaged-tare test feeds _step lists (the reference's kernel arguments): the tare is compared above
    return [n for n in dir(test_wrench) if n.startswith("test_") and "contact" not in n and "averaged" not in n]


@pytest.mark.parametrize("name", _pipeline_tests())
def test_every_pipeline_behaviour_holds_with_the_compiled_pipeline(name, monkeypatch):
    """tests/test_wrench.py's pipeline tests again, their WrenchPipeline the compiled one (through its validated
    step and the reference's tare, bias and filter code over the packed state)."""
    import test_wrench

    from pbvic.control.wrench import CompiledWrenchPipeline

    monkeypatch.setattr(test_wrench, "WrenchPipeline", CompiledWrenchPipeline)
    getattr(test_wrench, name)()
