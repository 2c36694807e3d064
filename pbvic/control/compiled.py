"""Compiled kernels of the 1 ms tick (numba): the arm's chain kinematics and the CLIK step, the impedance step
and the wrench pipeline's step, each over preallocated packed state (offsets in :mod:`pbvic.control.layouts`).
The Python references (:mod:`pbvic.control.clik` on Pinocchio, :func:`pbvic.control.impedance.
impedance_step_unchecked`, :meth:`pbvic.control.wrench.WrenchPipeline._step`) are what they are tested against.

The tick is Python calling numpy and Pinocchio on 3×3 and 6×6 arrays: the interpreter's overhead, not the
arithmetic, is its cost. A numba call costs ~0.3 µs plus its arguments' unboxing (~0.3 µs an array on this
machine), so a kernel here is a whole step (FK, Jacobian, orientation error, the LU solve with its σ bound, the
damped fallback, the rate and position limits; the whole impedance; the whole pipeline), never a tiny helper,
and takes few arguments: packed arrays, and the floats read from Python lists as one tuple (cheaper to pass
than an array to fill).

:class:`Chain` is the arm as a serial chain of single-axis revolute joints read from the Pinocchio model:
per joint its placement in the parent joint's frame and its axis (x, y or z), and the tip frame's placement in
the last joint's frame. ``oMi = oMparent · placement_i · rot(axis_i, q_i)`` (Pinocchio's convention), the
Jacobian ``[v; ω]`` LOCAL_WORLD_ALIGNED: column i is ``[ω_i × (p_tip − p_i); ω_i]``.

``AVAILABLE`` is False where numba cannot be imported (the reference then runs); the kernels compile on first
call and are cached on disk (``cache=True``): :func:`warm_up` compiles them before a real-time loop starts, for
the argument types of the tick (:data:`TICK_KERNELS`: one signature each).
"""

from __future__ import annotations

import numpy as np

from pbvic.control.layouts import IMP_SIZE, WRENCH_PAR_SIZE, WRENCH_SIZE

try:  # numba is a dependency; a machine without its compiler runs the Python reference
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover - numba is installed where the suite runs
    numba = None
    AVAILABLE = False

__all__ = ["AVAILABLE", "Chain", "chain_of", "fk_jacobian", "clik_step", "clik_step_packed", "ClikBuffers", "wanted",
           "impedance_step_packed", "pack_impedance_gains", "wrench_step_packed", "TICK_KERNELS", "warm_up",
           "warm_up_tick", "quat_rotate", "joint_frame", "turn_row"]

_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


def njit_kernel(fn):
    # the GIL is kept: released for a few µs, another thread of the control process could take it and the
    # loop then wait up to the interpreter's switch interval (5 ms) to get it back
    return numba.njit(cache=True, nogil=False, fastmath=False)(fn) if AVAILABLE else fn


class Chain:
    """The serial chain of a 6-joint arm: ``R_pl`` (n,3,3), ``p_pl`` (n,3), ``axis`` (n,) int, ``R_tip``,
    ``p_tip`` (the tip frame in the last joint's frame)."""

    def __init__(self, R_pl, p_pl, axis, R_tip, p_tip):
        self.R_pl = np.ascontiguousarray(R_pl, dtype=np.float64)
        self.p_pl = np.ascontiguousarray(p_pl, dtype=np.float64)
        self.axis = np.ascontiguousarray(axis, dtype=np.int64)
        self.R_tip = np.ascontiguousarray(R_tip, dtype=np.float64)
        self.p_tip = np.ascontiguousarray(p_tip, dtype=np.float64)
        self.n = len(self.axis)


def chain_of(kin, frame: str | None = None) -> Chain:
    """The chain of :class:`pbvic.kinematics.Kinematics` ``kin`` up to ``frame`` (its tip by default).
    ValueError for a model the kernels do not cover (not a serial chain of RX/RY/RZ joints ending at the
    frame's joint)."""
    m = kin.model
    fid = kin.frame_id(kin.tip_frame if frame is None else frame)
    f = m.frames[fid]
    R_pl, p_pl, axis = [], [], []
    for i in range(1, m.njoints):
        kind = m.joints[i].shortname()
        if kind not in _AXES or m.parents[i] != i - 1:
            raise ValueError(f"compiled kinematics: joint {m.names[i]!r} ({kind}, parent {m.parents[i]}): only a "
                             "serial chain of single-axis revolute joints (RX, RY, RZ)")
        M = m.jointPlacements[i]
        R_pl.append(np.array(M.rotation))
        p_pl.append(np.array(M.translation))
        axis.append(_AXES[kind])
    if f.parentJoint != m.njoints - 1:
        raise ValueError(f"compiled kinematics: frame {f.name!r} is not on the last joint")
    return Chain(R_pl, p_pl, axis, np.array(f.placement.rotation), np.array(f.placement.translation))


@njit_kernel
def quat_rotate(w, x, y, z, v0, v1, v2):
    """``v`` rotated by the unit quaternion ``(w, x, y, z)`` (v + 2w(u×v) + 2u×(u×v)), in the Python
    references' operation order (pbvic.control.planner._qrot)."""
    tx = 2.0 * (y * v2 - z * v1)
    ty = 2.0 * (z * v0 - x * v2)
    tz = 2.0 * (x * v1 - y * v0)
    return v0 + w * tx + (y * tz - z * ty), v1 + w * ty + (z * tx - x * tz), v2 + w * tz + (x * ty - y * tx)


@njit_kernel
def turn_row(a, c, s, x0, x1, x2):
    """A row ``x`` of the joint's frame ``R_j`` times ``rot(a, q)`` (``c, s``: cos q, sin q): column ``a`` kept,
    the two others (``b = a+1``, ``d = a+2`` mod 3) turned, ``b ← c·x_b + s·x_d``, ``d ← −s·x_b + c·x_d``."""
    if a == 0:
        return x0, c * x1 + s * x2, -s * x1 + c * x2
    if a == 1:
        return -s * x2 + c * x0, x1, c * x2 + s * x0
    return c * x0 + s * x1, -s * x0 + c * x1, x2


@njit_kernel
def joint_frame(Rs, o, ps, u, p0, p1, p2, r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """One joint's frame before its own rotation: its position ``p + R p_pl`` and rotation ``R R_pl`` from the
    running pose (``p``, ``R`` row-major) and the joint's placement (``Rs[o:o+9]`` row-major, ``ps[u:u+3]``)."""
    g0, g1, g2 = ps[u], ps[u + 1], ps[u + 2]
    p0 = p0 + r00 * g0 + r01 * g1 + r02 * g2
    p1 = p1 + r10 * g0 + r11 * g1 + r12 * g2
    p2 = p2 + r20 * g0 + r21 * g1 + r22 * g2
    a00, a01, a02 = Rs[o], Rs[o + 1], Rs[o + 2]
    a10, a11, a12 = Rs[o + 3], Rs[o + 4], Rs[o + 5]
    a20, a21, a22 = Rs[o + 6], Rs[o + 7], Rs[o + 8]
    return (p0, p1, p2,
            r00 * a00 + r01 * a10 + r02 * a20, r00 * a01 + r01 * a11 + r02 * a21, r00 * a02 + r01 * a12 + r02 * a22,
            r10 * a00 + r11 * a10 + r12 * a20, r10 * a01 + r11 * a11 + r12 * a21, r10 * a02 + r11 * a12 + r12 * a22,
            r20 * a00 + r21 * a10 + r22 * a20, r20 * a01 + r21 * a11 + r22 * a21, r20 * a02 + r21 * a12 + r22 * a22)


@njit_kernel
def _fk_jacobian_flat(q, R_pl, p_pl, axis, R_tf, p_tf, p_out, R_out, J):
    """:func:`fk_jacobian` on flat row-major arrays (``R_pl`` 9n, ``p_pl`` 3n, ``R_tf`` and ``R_out`` 9, ``J``
    6n): views of the CLIK's packed buffers, taken without a reshape (a call of its own each)."""
    n = q.shape[0]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    p0 = p1 = p2 = 0.0
    for i in range(n):
        # p_i = p + R p_pl ; R_j = R R_pl (the joint's frame before its own rotation)
        o, u = 9 * i, 3 * i
        p0, p1, p2, j00, j01, j02, j10, j11, j12, j20, j21, j22 = joint_frame(
            R_pl, o, p_pl, u, p0, p1, p2, r00, r01, r02, r10, r11, r12, r20, r21, r22)
        a = axis[i]
        J[i], J[1 * n + i], J[2 * n + i] = p0, p1, p2
        if a == 0:
            J[3 * n + i], J[4 * n + i], J[5 * n + i] = j00, j10, j20
        elif a == 1:
            J[3 * n + i], J[4 * n + i], J[5 * n + i] = j01, j11, j21
        else:
            J[3 * n + i], J[4 * n + i], J[5 * n + i] = j02, j12, j22
        c, s = np.cos(q[i]), np.sin(q[i])
        # R = R_j rot(a, q): the two columns other than a turn
        r00, r01, r02 = turn_row(a, c, s, j00, j01, j02)
        r10, r11, r12 = turn_row(a, c, s, j10, j11, j12)
        r20, r21, r22 = turn_row(a, c, s, j20, j21, j22)
    t0, t1, t2 = p_tf[0], p_tf[1], p_tf[2]
    e0 = p0 + r00 * t0 + r01 * t1 + r02 * t2
    e1 = p1 + r10 * t0 + r11 * t1 + r12 * t2
    e2 = p2 + r20 * t0 + r21 * t1 + r22 * t2
    p_out[0], p_out[1], p_out[2] = e0, e1, e2
    for c in range(3):
        b0, b1, b2 = R_tf[c], R_tf[3 + c], R_tf[6 + c]
        R_out[c] = r00 * b0 + r01 * b1 + r02 * b2
        R_out[3 + c] = r10 * b0 + r11 * b1 + r12 * b2
        R_out[6 + c] = r20 * b0 + r21 * b1 + r22 * b2
    for i in range(n):
        dx, dy, dz = e0 - J[i], e1 - J[1 * n + i], e2 - J[2 * n + i]
        wx, wy, wz = J[3 * n + i], J[4 * n + i], J[5 * n + i]
        J[i] = wy * dz - wz * dy
        J[1 * n + i] = wz * dx - wx * dz
        J[2 * n + i] = wx * dy - wy * dx


@njit_kernel
def fk_jacobian(q, R_pl, p_pl, axis, R_tf, p_tf, p_out, R_out, J):
    """FK of the tip (``p_out``, ``R_out``) and its Jacobian ``J`` (6×n, LOCAL_WORLD_ALIGNED) at ``q``
    (C-contiguous arrays): :func:`_fk_jacobian_flat`. The running pose is kept in locals (no scratch array:
    an allocation costs more than this arithmetic); each joint's origin ``p_i`` in ``J[0:3, i]`` and its axis
    ``ω_i`` in ``J[3:6, i]`` until the tip is known."""
    _fk_jacobian_flat(q, R_pl.reshape(-1), p_pl.reshape(-1), axis, R_tf.reshape(-1), p_tf, p_out, R_out.reshape(-1),
                      J.reshape(-1))


@njit_kernel
def _quat_of(R):
    """Unit quaternion (w, x, y, z) (w ≥ 0) of ``R`` (9 floats, row-major): pbvic.spatial.rot_to_quat_floats,
    operation for operation."""
    r00, r01, r02 = R[0], R[1], R[2]
    r10, r11, r12 = R[3], R[4], R[5]
    r20, r21, r22 = R[6], R[7], R[8]
    tr = r00 + r11 + r22
    if tr > r00 and tr > r11 and tr > r22:
        s = 2.0 * np.sqrt(1.0 + tr)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * np.sqrt(max(1.0 + r00 - r11 - r22, 1e-300))
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * np.sqrt(max(1.0 + r11 - r00 - r22, 1e-300))
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * np.sqrt(max(1.0 + r22 - r00 - r11, 1e-300))
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = 1.0 / np.sqrt(w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n


@njit_kernel
def _rot_to_quat(R, out):
    """Unit quaternion [w, x, y, z] (w ≥ 0) of the 3×3 ``R`` into ``out``: :func:`_quat_of`."""
    out[0], out[1], out[2], out[3] = _quat_of(np.ascontiguousarray(R).reshape(-1))


@njit_kernel
def _clik_step_flat(q_c, ref, R_pl, p_pl, axis, R_tf, p_tf, par, dq_max_inv, q_lo, q_hi, skip, p_e, R_e, J, dq, diag,
                    counts, work):
    """:func:`clik_step` on flat row-major arrays (``R_pl`` 9n, ``p_pl`` 3n, ``R_tf``, ``R_e`` 9, ``J`` 6n, ``work``
    78): views of the CLIK's packed buffers, taken without a reshape (a call of its own each)."""
    n = q_c.shape[0]
    _fk_jacobian_flat(q_c, R_pl, p_pl, axis, R_tf, p_tf, p_e, R_e, J)
    ew, ex, ey, ez = _quat_of(R_e)
    rw, rx, ry, rz = ref[3], ref[4], ref[5], ref[6]
    if rw * ew + rx * ex + ry * ey + rz * ez < 0.0:
        rw, rx, ry, rz = -rw, -rx, -ry, -rz
    eo0 = ew * rx - rw * ex - (ry * ez - rz * ey)
    eo1 = ew * ry - rw * ey - (rz * ex - rx * ez)
    eo2 = ew * rz - rw * ez - (rx * ey - ry * ex)
    ep0, ep1, ep2 = ref[0] - p_e[0], ref[1] - p_e[1], ref[2] - p_e[2]
    kp, ko, dt, eps2, lmax2, ell = par[0], par[1], par[2], par[3], par[4], par[5]
    v0 = ref[7] + kp * ep0
    v1 = ref[8] + kp * ep1
    v2 = ref[9] + kp * ep2
    v3 = ref[10] + ko * eo0
    v4 = ref[11] + ko * eo1
    v5 = ref[12] + ko * eo2
    diag[2], diag[3], diag[4], diag[5], diag[6], diag[7] = ep0, ep1, ep2, eo0, eo1, eo2
    # J X = [v | S⁻¹]: column 0 is q̇, the others J_s⁻¹ (σ_min² ≥ 1/‖J_s⁻¹‖_F²); one LU with partial pivoting
    # (LAPACK dgesv's algorithm) on the work array [J | B], singular on an exact zero pivot as dgesv's info.
    # No allocation on the way (each costs more than the arithmetic): q̇ is the work array's column 6 (the LU's
    # solution; the damped solution is written there), the new joints its column 7 (free once ‖J_s⁻¹‖ is known)
    M = work
    for r in range(6):
        for c in range(6):
            M[13 * r + c] = J[n * r + c]
        for c in range(7):
            M[13 * r + 6 + c] = 0.0
        M[13 * r + 7 + r] = 1.0 if r < 3 else 1.0 / ell
    M[6], M[19], M[32], M[45], M[58], M[71] = v0, v1, v2, v3, v4, v5  # column 6
    lam2 = 0.0
    diag[0] = np.nan
    singular = False
    for k in range(6):
        piv, amax = k, abs(M[13 * k + k])
        for r in range(k + 1, 6):
            a = abs(M[13 * r + k])
            if a > amax:
                piv, amax = r, a
        if amax == 0.0:
            singular = True
            break
        if piv != k:
            for c in range(13):
                M[13 * k + c], M[13 * piv + c] = M[13 * piv + c], M[13 * k + c]
        inv = 1.0 / M[13 * k + k]
        for r in range(k + 1, 6):
            f = M[13 * r + k] * inv
            if f != 0.0:
                for c in range(k + 1, 13):
                    M[13 * r + c] -= f * M[13 * k + c]
    qd = M[6::13]
    if singular:
        need_eig = True
    else:
        for k in range(5, -1, -1):
            d = M[13 * k + k]
            for c in range(6, 13):
                acc = M[13 * k + c]
                for j in range(k + 1, 6):
                    acc -= M[13 * k + j] * M[13 * j + c]
                M[13 * k + c] = acc / d
        fro = 0.0
        for r in range(6):
            for c in range(7, 13):
                fro += M[13 * r + c] * M[13 * r + c]
        need_eig = fro * eps2 > 1.0
    if need_eig:
        counts[2] += 1
        Js = np.empty((6, n))
        for r in range(6):
            sc = 1.0 if r < 3 else ell
            for c in range(n):
                Js[r, c] = J[n * r + c] * sc
        A = Js @ Js.T
        mu = max(np.linalg.eigvalsh(A)[0], 0.0)
        diag[0] = np.sqrt(mu)
        if mu < eps2 or singular:
            lam2 = max((1.0 - mu / eps2) * lmax2, 1e-12)
            for r in range(6):
                A[r, r] += lam2
            vs = np.empty(6)
            vs[0], vs[1], vs[2], vs[3], vs[4], vs[5] = v0, v1, v2, v3 * ell, v4 * ell, v5 * ell
            try:
                L = np.linalg.cholesky(A)
            except Exception:  # noqa: BLE001 - not PD: do not move
                diag[1] = lam2
                return False
            y = np.linalg.solve(L.T, np.linalg.solve(L, vs))
            qdd = Js.T @ y
            for r in range(n):
                qd[r] = qdd[r]
    diag[1] = lam2
    dqu = par[6]
    r_ = 0.0
    if dqu > 0.0:
        hi_, lo_ = qd.max(), -qd.min()
        r_ = (hi_ if hi_ > lo_ else lo_) / dqu
    else:
        for i in range(n):
            t = abs(qd[i]) * dq_max_inv[i]
            if t > r_:
                r_ = t
    if r_ > 1.0:
        k = 1.0 / r_
        for i in range(n):
            qd[i] = k * qd[i]
        counts[0] += 1
    qn = M[7::13]
    for i in range(n):
        qn[i] = q_c[i] + dt * qd[i]
    skip[0] -= 1
    if skip[0] <= 0:
        slack = np.inf
        for i in range(n):
            a = qn[i] - q_lo[i]
            b = q_hi[i] - qn[i]
            if a < slack:
                slack = a
            if b < slack:
                slack = b
        if slack < 0.0:
            for i in range(n):
                if qn[i] < q_lo[i]:
                    qn[i] = q_lo[i]
                elif qn[i] > q_hi[i]:
                    qn[i] = q_hi[i]
            counts[1] += 1
            slack = 0.0
        skip[0] = int(slack / par[7])
    for i in range(n):
        q_c[i] = qn[i]
        dq[i] = qd[i]
    counts[3] += 1
    return True


@njit_kernel
def clik_step(q_c, ref, R_pl, p_pl, axis, R_tf, p_tf, par, dq_max_inv, q_lo, q_hi, skip, p_e, R_e, J, dq, diag,
              counts, work):
    """One CLIK step (pbvic.control.clik.Clik._step) on ``q_c`` in place.

    ``ref``: p_r (3), q_r (4), v_r (3), w_r (3). ``par``: K_P, K_O, dt, eps_s², λ²_max, ℓ, the uniform rate
    limit (≤ 0: per joint, ``dq_max_inv``), the largest joint move of a step. ``skip`` (1,): steps before the
    next joint-limit check. Out: ``p_e, R_e, J`` (FK at the old q_c), ``dq``, ``diag`` = σ_min (NaN: not
    computed), λ², e_P (3), e_O (3); ``counts`` += rate_limited, pos_limited, eig_evals, steps; ``work``: a
    6×13 scratch array. Returns False when the damped system failed (q_c unchanged)."""
    return _clik_step_flat(q_c, ref, R_pl.reshape(-1), p_pl.reshape(-1), axis, R_tf.reshape(-1), p_tf, par, dq_max_inv,
                           q_lo, q_hi, skip, p_e, R_e.reshape(-1), J.reshape(-1), dq, diag, counts, work.reshape(-1))


#: the packed state of :func:`clik_step_packed` (float64 ``st``): name -> (offset, shape)
ST_LAYOUT = {"q_c": (0, (6,)), "ref": (6, (13,)), "par": (19, (8,)), "dq_inv": (27, (6,)), "lo": (33, (6,)),
             "hi": (39, (6,)), "p_e": (45, (3,)), "R_e": (48, (3, 3)), "J": (57, (6, 6)), "dq": (93, (6,)),
             "diag": (99, (8,)), "work": (107, (6, 13))}
ST_SIZE = 185
#: int64 ``ist``: the axes (6), the limit check's countdown, the counters (rate, position, eig, steps)
IST_SKIP, IST_COUNTS = 6, 7
IST_SIZE = IST_COUNTS + 4
GEO_SIZE = 84  # R_pl (6×9), p_pl (6×3), R_tip (9), p_tip (3)


class ClikBuffers:
    """The packed arrays of one compiled CLIK (``geo``, ``st``, ``ist``) and named views into them: three
    arguments per call, since a numba call's cost grows with the arrays it unboxes."""

    def __init__(self, chain: Chain, st: np.ndarray | None = None, geo: np.ndarray | None = None,
                 ist: np.ndarray | None = None):
        """``st, geo``: float64 views to live in (the fused tick's arena), ``ist`` an int64 one (the arena's
        bytes viewed as int64), new arrays by default."""
        if chain.n != 6:
            raise ValueError(f"compiled CLIK: needs a 6-joint chain, got {chain.n}")
        self.geo = np.zeros(GEO_SIZE) if geo is None else geo
        self.geo[:] = np.concatenate([chain.R_pl.ravel(), chain.p_pl.ravel(), chain.R_tip.ravel(), chain.p_tip.ravel()])
        self.st = np.zeros(ST_SIZE) if st is None else st
        self.st[:] = 0.0
        self.ist = np.zeros(IST_SIZE, dtype=np.int64) if ist is None else ist
        if self.ist.dtype != np.int64 or self.ist.shape != (IST_SIZE,):
            raise ValueError(f"ist: expected an int64 array of shape ({IST_SIZE},)")
        self.ist[:] = 0
        self.ist[:6] = chain.axis
        for name, (off, shape) in ST_LAYOUT.items():
            size = int(np.prod(shape))
            setattr(self, name, self.st[off:off + size].reshape(shape))
        self.counts = self.ist[IST_COUNTS:]


@njit_kernel
def clik_step_packed(geo, st, ist, p_r, q_r, v_r, w_r) -> bool:
    """:func:`clik_step` on the packed arrays of :class:`ClikBuffers` toward ``p_r, q_r`` with ``v_r, w_r``;
    returns whether ``q_c`` is finite (the controller's check, here for free)."""
    for i in range(3):
        st[6 + i] = p_r[i]
        st[13 + i] = v_r[i]
        st[16 + i] = w_r[i]
    for i in range(4):
        st[9 + i] = q_r[i]
    _clik_step_flat(st[0:6], st[6:19], geo[0:54], geo[54:72], ist[0:6], geo[72:81], geo[81:84], st[19:27], st[27:33],
                    st[33:39], st[39:45], ist[6:7], st[45:48], st[48:57], st[57:93], st[93:99], st[99:107], ist[7:11],
                    st[107:185])
    total = 0.0
    for i in range(6):
        total += st[i]
    return np.isfinite(total)



def wanted(compiled: bool | None) -> bool:
    """Whether the tick runs its compiled kernels: ``compiled`` True requires numba (ValueError without it),
    False asks for the Python reference, None takes them where numba serves unless ``PBVIC_COMPILED=0``."""
    import os

    if compiled is None and os.environ.get("PBVIC_COMPILED", "1") == "0":
        return False
    if compiled is False:
        return False
    if not AVAILABLE and compiled:
        raise ValueError("compiled kernels: numba is not installed")
    return AVAILABLE


#: the packed gains: dt, iso (1.0/0.0), the six scalar gains of the isotropic path, then the six row-major 3×3
IMP_GAINS = ("mpi", "mpid", "mpik", "moi", "moid", "ko")
IMP_MATS = ("Mpi", "MpiD", "MpiK", "Moi", "MoiD", "Ko")
IMP_GAINS_SIZE = 2 + 6 + 6 * 9


def pack_impedance_gains(g: dict, dt: float, out: np.ndarray) -> None:
    """The gain dict of :func:`pbvic.control.impedance.impedance_step_unchecked` and ``dt`` into ``out``."""
    out[0] = dt
    out[1] = 1.0 if g["iso"] else 0.0
    out[2:8] = [g[n] for n in IMP_GAINS]
    for i, n in enumerate(IMP_MATS):
        out[8 + 9 * i:17 + 9 * i] = g[n]


@njit_kernel
def _mv(A, off, x0, x1, x2):
    """Row-major 3×3 ``A[off:off+9]`` times x (impedance._mv, operation for operation)."""
    return (A[off] * x0 + A[off + 1] * x1 + A[off + 2] * x2,
            A[off + 3] * x0 + A[off + 4] * x1 + A[off + 5] * x2,
            A[off + 6] * x0 + A[off + 7] * x1 + A[off + 8] * x2)


@njit_kernel
def impedance_step_packed(g, s, x) -> bool:
    """pbvic.control.impedance.impedance_step_unchecked, operation for operation, on the packed state ``s``
    (``layouts.IMP_LAYOUT``) with the gains ``g`` (:func:`pack_impedance_gains`); ``x``: the 19 floats p_d, q_d,
    v_d, w_d, h_e, m_e (a tuple: cheaper to pass than an array to fill). Returns whether p_r, q_r are finite
    (the controller's check)."""
    dt = g[0]
    iso = g[1] != 0.0
    # --- translation: velocity first, then position with the new velocity
    e0, e1, e2 = s[0], s[1], s[2]
    d0, d1, d2 = s[3], s[4], s[5]
    h0, h1, h2 = x[13], x[14], x[15]
    if iso:
        mpi, mpid, mpik = g[2], g[3], g[4]
        d0 += dt * (-mpi * h0 - mpid * d0 - mpik * e0)
        d1 += dt * (-mpi * h1 - mpid * d1 - mpik * e1)
        d2 += dt * (-mpi * h2 - mpid * d2 - mpik * e2)
    else:
        a0, a1, a2 = _mv(g, 8, -h0, -h1, -h2)
        b0, b1, b2 = _mv(g, 17, d0, d1, d2)
        c0, c1, c2 = _mv(g, 26, e0, e1, e2)
        d0 += dt * (a0 - b0 - c0)
        d1 += dt * (a1 - b1 - c1)
        d2 += dt * (a2 - b2 - c2)
    e0 += dt * d0
    e1 += dt * d1
    e2 += dt * d2
    s[0], s[1], s[2] = e0, e1, e2
    s[3], s[4], s[5] = d0, d1, d2
    s[13], s[14], s[15] = x[0] - e0, x[1] - e1, x[2] - e2
    s[20], s[21], s[22] = x[7] - d0, x[8] - d1, x[9] - d2
    # --- rotation
    n, qx_, qy_, qz_ = s[6], s[7], s[8], s[9]
    dw0, dw1, dw2 = s[10], s[11], s[12]
    qw, qx, qy, qz = x[3], x[4], x[5], x[6]
    rw = qw * n + qx * qx_ + qy * qy_ + qz * qz_
    rx = -qw * qx_ + qx * n - qy * qz_ + qz * qy_
    ry = -qw * qy_ + qx * qz_ + qy * n - qz * qx_
    rz = -qw * qz_ - qx * qy_ + qy * qx_ + qz * n
    mx, my, mz = -x[16], -x[17], -x[18]
    rm0, rm1, rm2 = quat_rotate(rw, -rx, -ry, -rz, mx, my, mz)
    if iso:
        k2n = 2.0 * g[7] * n
        moi, moid = g[5], g[6]
        dw0 += dt * (moi * (rm0 - k2n * qx_) - moid * dw0)
        dw1 += dt * (moi * (rm1 - k2n * qy_) - moid * dw1)
        dw2 += dt * (moi * (rm2 - k2n * qz_) - moid * dw2)
    else:
        k0, k1, k2 = _mv(g, 53, qx_, qy_, qz_)
        s0 = 2.0 * (n * k0 + (qy_ * k2 - qz_ * k1))
        s1 = 2.0 * (n * k1 + (qz_ * k0 - qx_ * k2))
        s2 = 2.0 * (n * k2 + (qx_ * k1 - qy_ * k0))
        a0, a1, a2 = _mv(g, 35, rm0 - s0, rm1 - s1, rm2 - s2)
        b0, b1, b2 = _mv(g, 44, dw0, dw1, dw2)
        dw0 += dt * (a0 - b0)
        dw1 += dt * (a1 - b1)
        dw2 += dt * (a2 - b2)
    s[10], s[11], s[12] = dw0, dw1, dw2
    px, py, pz = dt * dw0, dt * dw1, dt * dw2
    th = np.sqrt(px * px + py * py + pz * pz)
    if th < 1e-8:
        ew, sc = 1.0 - th * th / 8.0, 0.5
    else:
        ew, sc = np.cos(0.5 * th), np.sin(0.5 * th) / th
    ex, ey, ez = sc * px, sc * py, sc * pz
    n2 = ew * n - ex * qx_ - ey * qy_ - ez * qz_
    x2 = ew * qx_ + ex * n + ey * qz_ - ez * qy_
    y2 = ew * qy_ - ex * qz_ + ey * n + ez * qx_
    z2 = ew * qz_ + ex * qy_ - ey * qx_ + ez * n
    inv = 1.0 / np.sqrt(n2 * n2 + x2 * x2 + y2 * y2 + z2 * z2)
    n, qx_, qy_, qz_ = n2 * inv, x2 * inv, y2 * inv, z2 * inv
    s[6], s[7], s[8], s[9] = n, qx_, qy_, qz_
    rw = qw * n + qx * qx_ + qy * qy_ + qz * qz_
    rx = -qw * qx_ + qx * n - qy * qz_ + qz * qy_
    ry = -qw * qy_ + qx * qz_ + qy * n - qz * qx_
    rz = -qw * qz_ - qx * qy_ + qy * qx_ + qz * n
    s[16], s[17], s[18], s[19] = rw, rx, ry, rz
    tx = 2.0 * (ry * dw2 - rz * dw1)
    ty = 2.0 * (rz * dw0 - rx * dw2)
    tz = 2.0 * (rx * dw1 - ry * dw0)
    s[23] = x[10] - (dw0 + rw * tx + (ry * tz - rz * ty))
    s[24] = x[11] - (dw1 + rw * ty + (rz * tx - rx * tz))
    s[25] = x[12] - (dw2 + rw * tz + (rx * ty - ry * tx))
    return np.isfinite(s[13] + s[14] + s[15] + rw + rx + ry + rz)



@njit_kernel
def wrench_step_packed(par, w, x, R, ps, pt) -> bool:
    """pbvic.control.wrench.WrenchPipeline._step, operation for operation, on the packed state ``w``
    (``layouts.WRENCH_LAYOUT``) with the parameters ``par``; ``x``: force and torque (6 floats, a tuple), ``R``,
    ``ps``, ``pt``: the sensor's rotation and position, the tip's position (arrays)."""
    return wrench_step_rot(par, w, x, R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1],
                           R[2, 2], ps, pt)


@njit_kernel
def wrench_step_rot(par, w, x, r00, r01, r02, r10, r11, r12, r20, r21, r22, ps, pt) -> bool:
    """:func:`wrench_step_packed` with the sensor's rotation as its nine entries (the fused tick reads them
    from its arena: no 2-D view to make)."""
    if not np.isfinite(x[0] + x[1] + x[2] + x[3] + x[4] + x[5] + r00 + r01 + r02 + r10 + r11 + r12 + r20 + r21
                       + r22 + ps[0] + ps[1] + ps[2] + pt[0] + pt[1] + pt[2]):
        w[40] += 1.0
        return False
    s, m = par[0], par[1]
    c0, c1, c2 = par[2], par[3], par[4]
    g0, g1, g2 = par[5], par[6], par[7]
    fg0 = m * (r00 * g0 + r10 * g1 + r20 * g2)
    fg1 = m * (r01 * g0 + r11 * g1 + r21 * g2)
    fg2 = m * (r02 * g0 + r12 * g1 + r22 * g2)
    while True:  # twice when a pending tare completes: this sample again, with the new bias
        fs0 = s * x[0] - w[0] - fg0
        fs1 = s * x[1] - w[1] - fg1
        fs2 = s * x[2] - w[2] - fg2
        ms0 = s * x[3] - w[3] - (c1 * fg2 - c2 * fg1)
        ms1 = s * x[4] - w[4] - (c2 * fg0 - c0 * fg2)
        ms2 = s * x[5] - w[5] - (c0 * fg1 - c1 * fg0)
        w[6], w[7], w[8] = fs0, fs1, fs2
        w[9], w[10], w[11] = ms0, ms1, ms2
        if w[37] == 0.0:
            break
        w[30] += fs0
        w[31] += fs1
        w[32] += fs2
        w[33] += ms0
        w[34] += ms1
        w[35] += ms2
        w[37] -= 1.0
        if w[37] != 0.0:
            break
        n = w[38]
        for i in range(6):  # WrenchPipeline._apply_tare with the mean
            w[i] += w[30 + i] / n
        for i in range(6, 12):
            w[i] = 0.0
        w[36] = 0.0
    h0 = r00 * fs0 + r01 * fs1 + r02 * fs2
    h1 = r10 * fs0 + r11 * fs1 + r12 * fs2
    h2 = r20 * fs0 + r21 * fs1 + r22 * fs2
    a0 = r00 * ms0 + r01 * ms1 + r02 * ms2
    a1 = r10 * ms0 + r11 * ms1 + r12 * ms2
    a2 = r20 * ms0 + r21 * ms1 + r22 * ms2
    d0, d1, d2 = ps[0] - pt[0], ps[1] - pt[1], ps[2] - pt[2]
    a0 += d1 * h2 - d2 * h1
    a1 += d2 * h0 - d0 * h2
    a2 += d0 * h1 - d1 * h0
    w[12], w[13], w[14] = h0, h1, h2
    w[15], w[16], w[17] = a0, a1, a2
    if w[36] != 0.0:
        al = par[8]
        w[18] += al * (h0 - w[18])
        w[19] += al * (h1 - w[19])
        w[20] += al * (h2 - w[20])
        w[21] += al * (a0 - w[21])
        w[22] += al * (a1 - w[22])
        w[23] += al * (a2 - w[23])
    else:
        w[18], w[19], w[20], w[21], w[22], w[23] = h0, h1, h2, a0, a1, a2
        w[36] = 1.0
    if w[18] * w[18] + w[19] * w[19] + w[20] * w[20] < par[9]:
        w[24] = w[25] = w[26] = 0.0
    else:
        w[24], w[25], w[26] = w[18], w[19], w[20]
    if w[21] * w[21] + w[22] * w[22] + w[23] * w[23] < par[10]:
        w[27] = w[28] = w[29] = 0.0
    else:
        w[27], w[28], w[29] = w[21], w[22], w[23]
    w[39] += 1.0
    return True


#: the kernels the controller's tick calls (each compiled once, by :func:`warm_up`)
TICK_KERNELS = (clik_step_packed, impedance_step_packed, wrench_step_packed) if AVAILABLE else ()


def warm_up(chain: Chain) -> None:
    """Compile (or load from the cache) the kernels for ``chain``'s array types before a loop needs them."""
    n = chain.n
    q = np.zeros(n)
    p, R, J = np.zeros(3), np.eye(3), np.zeros((6, n))
    fk_jacobian(q, chain.R_pl, chain.p_pl, chain.axis, chain.R_tip, chain.p_tip, p, R, J)
    ref = np.zeros(13)
    ref[3] = 1.0
    par = np.array([500.0, 1000.0, 0.001, 0.0025, 0.0025, 0.3, 3.0, 0.003])
    clik_step(q, ref, chain.R_pl, chain.p_pl, chain.axis, chain.R_tip, chain.p_tip, par, np.ones(n) / 3.0,
              -np.ones(n) * 3.0, np.ones(n) * 3.0, np.zeros(1, dtype=np.int64), p, R, J, np.zeros(n), np.zeros(8),
              np.zeros(4, dtype=np.int64), np.zeros((6, 13)))
    b = ClikBuffers(chain)
    b.ref[3] = 1.0
    b.par[:] = par
    clik_step_packed(b.geo, b.st, b.ist, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3))
    warm_up_tick()


def warm_up_tick() -> None:
    """Compile (or load) the tick's kernels that do not depend on the arm: the impedance and the wrench steps
    (the rotation column-major, as Pinocchio's)."""
    s = np.zeros(IMP_SIZE)
    s[6] = s[16] = 1.0
    g = np.zeros(IMP_GAINS_SIZE)
    g[0] = 0.001
    impedance_step_packed(g, s, (0.0, 0.0, 0.0, 1.0) + (0.0,) * 15)
    wrench_step_packed(np.zeros(WRENCH_PAR_SIZE), np.zeros(WRENCH_SIZE), (0.0,) * 6, np.asfortranarray(np.eye(3)),
                       np.zeros(3), np.zeros(3))


if __name__ == "__main__":  # deploy/setup.sh: compile and cache the kernels for the shipped arm
    import time

    from pbvic.kinematics import Kinematics

    t0 = time.perf_counter()
    if AVAILABLE:
        warm_up(chain_of(Kinematics()))
    print(f"pbvic.control.compiled: kernels {'ready' if AVAILABLE else 'not available (no numba)'} "
          f"in {time.perf_counter() - t0:.1f} s")
