"""The whole 1 ms tick as one compiled kernel (numba), and the two steps it needs that
:mod:`pbvic.control.compiled` does not have: the task planner's and the contact detector's.

:mod:`pbvic.control.compiled` made each step of the tick a kernel (CLIK, impedance, wrench pipeline); what was
left between them was Python: FK at the measured joints through Pinocchio, the planner (filter, path, phases),
the contact detector and the glue that passed each step's outputs to the next, about two thirds of the tick.
:func:`tick_packed` runs them all in one call over the components' packed buffers: FK of the tip and the
sensor at the measured joints (written into the controller's ``kin_meas`` views, which the session and the
safety supervisor read), the wrench pipeline, the contact detector, the planner, the impedance and the CLIK.

The Python references stay what they are (:class:`pbvic.control.planner.TaskPlanner`,
:class:`pbvic.control.wrench.ContactDetector`, Pinocchio's FK); the kernels here reproduce them operation for
operation, and the tests hold them to each other (the planner and the detector bit for bit, the tick to
1e-12). The controller validates the inputs in Python and takes this path only in the integrating steady
state (initialised, a started task, no gain ramp, no hold request, a fresh estimate): every other tick runs
the reference sequence on the same packed components.
"""

from __future__ import annotations

import numpy as np

from pbvic.control import compiled
from pbvic.control.compiled import (clik_step_packed, impedance_step_packed, joint_frame, njit_kernel,
                                    quat_rotate, turn_row, wrench_step_rot)
from pbvic.control.layouts import (CONTACT_SIZE, IMP_SIZE, PLAN_ANCHOR_QVER, PLAN_GOTO, PLAN_PAR_SIZE, PLAN_QVER,
                                   PLAN_RING, WRENCH_PAR_SIZE, WRENCH_SIZE)
from pbvic.control.layouts import TICK_CLIK_NONFINITE as CLIK_NONFINITE
from pbvic.control.layouts import TICK_IMPEDANCE_NONFINITE as IMPEDANCE_NONFINITE
from pbvic.control.layouts import PLAN_SCALARS
from pbvic.control.layouts import TICK_JOINT_INVALID as JOINT_INVALID
from pbvic.control.layouts import TICK_NOT_STARTED as NOT_STARTED
from pbvic.control.layouts import TICK_OK as OK
from pbvic.control.layouts import TICK_WRENCH_INVALID as WRENCH_INVALID
from pbvic.control.layouts import TICK_WRENCH_NONFINITE as WRENCH_NONFINITE
from pbvic.control.planner import PHASES as PHASE_CODES

assert compiled.ST_SIZE == 185 and compiled.GEO_SIZE == 84 and compiled.IMP_GAINS_SIZE == 62  # ARENA's offsets

AVAILABLE = compiled.AVAILABLE

__all__ = ["AVAILABLE", "planner_step_packed", "filter_step_packed", "contact_update_packed", "fk_frames",
           "tick_packed", "TickArena", "MeasuredFrames", "ARENA", "PHASE_CODES", "OK", "JOINT_INVALID",
           "WRENCH_INVALID", "WRENCH_NONFINITE", "IMPEDANCE_NONFINITE", "CLIK_NONFINITE", "NOT_STARTED", "warm_up"]

#: the planner's phases by code (pbvic.control.planner.PHASES, in its order)
_WAIT, _GOTO, _APPROACH, _SETTLE, _HOLD, _RETRACT, _DONE = (PHASE_CODES.index(p) for p in (
    "wait", "goto", "approach", "settle", "hold", "retract", "done"))

#: :func:`tick_packed`'s results


@njit_kernel
def _slerp(w0, x0, y0, z0, w1, x1, y1, z1, t):
    """pbvic.spatial.quat_slerp_floats, operation for operation."""
    d = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
    if d < 0.0:
        w1, x1, y1, z1, d = -w1, -x1, -y1, -z1, -d
    pw, px, py, pz = w1 - d * w0, x1 - d * x0, y1 - d * y0, z1 - d * z0
    sn = np.sqrt(pw * pw + px * px + py * py + pz * pz)
    if sn < 1e-15:
        return w0, x0, y0, z0
    th = np.arctan2(sn, d)
    a, b = np.cos(t * th), np.sin(t * th) / sn
    w, x, y, z = a * w0 + b * pw, a * x0 + b * px, a * y0 + b * py, a * z0 + b * pz
    n = 1.0 / np.sqrt(w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n


@njit_kernel
def _qmul(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@njit_kernel
def _reset_settle(pb, n_blk):
    for k in range(n_blk):
        pb[PLAN_RING + k] = np.inf
        pb[PLAN_RING + n_blk + k] = -np.inf
    pb[64] = pb[65] = pb[66] = 0.0


@njit_kernel
def _force_settled(pp, pb, h0, h1, h2, has_h):
    """TaskPlanner._force_settled on the packed ring."""
    if not has_h:
        return True
    n_blk = int(pp[25])
    f = np.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
    i = int(pb[64])
    lo, hi = PLAN_RING + i, PLAN_RING + n_blk + i
    if pb[65] == 0.0:
        pb[lo] = pb[hi] = f
    elif f < pb[lo]:
        pb[lo] = f
    elif f > pb[hi]:
        pb[hi] = f
    pb[65] += 1.0
    if pb[65] < pp[24]:
        return False
    pb[65] = 0.0
    pb[64] = float((i + 1) % n_blk)
    pb[66] += 1.0
    if pb[66] < n_blk:
        return False
    mx, mn = -np.inf, np.inf
    for k in range(n_blk):
        mn = min(mn, pb[PLAN_RING + k])
        mx = max(mx, pb[PLAN_RING + n_blk + k])
    return mx - mn <= pp[7]


@njit_kernel
def _track(pp, pb):
    """TaskPlanner._track toward the packed target; returns the distance left."""
    e0, e1, e2 = pb[27] - pb[21], pb[28] - pb[22], pb[29] - pb[23]
    d = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if d == 0.0:
        pb[24] = pb[25] = pb[26] = 0.0
        return 0.0
    inv = 1.0 / d
    e0, e1, e2 = e0 * inv, e1 * inv, e2 * inv
    dt, ac = pp[3], pp[4]
    v = max(pb[24] * e0 + pb[25] * e1 + pb[26] * e2, 0.0)
    v1 = max(min(v + ac * dt, pp[5], np.sqrt(2.0 * ac * d) - ac * dt), 0.0)
    step = max(0.5 * (v + v1) * dt, 0.5 * ac * dt * dt)
    if step >= d:
        pb[21], pb[22], pb[23] = pb[27], pb[28], pb[29]
        pb[24] = pb[25] = pb[26] = 0.0
        return 0.0
    pb[21] += step * e0
    pb[22] += step * e1
    pb[23] += step * e2
    pb[24], pb[25], pb[26] = v1 * e0, v1 * e1, v1 * e2
    return d - step


@njit_kernel
def _advance_phase(pp, pb, tau, dist, h0, h1, h2, has_h):
    """TaskPlanner._advance_phase."""
    ph = int(pb[57])
    n_blk = int(pp[25])
    if ph == _GOTO or ph == _WAIT:
        ph = _APPROACH
    if ph == _APPROACH or ph == _SETTLE:
        at_target = dist <= pp[6]
        if at_target and np.isnan(pb[59]):
            pb[59] = tau
        if not at_target:
            if ph == _SETTLE:
                _reset_settle(pb, n_blk)
            ph = _APPROACH
        else:
            if ph == _APPROACH:
                _reset_settle(pb, n_blk)
            ph = _SETTLE
            if _force_settled(pp, pb, h0, h1, h2, has_h):
                ph = _HOLD
                pb[60] = tau
        if ph != _HOLD and tau > pp[10] + pp[9]:
            pb[61] = 1.0
            ph = _RETRACT
            pb[27], pb[28], pb[29] = pp[11], pp[12], pp[13]
    elif ph == _HOLD:
        if tau - pb[60] >= pp[8]:
            ph = _RETRACT
            pb[27], pb[28], pb[29] = pp[11], pp[12], pp[13]
    elif ph == _RETRACT:
        if dist == 0.0:
            ph = _DONE
    pb[57] = float(ph)


@njit_kernel
def filter_step_packed(pp, pb):
    """TaskPlanner.filter_step; a slerp of filt_q bumps its version (the reference rebinds the tuple)."""
    if pb[67] == 0.0:
        return
    a = pp[0]
    if pb[79] != 0.0:  # carried by the estimate's twist: raw, the first stage, the output
        dp0, dp1, dp2 = pb[86], pb[87], pb[88]
        dw, dx, dy, dz = pb[89], pb[90], pb[91], pb[92]
        pb[0], pb[1], pb[2] = pb[0] + dp0, pb[1] + dp1, pb[2] + dp2
        pb[3], pb[4], pb[5], pb[6] = _qmul(dw, dx, dy, dz, pb[3], pb[4], pb[5], pb[6])
        if pp[1] != 0.0:
            pb[7] += dp0
            pb[8] += dp1
            pb[9] += dp2
            pb[10], pb[11], pb[12], pb[13] = _qmul(dw, dx, dy, dz, pb[10], pb[11], pb[12], pb[13])
        pb[14] += dp0
        pb[15] += dp1
        pb[16] += dp2
        pb[17], pb[18], pb[19], pb[20] = _qmul(dw, dx, dy, dz, pb[17], pb[18], pb[19], pb[20])
        pb[PLAN_QVER] += 1.0
    r0, r1, r2 = pb[0], pb[1], pb[2]
    rw, rx, ry, rz = pb[3], pb[4], pb[5], pb[6]
    if pp[1] != 0.0:
        pb[7] += a * (r0 - pb[7])
        pb[8] += a * (r1 - pb[8])
        pb[9] += a * (r2 - pb[9])
        if pb[10] != rw or pb[11] != rx or pb[12] != ry or pb[13] != rz:
            pb[10], pb[11], pb[12], pb[13] = _slerp(pb[10], pb[11], pb[12], pb[13], rw, rx, ry, rz, a)
        r0, r1, r2 = pb[7], pb[8], pb[9]
        rw, rx, ry, rz = pb[10], pb[11], pb[12], pb[13]
    d0, d1, d2 = a * (r0 - pb[14]), a * (r1 - pb[15]), a * (r2 - pb[16])
    dd = d0 * d0 + d1 * d1 + d2 * d2
    lim = pp[2]
    if dd > lim * lim:
        k = lim / np.sqrt(dd)
        d0, d1, d2 = k * d0, k * d1, k * d2
        pb[62] += 1.0
    pb[14] += d0
    pb[15] += d1
    pb[16] += d2
    if pb[17] != rw or pb[18] != rx or pb[19] != ry or pb[20] != rz:
        pb[17], pb[18], pb[19], pb[20] = _slerp(pb[17], pb[18], pb[19], pb[20], rw, rx, ry, rz, a)
        pb[PLAN_QVER] += 1.0


@njit_kernel
def _goto(pp, pb, tau):
    """TaskPlanner._goto (its profile is TrapezoidProfile._eval of the packed goto profile)."""
    pb[57] = float(_GOTO)
    g = PLAN_GOTO
    a, tc, tf, vp, L = pb[g + 1], pb[g + 2], pb[g + 3], pb[g + 4], pb[g + 5]
    if tau <= 0.0:
        sig, dsig = 0.0, 0.0
    elif tau >= tf:
        sig, dsig = L, 0.0
    elif tau < tc:
        sig, dsig = 0.5 * a * tau * tau, a * tau
    elif tau < tf - tc:
        sig, dsig = vp * (tau - 0.5 * tc), vp
    else:
        r = tf - tau
        sig, dsig = L - 0.5 * a * r * r, a * r
    # the approach start under the filtered estimate (TaskPlanner._target_start)
    w, x, y, z = pb[17], pb[18], pb[19], pb[20]
    rx, ry, rz = quat_rotate(w, x, y, z, pp[11], pp[12], pp[13])
    pt0, pt1, pt2 = pb[14] + rx, pb[15] + ry, pb[16] + rz
    qw, qx, qy, qz = _qmul(w, x, y, z, pp[20], pp[21], pp[22], pp[23])
    d = pt0 - pb[46]
    pb[33] = pb[46] + sig * d
    pb[40] = dsig * d
    d = pt1 - pb[47]
    pb[34] = pb[47] + sig * d
    pb[41] = dsig * d
    d = pt2 - pb[48]
    pb[35] = pb[48] + sig * d
    pb[42] = dsig * d
    pb[36], pb[37], pb[38], pb[39] = _slerp(pb[49], pb[50], pb[51], pb[52], qw, qx, qy, qz, sig)
    pb[43], pb[44], pb[45] = dsig * pb[53], dsig * pb[54], dsig * pb[55]
    pb[56] = sig


@njit_kernel
def planner_step_packed(pp, pb, t, h0, h1, h2, has_h):
    """pbvic.control.planner.TaskPlanner.step, operation for operation, on the packed state ``pb``
    (``layouts.PLAN_VECTORS``, ``PLAN_SCALARS``) with the parameters ``pp``; ``h0..h2``: the contact force
    (``has_h`` False: none, taken as settled). Returns the phase's code (:data:`PHASE_CODES`)."""
    if t - t != 0.0:
        pb[63] += 1.0
        return int(pb[57])
    filter_step_packed(pp, pb)
    pb[43] = pb[44] = pb[45] = 0.0
    if not (pb[68] != 0.0 and pb[67] != 0.0):
        pb[57] = float(_WAIT)
        return _WAIT
    tau = t - pb[69]
    if tau < pb[70]:
        _goto(pp, pb, tau)
        return _GOTO
    tau -= pb[70]
    o0, o1, o2 = pb[14], pb[15], pb[16]
    qw, qx, qy, qz = pb[17], pb[18], pb[19], pb[20]
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)
    r10, r11, r12 = 2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)
    r20, r21, r22 = 2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)
    if pb[58] == 0.0:  # the approach's first tick: at its start
        pb[58] = 1.0
        pb[21], pb[22], pb[23] = pp[11], pp[12], pp[13]
        pb[30], pb[31], pb[32] = o0, o1, o2
        pb[PLAN_ANCHOR_QVER] = pb[PLAN_QVER]
        dist = np.inf
    else:
        if pb[PLAN_QVER] != pb[PLAN_ANCHOR_QVER] or o0 != pb[30] or o1 != pb[31] or o2 != pb[32]:
            if pb[79] != 0.0:  # the reference carried with the object by its twist
                a0, a1, a2 = pb[30], pb[31], pb[32]
                v0, v1, v2 = pb[33] - a0, pb[34] - a1, pb[35] - a2
                c0, c1, c2 = quat_rotate(pb[89], pb[90], pb[91], pb[92], v0, v1, v2)
                d0, d1, d2 = a0 + pb[86] + c0 - o0, a1 + pb[87] + c1 - o1, a2 + pb[88] + c2 - o2
            else:
                d0, d1, d2 = pb[33] - o0, pb[34] - o1, pb[35] - o2
            pb[21] = r00 * d0 + r10 * d1 + r20 * d2
            pb[22] = r01 * d0 + r11 * d1 + r21 * d2
            pb[23] = r02 * d0 + r12 * d1 + r22 * d2
            pb[30], pb[31], pb[32] = o0, o1, o2
            pb[PLAN_ANCHOR_QVER] = pb[PLAN_QVER]
        dist = _track(pp, pb)
    _advance_phase(pp, pb, tau, dist, h0, h1, h2, has_h)
    a0, a1, a2 = pb[21], pb[22], pb[23]
    pb[56] = (a0 - pp[11]) * pp[17] + (a1 - pp[12]) * pp[18] + (a2 - pp[13]) * pp[19]
    pb[33] = o0 + r00 * a0 + r01 * a1 + r02 * a2
    pb[34] = o1 + r10 * a0 + r11 * a1 + r12 * a2
    pb[35] = o2 + r20 * a0 + r21 * a1 + r22 * a2
    v0, v1, v2 = pb[24], pb[25], pb[26]
    pb[40] = r00 * v0 + r01 * v1 + r02 * v2
    pb[41] = r10 * v0 + r11 * v1 + r12 * v2
    pb[42] = r20 * v0 + r21 * v1 + r22 * v2
    if pb[79] != 0.0:  # the surface point's own velocity
        w0, w1, w2 = pb[83], pb[84], pb[85]
        e0, e1, e2 = pb[33] - o0, pb[34] - o1, pb[35] - o2
        pb[40] += pb[80] + (w1 * e2 - w2 * e1)
        pb[41] += pb[81] + (w2 * e0 - w0 * e2)
        pb[42] += pb[82] + (w0 * e1 - w1 * e0)
        pb[43], pb[44], pb[45] = w0, w1, w2
    pb[36], pb[37], pb[38], pb[39] = _qmul(qw, qx, qy, qz, pp[20], pp[21], pp[22], pp[23])
    return int(pb[57])


@njit_kernel
def contact_update_packed(cb, t, h0, h1, h2):
    """pbvic.control.wrench.ContactDetector.update on the packed state ``cb`` (``layouts.CONTACT_SCALARS``, then
    f_on², f_off², t_on); returns in_contact."""
    n2 = h0 * h0 + h1 * h1 + h2 * h2
    if n2 - n2 != 0.0 or t - t != 0.0:
        cb[4] += 1.0
        return cb[0] != 0.0
    if cb[0] != 0.0:
        if n2 < cb[6]:
            cb[0] = 0.0
            cb[1] = np.nan
            cb[2] += 1.0
            cb[3] = t
    elif n2 > cb[5]:
        if np.isnan(cb[1]):
            cb[1] = t
        if t - cb[1] >= cb[7] - 1e-9:
            cb[0] = 1.0
            cb[2] += 1.0
            cb[3] = t
    else:
        cb[1] = np.nan
    return cb[0] != 0.0


@njit_kernel
def fk_frames(q, geo, mgeo, p_t, R_t, p_s, R_s):
    """FK of two frames on the chain's last joint at the joint values ``q`` (a tuple): the tip (``mgeo[0:12]``:
    its rotation and position in the last joint's frame) into ``p_t, R_t`` and the sensor (``mgeo[12:24]``) into
    ``p_s, R_s`` (the rotations as 9 floats, column-major: Pinocchio's order, the arena's); ``geo``: the chain of
    :class:`pbvic.control.compiled.ClikBuffers` (the same operations as :func:`pbvic.control.compiled.fk_jacobian`,
    the running pose in locals)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    p0 = p1 = p2 = 0.0
    for i in range(6):
        o, u = 9 * i, 54 + 3 * i
        p0, p1, p2, j00, j01, j02, j10, j11, j12, j20, j21, j22 = joint_frame(
            geo, o, geo, u, p0, p1, p2, r00, r01, r02, r10, r11, r12, r20, r21, r22)
        a = int(mgeo[24 + i])
        cq, sq = np.cos(q[i]), np.sin(q[i])
        r00, r01, r02 = turn_row(a, cq, sq, j00, j01, j02)
        r10, r11, r12 = turn_row(a, cq, sq, j10, j11, j12)
        r20, r21, r22 = turn_row(a, cq, sq, j20, j21, j22)
    _frame_on_last(mgeo, 0, p_t, R_t, p0, p1, p2, r00, r01, r02, r10, r11, r12, r20, r21, r22)
    _frame_on_last(mgeo, 12, p_s, R_s, p0, p1, p2, r00, r01, r02, r10, r11, r12, r20, r21, r22)


@njit_kernel
def _frame_on_last(mgeo, m, p, R, p0, p1, p2, r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """The frame placed at ``mgeo[m:m+12]`` (rotation, position) in the last joint's frame: ``p`` and ``R`` (9,
    column-major)."""
    t0, t1, t2 = mgeo[m + 9], mgeo[m + 10], mgeo[m + 11]
    p[0] = p0 + r00 * t0 + r01 * t1 + r02 * t2
    p[1] = p1 + r10 * t0 + r11 * t1 + r12 * t2
    p[2] = p2 + r20 * t0 + r21 * t1 + r22 * t2
    for c in range(3):
        b0, b1, b2 = mgeo[m + c], mgeo[m + 3 + c], mgeo[m + 6 + c]
        R[3 * c] = r00 * b0 + r01 * b1 + r02 * b2
        R[3 * c + 1] = r10 * b0 + r11 * b1 + r12 * b2
        R[3 * c + 2] = r20 * b0 + r21 * b1 + r22 * b2


#: the fused tick's arena (one float64 array): name -> (offset, size); the planner's state (its size depends on
#: the settle window) is last, at ARENA_PLAN
ARENA = {"clik_st": (0, compiled.ST_SIZE), "clik_geo": (185, compiled.GEO_SIZE), "mgeo": (269, 30),
         "p_tip": (299, 3), "R_tip": (302, 9), "p_sensor": (311, 3), "R_sensor": (314, 9),
         "wrench_par": (323, WRENCH_PAR_SIZE), "wrench": (334, WRENCH_SIZE), "contact": (375, CONTACT_SIZE),
         "imp_gains": (383, compiled.IMP_GAINS_SIZE), "imp": (445, IMP_SIZE), "plan_par": (471, PLAN_PAR_SIZE),
         "clik_ist": (497, compiled.IST_SIZE)}
ARENA_PLAN = 508


class TickArena:
    """The memory of the fused tick: every compiled component's packed state as a view of one float64 array
    ``f`` (at :data:`ARENA`'s offsets), so that the tick's kernel takes two arrays (``f`` and the CLIK's int
    array) instead of fifteen: a numba call's cost grows with the arrays it unboxes. The rotations are
    column-major views, as Pinocchio's; ``clik_ist``, the CLIK's int64 array, is the arena's bytes viewed as
    int64 (the kernel views them so too), so that the tick takes one array of its own."""

    def __init__(self, plan_size: int):
        self.f = np.zeros(ARENA_PLAN + plan_size)
        for name, (off, size) in ARENA.items():
            v = self.f[off:off + size]
            if name == "clik_ist":
                v = v.view(np.int64)
            setattr(self, name, v.reshape((3, 3), order="F") if name.startswith("R_") else v)
        self.plan = self.f[ARENA_PLAN:]


class MeasuredFrames:
    """The tip's and the sensor's pose at the measured joints (``p_tip, R_tip, p_sensor, R_sensor``: views of a
    :class:`TickArena`) by the compiled FK: the controller's ``kin_meas`` when its tick is fused."""

    def __init__(self, arena: TickArena, tip, sensor, tip_frame: str, sensor_frame: str):
        self._arena = arena
        self.tip_frame, self.sensor_frame = tip_frame, sensor_frame
        arena.mgeo[:] = np.concatenate([tip.R_tip.ravel(), tip.p_tip, sensor.R_tip.ravel(), sensor.p_tip, tip.axis])
        self.p_tip, self.R_tip, self.p_sensor, self.R_sensor = arena.p_tip, arena.R_tip, arena.p_sensor, arena.R_sensor
        f = arena.f
        self._out = (f[_PT:_PT + 3], f[_RT:_RT + 9], f[_PS:_PS + 3], f[_RS:_RS + 9])  # the kernel's flat views

    def update_poses(self, q) -> None:
        """FK at ``q`` (a float64 array, unchecked), as :meth:`pbvic.kinematics.Kinematics.update_poses`."""
        a = self._arena
        fk_frames(tuple(q.tolist()), a.clik_geo, a.mgeo, *self._out)


_ST, _GEO, _MG = ARENA["clik_st"][0], ARENA["clik_geo"][0], ARENA["mgeo"][0]
_PT, _RT, _PS, _RS = ARENA["p_tip"][0], ARENA["R_tip"][0], ARENA["p_sensor"][0], ARENA["R_sensor"][0]
_WP, _W, _CB = ARENA["wrench_par"][0], ARENA["wrench"][0], ARENA["contact"][0]
_IG, _IB, _PP = ARENA["imp_gains"][0], ARENA["imp"][0], ARENA["plan_par"][0]
_IST = ARENA["clik_ist"][0]
_STARTED = ARENA_PLAN + PLAN_SCALARS["started"][0]


@njit_kernel
def tick_packed(f, q, fs, ts, t, task_time):
    """One integrating tick on the arena ``f`` (:class:`TickArena`, the CLIK's int array within it): ``q`` the
    measured joints, ``fs, ts`` the raw force and torque (float64 arrays, read-only as the samples' are).
    Joints or a wrench of the wrong length or not finite change nothing (the wrench's rejection counted, as
    the reference's input check counts it); else FK of the tip and the sensor at the joints, the wrench
    pipeline, the contact detector at ``t``, the planner at ``task_time``, the impedance and the CLIK.

    Nothing is read or written but the planner's ``started`` flag while the planner has not started: returns
    :data:`NOT_STARTED` (negative: the reference sequence starts it).

    Else returns one int (a call's cost grows with what it returns): bits 0–2 :data:`OK`,
    :data:`JOINT_INVALID` / :data:`WRENCH_INVALID` / :data:`WRENCH_NONFINITE` (nothing done),
    :data:`IMPEDANCE_NONFINITE` / :data:`CLIK_NONFINITE` where the reference tick latches its fault (the CLIK
    not stepped after a non-finite compliant frame); bit 3 in contact; from bit 4 the planner's phase code."""
    if f[_STARTED] == 0.0:
        return NOT_STARTED
    if q.shape[0] != 6 or not np.isfinite(q[0] + q[1] + q[2] + q[3] + q[4] + q[5]):
        return JOINT_INVALID
    if fs.shape[0] != 3 or ts.shape[0] != 3:
        return WRENCH_INVALID
    x = (fs[0], fs[1], fs[2], ts[0], ts[1], ts[2])
    if not np.isfinite(x[0] + x[1] + x[2] + x[3] + x[4] + x[5]):
        f[_W + 40] += 1.0
        return WRENCH_NONFINITE
    geo = f[_GEO:_GEO + 84]
    ist = f[_IST:_IST + compiled.IST_SIZE].view(np.int64)
    p_t, p_s = f[_PT:_PT + 3], f[_PS:_PS + 3]
    fk_frames(q, geo, f[_MG:_MG + 30], p_t, f[_RT:_RT + 9], p_s, f[_RS:_RS + 9])
    w = f[_W:_W + WRENCH_SIZE]
    # the sensor's rotation, column-major in the arena
    wrench_step_rot(f[_WP:_WP + WRENCH_PAR_SIZE], w, x, f[_RS], f[_RS + 3], f[_RS + 6], f[_RS + 1], f[_RS + 4],
                    f[_RS + 7], f[_RS + 2], f[_RS + 5], f[_RS + 8], p_s, p_t)
    h0, h1, h2 = w[24], w[25], w[26]
    flags = 8 if contact_update_packed(f[_CB:_CB + CONTACT_SIZE], t, h0, h1, h2) else 0
    pb = f[ARENA_PLAN:]
    flags += 16 * planner_step_packed(f[_PP:_PP + PLAN_PAR_SIZE], pb, task_time, h0, h1, h2, True)
    ib = f[_IB:_IB + IMP_SIZE]
    if not impedance_step_packed(f[_IG:_IG + compiled.IMP_GAINS_SIZE], ib,
                                 (pb[33], pb[34], pb[35], pb[36], pb[37], pb[38], pb[39], pb[40], pb[41], pb[42],
                                  pb[43], pb[44], pb[45], h0, h1, h2, w[27], w[28], w[29])):
        return flags + IMPEDANCE_NONFINITE
    if not clik_step_packed(geo, f[_ST:_ST + compiled.ST_SIZE], ist, ib[13:16], ib[16:20], ib[20:23], ib[23:26]):
        return flags + CLIK_NONFINITE
    return flags + OK


_warmed = False


def warm_up() -> None:
    """Compile (or load from the cache) the planner's, the detector's, the FK's and the tick's kernels for the
    argument types the controller passes, once per process (on a scratch arena of the shipped arm: the types,
    not the values, make a signature)."""
    global _warmed
    if _warmed or not AVAILABLE:
        return
    from pbvic.kinematics import Kinematics

    n_blk = 6
    arena = TickArena(PLAN_RING + 2 * n_blk)
    b = compiled.ClikBuffers(compiled.chain_of(Kinematics()), arena.clik_st, arena.clik_geo, arena.clik_ist)
    b.par[:] = (500.0, 1000.0, 0.001, 0.0025, 0.0025, 0.3, 3.0, 0.003)
    b.dq_inv[:] = 1.0 / 3.0
    b.lo[:], b.hi[:] = -3.0, 3.0
    arena.mgeo[[0, 4, 8, 12, 16, 20]] = 1.0
    arena.mgeo[24:30] = b.ist[:6]
    arena.plan_par[24], arena.plan_par[25] = 50.0, float(n_blk)
    arena.imp[6] = arena.imp[16] = 1.0
    arena.imp_gains[0] = 0.001
    planner_step_packed(arena.plan_par, arena.plan, 0.0, 0.0, 0.0, 0.0, True)
    filter_step_packed(arena.plan_par, arena.plan)
    contact_update_packed(arena.contact, 0.0, 0.0, 0.0, 0.0)
    f = arena.f
    fk_frames((0.0,) * 6, arena.clik_geo, arena.mgeo, f[_PT:_PT + 3], f[_RT:_RT + 9], f[_PS:_PS + 3], f[_RS:_RS + 9])
    ro = np.zeros(6)
    ro.setflags(write=False)
    tick_packed(arena.f, ro, ro[:3], ro[3:], 0.0, 0.0)
    # one signature, read-only samples (the types' frozen arrays): a writeable array converts to it, any other
    # type is refused (TypeError; the controller then runs the reference sequence) instead of compiling in a
    # running loop
    tick_packed.disable_compile()
    _warmed = True


if __name__ == "__main__":  # deploy/setup.sh: compile and cache the kernels
    import time
    from pathlib import Path

    # numba keys this file's cache on its own source only, and these kernels inline compiled.py's: a set-up
    # always compiles them afresh so that an edit there never leaves a stale tick in the cache
    for stale in (Path(__file__).parent / "__pycache__").glob("compiled_tick.*.nb[ic]"):
        stale.unlink(missing_ok=True)
    t0 = time.perf_counter()
    warm_up()
    print(f"pbvic.control.compiled_tick: kernels {'ready' if AVAILABLE else 'not available (no numba)'} "
          f"in {time.perf_counter() - t0:.1f} s")
