"""Compiled kernel of the estimation step (numba): :meth:`pbvic.estimation.ekf.ObjectPoseEKF.step` — prediction,
undistortion of the raw points, the landmark model with its camera-bias columns, the per-item gates, the
contact rows and the joint Joseph-form update with the camera-bias chart reset — in one call over the filter's
arrays. The Python/numpy step of ``ekf.py`` is the reference it is tested against (tests/test_ekf_compiled.py).

The step is Python calling numpy on 2×6 to 18×18 arrays: a numpy call costs more than its arithmetic, and a
step makes about a hundred of them. A numba call costs ~0.3 µs plus its arguments' unboxing, so the kernel is
the whole step, and its constants (camera, noise, gates, surface, landmarks) are one array (:func:`geometry`).

Covered (:func:`unsupported` says why not otherwise; the reference then runs): the plane and the sphere,
the tangent-plane n_h rows, both contact models, raw points undistorted first (``cv2.undistortPoints``'
iteration, bit for bit) or already undistorted, a camera without distortion; one camera (several: the
reference).

``AVAILABLE`` is False where numba cannot be imported; the kernel compiles on first call and is cached on disk
(``cache=True``): :func:`warm_up` compiles or loads it before an estimation loop starts.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a dependency; a machine without its compiler runs the Python reference
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover - numba is installed where the suite runs
    numba = None
    AVAILABLE = False

__all__ = ["AVAILABLE", "REASONS", "geometry", "unsupported", "ekf_step", "warm_up", "load_kernel"]

#: item codes of the kernel's report (``ist[:N + 2]``: the points, n_h, the contact row) → StepReport
USED, REJECTED = 1, 2
#: the codes of dropped items and their StepReport reasons
REASONS = {3: "not_seen", 4: "invalid", 5: "out_of_view", 6: "disabled", 7: "no_tip_point", 8: "needs_n_h"}
_NOT_SEEN, _INVALID, _OUT_OF_VIEW, _DISABLED, _NO_TIP, _NEEDS_NH = 3, 4, 5, 6, 7, 8
#: bits of the kernel's ``mask`` argument
HAS_POINTS, HAS_NH, HAS_PQ, UNDISTORTED = 1, 2, 4, 8

# offsets in the geometry array (:func:`geometry`)
_CAM, _RCB, _OC, _RC, _PAR, _SURF, _OPT, _LM = 0, 9, 18, 21, 30, 48, 53, 57


def _njit(fn):
    # the GIL is kept, as in pbvic.control.compiled: the step is short, a released GIL costs a switch interval
    return numba.njit(cache=True, nogil=False, fastmath=False)(fn) if AVAILABLE else fn


def unsupported(ekf) -> str | None:
    """Why the kernel cannot run ``ekf``'s step (None: it can)."""
    from .surfaces import Plane, Sphere

    cfg = ekf.cfg
    if getattr(ekf, "n_cameras", 1) != 1:
        return f"{ekf.n_cameras} cameras (the kernel has one)"
    if type(ekf.surface) not in (Plane, Sphere):
        return f"surface {type(ekf.surface).__name__} (the kernel has the plane and the sphere)"
    if cfg.normal_mode != "tangent":
        return f"normal_mode {cfg.normal_mode!r} (the kernel has the tangent rows)"
    if not cfg.undistort_first and any(ekf.camera.dist_coeffs):
        return "the distorted point model (undistort_first=False with a distorted camera)"
    return None


def geometry(ekf) -> np.ndarray:
    """The constants of ``ekf``'s step in one float64 array (offsets ``_CAM`` … ``_LM``)."""
    from .surfaces import Sphere

    cfg, cam, surf = ekf.cfg, ekf.camera, ekf.surface
    sphere = type(surf) is Sphere
    par = [cfg.pixel_var, cfg.normal_var, cfg.contact_var, cfg.tip_radius, cfg.z_min, *ekf._uv_lo.tolist(),
           *ekf._uv_hi.tolist(), ekf._thr1, ekf._thr2, ekf._cos_normal_max, cfg.dt, cfg.q_vel, cfg.q_omega,
           ekf._isig_px, ekf._isig_n, ekf._isig_c]
    surf_ = [1.0, *surf.center_o.tolist(), surf.radius] if sphere else [0.0, 0.0, 0.0, 0.0, 0.0]
    opt = [float(cfg.undistort_first and any(cam.dist_coeffs)), float(cfg.contact_model == "paper"),
           float(cfg.gate_contact_rows), float(cfg.max_contact_rejections)]
    g = np.concatenate([[cam.fx, cam.fy, cam.cx, cam.cy], np.asarray(cam.dist_coeffs, dtype=float),
                        cam._R_cb.ravel(), cam._o_c, cam.R_base_cam.ravel(), par, surf_, opt, ekf.landmarks_o.ravel()])
    assert g.shape[0] == _LM + 3 * ekf.n_landmarks
    return g


@_njit
def _mm(A, B):
    """``A B`` in loops (numba's ``@`` wants contiguous operands, and costs compile time per use)."""
    n, p = A.shape[0], B.shape[1]
    C = np.zeros((n, p))
    for i in range(n):
        for k in range(A.shape[1]):
            a = A[i, k]
            if a != 0.0:
                for j in range(p):
                    C[i, j] += a * B[k, j]
    return C


@_njit
def _mmt(A, B):
    """``A Bᵀ`` in loops."""
    n, p = A.shape[0], B.shape[0]
    C = np.empty((n, p))
    for i in range(n):
        for j in range(p):
            s = 0.0
            for k in range(A.shape[1]):
                s += A[i, k] * B[j, k]
            C[i, j] = s
    return C


@_njit
def _quat_rot(w, x, y, z, R):
    """R of the quaternion (w, x, y, z): pbvic.spatial.quat_to_rot_unchecked, operation for operation."""
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    R[0, 0], R[0, 1], R[0, 2] = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)
    R[1, 0], R[1, 1], R[1, 2] = 2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)
    R[2, 0], R[2, 1], R[2, 2] = 2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)


@_njit
def _exp_quat(tx, ty, tz):
    a2 = tx * tx + ty * ty + tz * tz
    if a2 < 1e-16:
        return 1.0 - a2 / 8.0, 0.5 * tx, 0.5 * ty, 0.5 * tz
    a = math.sqrt(a2)
    s = math.sin(0.5 * a) / a
    return math.cos(0.5 * a), s * tx, s * ty, s * tz


@_njit
def _rotate_quat(x, tx, ty, tz):
    """``q ← normalise(Exp(θ) ⊗ q)`` on ``x[3:7]``; returns ``Exp(θ)`` (ekf._rotate_quat_in_place)."""
    a2 = tx * tx + ty * ty + tz * tz
    a = math.sqrt(a2)
    if a < 1e-8:
        ew, es = 1.0 - a2 / 8.0, 0.5
    else:
        ew, es = math.cos(0.5 * a), math.sin(0.5 * a) / a
    ex, ey, ez = es * tx, es * ty, es * tz
    qw, qx, qy, qz = x[3], x[4], x[5], x[6]
    nw = ew * qw - ex * qx - ey * qy - ez * qz
    nx = ew * qx + ex * qw + ey * qz - ez * qy
    ny = ew * qy - ex * qz + ey * qw + ez * qx
    nz = ew * qz + ex * qy - ey * qx + ez * qw
    inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    x[3], x[4], x[5], x[6] = nw * inv, nx * inv, ny * inv, nz * inv
    return ew, ex, ey, ez


@_njit
def _predict(x, P, Pp, dt, nm, geo):
    """Constant-twist propagation of ``x`` in place (ekf.propagate_unchecked) and ``Pp = F P Fᵀ + (dt/dt₀) Q_d``.
    F differs from the identity in its first 6 rows only."""
    n = P.shape[0]
    tx, ty, tz = dt * x[10], dt * x[11], dt * x[12]
    a2 = tx * tx + ty * ty + tz * tz
    a = math.sqrt(a2)
    ew, ex, ey, ez = _rotate_quat(x, tx, ty, tz)
    for i in range(3):
        x[i] += dt * x[7 + i]
    F = np.zeros((6, n))
    for i in range(3):
        F[i, i] = 1.0
        F[i, nm + i] = dt
    if a == 0.0:
        for i in range(3):
            F[3 + i, 3 + i] = 1.0
            F[3 + i, nm + 3 + i] = dt
    else:
        _quat_rot(ew, ex, ey, ez, F[3:6, 3:6])
        if a < 1e-4:
            c1, c2 = 0.5, 1.0 / 6.0
        else:
            c1, c2 = (1.0 - math.cos(a)) / a2, (a - math.sin(a)) / (a2 * a)
        # J_l = I + c1 S + c2 S², S = S(th): S² = th thᵀ − a² I
        d0 = 1.0 - c2 * a2
        j = nm + 3
        F[3, j] = dt * (d0 + c2 * tx * tx)
        F[3, j + 1] = dt * (c2 * tx * ty - c1 * tz)
        F[3, j + 2] = dt * (c2 * tx * tz + c1 * ty)
        F[4, j] = dt * (c2 * ty * tx + c1 * tz)
        F[4, j + 1] = dt * (d0 + c2 * ty * ty)
        F[4, j + 2] = dt * (c2 * ty * tz - c1 * tx)
        F[5, j] = dt * (c2 * tz * tx - c1 * ty)
        F[5, j + 1] = dt * (c2 * tz * ty + c1 * tx)
        F[5, j + 2] = dt * (d0 + c2 * tz * tz)
    Pp[:, :] = P
    Pp[:6] = _mm(F, P)  # rows 0:6 of F P, the others are P's
    PFt = _mmt(Pp, F)  # columns 0:6 of (F P) Fᵀ
    for i in range(n):
        for j in range(6):
            Pp[i, j] = PFt[i, j]
    s = dt / geo[_PAR + 12]
    for i in range(3):
        Pp[nm + i, nm + i] += geo[_PAR + 13] * s
        Pp[nm + 3 + i, nm + 3 + i] += geo[_PAR + 14] * s


@_njit
def _undistort(u, v, geo):
    """cv2.undistortPoints with P = K (its default 5 fixed-point iterations), operation for operation."""
    fx, fy, cx, cy = geo[_CAM], geo[_CAM + 1], geo[_CAM + 2], geo[_CAM + 3]
    k0, k1, k2, k3, k4 = geo[_CAM + 4], geo[_CAM + 5], geo[_CAM + 6], geo[_CAM + 7], geo[_CAM + 8]
    ifx, ify = 1.0 / fx, 1.0 / fy
    x, y = (u - cx) * ifx, (v - cy) * ify
    x0, y0 = x, y
    for _ in range(5):
        r2 = x * x + y * y
        icdist = 1.0 / (1.0 + ((k4 * r2 + k1) * r2 + k0) * r2)
        if icdist < 0.0:
            x, y = (u - cx) * ifx, (v - cy) * ify
            break
        dx = 2.0 * k2 * x * y + k3 * (r2 + 2.0 * x * x)
        dy = k2 * (r2 + 2.0 * y * y) + 2.0 * k3 * x * y
        x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
    return fx * x + cx, fy * y + cy


@_njit
def _points(x, Pc, b_t, R_b, uv, undistorted, nb, geo, H, nu, ist, d2):
    """The landmark rows (ObjectPoseEKF.update's image part with _points_model): per point its model, 2×nm
    Jacobian and gate; the accepted ones whitened into ``H``, ``nu``. Returns the number of rows."""
    nl = uv.shape[0]
    nm = 6 + nb
    fx, fy, cx, cy = geo[_CAM], geo[_CAM + 1], geo[_CAM + 2], geo[_CAM + 3]
    Rcb = geo[_RCB:_RCB + 9].reshape((3, 3))
    oc = geo[_OC:_OC + 3]
    Rc = geo[_RC:_RC + 9].reshape((3, 3))
    pv, zmin = geo[_PAR], geo[_PAR + 4]
    lo_u, lo_v, hi_u, hi_v = geo[_PAR + 5], geo[_PAR + 6], geo[_PAR + 7], geo[_PAR + 8]
    thr, isig = geo[_PAR + 10], geo[_PAR + 15]
    undist = geo[_OPT] != 0.0 and not undistorted
    R = np.empty((3, 3))
    _quat_rot(x[3], x[4], x[5], x[6], R)
    # the model camera sees the equivalent pose o' = o_c + E(o − o_c − b_t), R' = E R, E = R_c R_bᵀ R_cᵀ
    oe = np.empty(3)
    if nb:
        E = _mmt(_mmt(Rc, R_b), Rc)
        d = x[0:3] - oc - b_t
        Re = _mm(E, R)
        for i in range(3):
            oe[i] = oc[i] + E[i, 0] * d[0] + E[i, 1] * d[1] + E[i, 2] * d[2]
    else:
        E = R  # not read without bias states (numba wants it bound on both branches)
        Re = R
        oe[:] = x[0:3]
    # camera-frame position of the object origin and the rotation object → camera
    t = np.empty(3)
    for i in range(3):
        t[i] = Rcb[i, 0] * (oe[0] - oc[0]) + Rcb[i, 1] * (oe[1] - oc[1]) + Rcb[i, 2] * (oe[2] - oc[2])
    Rco = _mm(Rcb, Re)
    PJ = Pc[:nm, :nm]
    J = np.empty((2, nm))
    JP = np.empty((2, nm))
    M = np.empty((2, 3))
    m = 0
    for j in range(nl):
        u_raw, v_raw = uv[j, 0], uv[j, 1]
        if undist and math.isfinite(u_raw) and math.isfinite(v_raw):
            mu, mv = _undistort(u_raw, v_raw, geo)
        else:
            mu, mv = u_raw, v_raw
        lx, ly, lz = geo[_LM + 3 * j], geo[_LM + 3 * j + 1], geo[_LM + 3 * j + 2]
        px = t[0] + Rco[0, 0] * lx + Rco[0, 1] * ly + Rco[0, 2] * lz
        py = t[1] + Rco[1, 0] * lx + Rco[1, 1] * ly + Rco[1, 2] * lz
        pz = t[2] + Rco[2, 0] * lx + Rco[2, 1] * ly + Rco[2, 2] * lz
        iz = 1.0 / max(pz, 1e-9)  # keep finite; z ≤ z_min is out of view
        xn, yn = px * iz, py * iz
        pu, pvv = xn * fx + cx, yn * fy + cy
        e0, e1 = mu - pu, mv - pvv
        if not (math.isfinite(e0) and math.isfinite(e1)):
            ist[j] = _NOT_SEEN if (math.isnan(u_raw) or math.isnan(v_raw)) else _INVALID
            continue
        if not (pz > zmin and lo_u <= pu <= hi_u and lo_v <= pvv <= hi_v):
            ist[j] = _OUT_OF_VIEW
            continue
        # J_pix (camera frame) = [[f_x/z, 0, −f_x x/z], [0, f_y/z, −f_y y/z]]; M = J_pix R_cᵀ: ∂uv/∂p (base)
        a0, a1, a2 = fx * iz, -fx * xn * iz, fy * iz
        b2 = -fy * yn * iz
        for c in range(3):
            M[0, c] = a0 * Rcb[0, c] + a1 * Rcb[2, c]
            M[1, c] = a2 * Rcb[1, c] + b2 * Rcb[2, c]
        # R' ^o p (base frame): rows [m, (a × m)ᵀ] of the screw Jacobian in the model camera's pose
        ax = Re[0, 0] * lx + Re[0, 1] * ly + Re[0, 2] * lz
        ay = Re[1, 0] * lx + Re[1, 1] * ly + Re[1, 2] * lz
        az = Re[2, 0] * lx + Re[2, 1] * ly + Re[2, 2] * lz
        for r in range(2):
            m0, m1, m2 = M[r, 0], M[r, 1], M[r, 2]
            w0, w1, w2 = ay * m2 - az * m1, az * m0 - ax * m2, ax * m1 - ay * m0
            if nb:
                # δo' = E δo, δθ' = E δθ; the camera moved by δb_t moves the object by −δb_t
                for c in range(3):
                    q0 = m0 * E[0, c] + m1 * E[1, c] + m2 * E[2, c]
                    J[r, c] = q0
                    J[r, 3 + c] = w0 * E[0, c] + w1 * E[1, c] + w2 * E[2, c]
                    J[r, 6 + c] = -q0
                if nb == 6:
                    # R_b ← R_b Exp(δφ): pixels move by J_pix S(p_c) δφ, rows m × p_c
                    g0, g1, g2 = (a0, 0.0, a1) if r == 0 else (0.0, a2, b2)
                    J[r, 9], J[r, 10], J[r, 11] = g1 * pz - g2 * py, g2 * px - g0 * pz, g0 * py - g1 * px
            else:
                J[r, 0], J[r, 1], J[r, 2] = m0, m1, m2
                J[r, 3], J[r, 4], J[r, 5] = w0, w1, w2
        for r in range(2):
            for c in range(nm):
                s = 0.0
                for k in range(nm):
                    s += J[r, k] * PJ[k, c]
                JP[r, c] = s
        s00 = s11 = s01 = 0.0
        for c in range(nm):
            s00 += JP[0, c] * J[0, c]
            s11 += JP[1, c] * J[1, c]
            s01 += JP[0, c] * J[1, c]
        a00, a11 = s00 + pv, s11 + pv
        dd = (a11 * e0 * e0 - 2.0 * s01 * e0 * e1 + a00 * e1 * e1) / (a00 * a11 - s01 * s01)
        d2[j] = dd
        if dd <= thr:
            ist[j] = USED
            for r in range(2):
                for c in range(nm):
                    H[m + r, c] = J[r, c] * isig
            nu[m], nu[m + 1] = e0 * isig, e1 * isig
            m += 2
        else:
            ist[j] = REJECTED
    return m


@_njit
def _contact(x, Pc, nh, pq, has_nh, nb, geo, H, nu, m, ist, d2, nl):
    """The n_h rows (tangent plane) and the contact row (constraint or the paper's δ_hq) of
    ObjectPoseEKF.update, gated; returns (rows now in H, any contact row rejected, n_h reversed)."""
    i_nh, i_c = nl, nl + 1
    nm = 6 + nb
    R = np.empty((3, 3))
    _quat_rot(x[3], x[4], x[5], x[6], R)
    ox, oy, oz = x[0], x[1], x[2]
    px, py, pz = pq[0], pq[1], pq[2]
    rx, ry, rz = px - ox, py - oy, pz - oz
    normal_var, contact_var, tip = geo[_PAR + 1], geo[_PAR + 2], geo[_PAR + 3]
    thr1, thr2, cos_max = geo[_PAR + 9], geo[_PAR + 10], geo[_PAR + 11]
    isig_n, isig_c = geo[_PAR + 16], geo[_PAR + 17]
    sphere = geo[_SURF] != 0.0
    paper = geo[_OPT + 1] != 0.0
    gate = geo[_OPT + 2] != 0.0
    have_nm = False
    mx = my = mz = 0.0
    if has_nh:
        hx, hy, hz = nh[0], nh[1], nh[2]
        nn = math.sqrt(hx * hx + hy * hy + hz * hz)
        if math.isfinite(nn) and nn > 1e-9:
            mx, my, mz = hx / nn, hy / nn, hz / nn
            have_nm = True
        else:
            ist[i_nh] = _INVALID
    Jh = np.zeros((3, 6))
    g = 0.0
    if sphere:
        # force_normal_unchecked: n = R n_o, J^ν_h = −[N, S(n) − N S(r)], N = R N_o Rᵀ
        dv = np.empty(3)
        for i in range(3):
            dv[i] = R[0, i] * rx + R[1, i] * ry + R[2, i] * rz - geo[_SURF + 1 + i]  # Rᵀ r − c
        rr = math.sqrt(dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2])
        n_o = dv / rr
        N_o = (np.eye(3) - np.outer(n_o, n_o)) / rr
        nx = R[0, 0] * n_o[0] + R[0, 1] * n_o[1] + R[0, 2] * n_o[2]
        ny = R[1, 0] * n_o[0] + R[1, 1] * n_o[1] + R[1, 2] * n_o[2]
        nz = R[2, 0] * n_o[0] + R[2, 1] * n_o[1] + R[2, 2] * n_o[2]
        N = _mmt(_mm(R, N_o), R)
        Sr = np.array(((0.0, -rz, ry), (rz, 0.0, -rx), (-ry, rx, 0.0)))
        NS = _mm(N, Sr)
        Jh[:, :3] = -N
        Jh[:, 3:] = NS
        Jh[0, 4] += nz
        Jh[0, 5] -= ny
        Jh[1, 3] -= nz
        Jh[1, 5] += nx
        Jh[2, 3] += ny
        Jh[2, 4] -= nx
        g = rr - geo[_SURF + 4]
    else:
        nx, ny, nz = R[0, 2], R[1, 2], R[2, 2]  # n_h = R_o e3, J^ν_h = [0, −S(n_h)]
    Ppp = Pc[:6, :6]
    reject = False
    reversed_ = False
    if have_nm:
        # orthonormal basis (b1, b2 = n × b1) of the tangent plane of the predicted normal
        if abs(nx) < 0.9:
            b1x, b1y, b1z = 1.0 - nx * nx, -nx * ny, -nx * nz
        else:
            b1x, b1y, b1z = -ny * nx, 1.0 - ny * ny, -ny * nz
        ib = 1.0 / math.sqrt(b1x * b1x + b1y * b1y + b1z * b1z)
        b1x, b1y, b1z = b1x * ib, b1y * ib, b1z * ib
        b2x, b2y, b2z = ny * b1z - nz * b1y, nz * b1x - nx * b1z, nx * b1y - ny * b1x
        e0 = b1x * mx + b1y * my + b1z * mz
        e1 = b2x * mx + b2y * my + b2z * mz
        Hn = np.zeros((2, 6))
        if sphere:
            for c in range(6):
                Hn[0, c] = b1x * Jh[0, c] + b1y * Jh[1, c] + b1z * Jh[2, c]
                Hn[1, c] = b2x * Jh[0, c] + b2y * Jh[1, c] + b2z * Jh[2, c]
        else:
            # plane: rows bᵢᵀ[0, −S(n)] = [0, b2ᵀ], [0, −b1ᵀ]
            Hn[0, 3], Hn[0, 4], Hn[0, 5] = b2x, b2y, b2z
            Hn[1, 3], Hn[1, 4], Hn[1, 5] = -b1x, -b1y, -b1z
        S = _mmt(_mm(Hn, Ppp), Hn)
        a00, a01, a11 = S[0, 0] + normal_var, S[0, 1], S[1, 1] + normal_var
        dd = (a11 * e0 * e0 - 2.0 * a01 * e0 * e1 + a00 * e1 * e1) / (a00 * a11 - a01 * a01)
        d2[i_nh] = dd
        if mx * nx + my * ny + mz * nz < cos_max:
            # against the prediction: the tangent residual (length sin α) may still pass the gate
            ist[i_nh] = REJECTED
            reversed_ = True
            reject = True
            have_nm = False  # nor is it a normal for the paper's δ_hq
        elif dd <= thr2 or not gate:
            for r in range(2):
                for c in range(nm):
                    H[m + r, c] = Hn[r, c] * isig_n if c < 6 else 0.0  # contact rows do not see the camera
            nu[m], nu[m + 1] = e0 * isig_n, e1 * isig_n
            m += 2
            ist[i_nh] = USED
        else:
            ist[i_nh] = REJECTED
            reject = True
    hc = np.empty(6)
    have_hc = True
    if not paper:
        # J^ν_c = n_hᵀ[−I, S(r)] = [−nᵀ, (n × r)ᵀ]; value r_s, prediction φ/‖∇φ‖
        hc[0], hc[1], hc[2] = -nx, -ny, -nz
        hc[3], hc[4], hc[5] = ny * rz - nz * ry, nz * rx - nx * rz, nx * ry - ny * rx
        if not sphere:
            g = nx * rx + ny * ry + nz * rz
        resid = tip - g
    elif have_nm:
        # [P] eq. 26 in screw form, predicted value n̂ᵀô + r_s, measured n_measᵀ p_q
        if sphere:
            for c in range(6):
                hc[c] = px * Jh[0, c] + py * Jh[1, c] + pz * Jh[2, c]
            hc[0] += nx
            hc[1] += ny
            hc[2] += nz
            hc[3] += ry * nz - rz * ny
            hc[4] += rz * nx - rx * nz
            hc[5] += rx * ny - ry * nx
        else:  # plane: [nᵀ, (n × o)ᵀ]
            hc[0], hc[1], hc[2] = nx, ny, nz
            hc[3], hc[4], hc[5] = ny * oz - nz * oy, nz * ox - nx * oz, nx * oy - ny * ox
        resid = (mx * px + my * py + mz * pz) - (nx * ox + ny * oy + nz * oz + tip)
    else:
        ist[i_c] = _NEEDS_NH
        have_hc = False
        resid = 0.0
    if have_hc:
        sc = contact_var
        for i in range(6):
            s = 0.0
            for k in range(6):
                s += Ppp[i, k] * hc[k]
            sc += hc[i] * s
        dd = resid * resid / sc
        d2[i_c] = dd
        if dd <= thr1 or not gate:
            for c in range(nm):
                H[m, c] = hc[c] * isig_c if c < 6 else 0.0
            nu[m] = resid * isig_c
            m += 1
            ist[i_c] = USED
        else:
            ist[i_c] = REJECTED
            reject = True
    return m, reject, reversed_


@_njit
def _cho_solve(S, B):
    """``S X = B`` for SPD ``S`` by Cholesky (LAPACK dposv's role), X in ``B``; False if S is not PD."""
    m = S.shape[0]
    L = np.zeros((m, m))
    for j in range(m):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    nc = B.shape[1]
    for i in range(m):
        for k in range(i):
            f = L[i, k]
            for c in range(nc):
                B[i, c] -= f * B[k, c]
        f = 1.0 / L[i, i]
        for c in range(nc):
            B[i, c] *= f
    for i in range(m - 1, -1, -1):
        for k in range(i + 1, m):
            f = L[k, i]
            for c in range(nc):
                B[i, c] -= f * B[k, c]
        f = 1.0 / L[i, i]
        for c in range(nc):
            B[i, c] *= f
    return True


@_njit
def _lu_solve(S, B):
    """``S X = B`` by LU with partial pivoting (np.linalg.solve's algorithm), S overwritten, X in ``B``."""
    m, nc = S.shape[0], B.shape[1]
    for k in range(m):
        piv, amax = k, abs(S[k, k])
        for r in range(k + 1, m):
            if abs(S[r, k]) > amax:
                piv, amax = r, abs(S[r, k])
        if piv != k:
            for c in range(m):
                S[k, c], S[piv, c] = S[piv, c], S[k, c]
            for c in range(nc):
                B[k, c], B[piv, c] = B[piv, c], B[k, c]
        for r in range(k + 1, m):
            f = S[r, k] / S[k, k]
            for c in range(k + 1, m):
                S[r, c] -= f * S[k, c]
            for c in range(nc):
                B[r, c] -= f * B[k, c]
    for k in range(m - 1, -1, -1):
        for c in range(nc):
            acc = B[k, c]
            for j in range(k + 1, m):
                acc -= S[k, j] * B[j, c]
            B[k, c] = acc / S[k, k]


@_njit
def _joint_update(x, Pc, Pn, b_t, R_b, H, nu, m, nb, geo):
    """ObjectPoseEKF._joint_update (and _chart_reset): Cholesky gain, Joseph form, injection. Returns the NIS."""
    n = Pc.shape[0]
    nm = 6 + nb
    Hm = H[:m]
    rhs = np.empty((m, n + 1))
    rhs[:, :n] = _mm(Hm, Pc[:nm])  # H P (H has no velocity columns)
    rhs[:, n] = nu[:m]
    S = _mmt(rhs[:, :nm], Hm)
    for i in range(m):
        S[i, i] += 1.0
    X = rhs.copy()
    if not _cho_solve(S, X):  # LU if S is not numerically PD
        X = rhs.copy()
        _lu_solve(S.copy(), X)
    K = np.empty((n, m))
    for i in range(m):
        for j in range(n):
            K[j, i] = X[i, j]
    nis = 0.0
    for i in range(m):
        nis += nu[i] * X[i, n]
    # Joseph form (I − K[H, 0]) P (I − K[H, 0])ᵀ + K Kᵀ; A's velocity columns stay the identity
    A = np.eye(n)
    A[:, :nm] -= _mm(K, Hm)
    T = _mmt(_mm(A, Pc), A) + _mmt(K, K)
    dx = np.zeros(n)
    for i in range(n):
        for k in range(m):
            dx[i] += K[i, k] * nu[k]
    if nb:
        # the covariance re-expressed at the corrected estimate (ObjectPoseEKF._chart_reset), at the old x, b
        G = np.eye(n)
        dR = np.empty((3, 3))
        ew, ex, ey, ez = _exp_quat(dx[3], dx[4], dx[5])
        _quat_rot(ew, ex, ey, ez, dR)
        G[0:3, 0:3] = dR
        G[3:6, 3:6] = dR
        G[6:9, 6:9] = dR
        if nb == 6:
            Rc = geo[_RC:_RC + 9].reshape((3, 3))
            Rct = _mm(Rc, R_b)
            dRct = _mm(dR, Rct)
            lx = x[0] - geo[_OC] - b_t[0]
            ly = x[1] - geo[_OC + 1] - b_t[1]
            lz = x[2] - geo[_OC + 2] - b_t[2]
            # ℓ⁺ − ΔR ℓ with ℓ⁺ = ℓ + δo − δb
            sx = lx + dx[0] - dx[6] - (dR[0, 0] * lx + dR[0, 1] * ly + dR[0, 2] * lz)
            sy = ly + dx[1] - dx[7] - (dR[1, 0] * lx + dR[1, 1] * ly + dR[1, 2] * lz)
            sz = lz + dx[2] - dx[8] - (dR[2, 0] * lx + dR[2, 1] * ly + dR[2, 2] * lz)
            Ss = np.array(((0.0, -sz, sy), (sz, 0.0, -sx), (-sy, sx, 0.0)))
            G[6:9, 9:12] = _mm(Ss, dRct)
            Rm = np.empty((3, 3))
            ew, ex, ey, ez = _exp_quat(-dx[9], -dx[10], -dx[11])
            _quat_rot(ew, ex, ey, ez, Rm)
            G[9:12, 9:12] = _mm(Rm, _mm(Rct.T, dRct))
        for i in range(n):
            for j in range(i, n):
                v = 0.5 * (T[i, j] + T[j, i])
                T[i, j] = v
                T[j, i] = v
        T = _mmt(_mm(G, T), G)
        for i in range(3):
            b_t[i] += dx[6 + i]
        if nb == 6:
            ew, ex, ey, ez = _exp_quat(dx[9], dx[10], dx[11])
            Rm = np.empty((3, 3))
            _quat_rot(ew, ex, ey, ez, Rm)
            R_b[:, :] = _mm(R_b, Rm)
        Pn[:, :] = T
    else:
        for i in range(n):
            for j in range(i, n):
                v = 0.5 * (T[i, j] + T[j, i])
                Pn[i, j] = v
                Pn[j, i] = v
    for i in range(3):
        x[i] += dx[i]
    for i in range(6):
        x[7 + i] += dx[nm + i]
    _rotate_quat(x, dx[3], dx[4], dx[5])
    return nis


@_njit
def ekf_step(x, P, Pn, b_t, R_b, uv, nh, pq, dt, mask, geo, ist, d2):
    """One step of ObjectPoseEKF on its arrays: predict over ``dt`` (none if dt < 0), then the update with the
    items of ``mask`` (HAS_POINTS, HAS_NH, HAS_PQ, UNDISTORTED). ``x``, ``b_t``, ``R_b`` in place, the new P in
    ``Pn``. ``ist`` (int64, N + 6): in ``ist[N + 3]`` the contact rows' enabled flag and in ``ist[N + 4]`` their
    rejection run (read and written); out the item codes (N points, n_h, contact), the rows of the update
    (``ist[N + 2]``) and whether n_h was reversed (``ist[N + 5]``). ``d2`` (N + 3): the items' d², the NIS."""
    n = P.shape[0]
    nm = n - 6
    nb = nm - 6
    nl = uv.shape[0]
    for i in range(nl + 2):
        ist[i] = 0
        d2[i] = np.nan
    if dt >= 0.0:
        Pc = np.empty((n, n))
        _predict(x, P, Pc, dt, nm, geo)
    else:
        Pc = P
    H = np.empty((2 * nl + 4, nm))
    nu = np.empty(2 * nl + 4)
    m = 0
    if mask & HAS_POINTS:
        m = _points(x, Pc, b_t, R_b, uv, (mask & UNDISTORTED) != 0, nb, geo, H, nu, ist, d2)
    has_nh = (mask & HAS_NH) != 0
    reversed_ = False
    if not mask & HAS_PQ:
        if has_nh:
            ist[nl] = _NO_TIP
        # no contact data: contact is lost, the rows are re-armed for the next contact
        ist[nl + 3] = 1
        ist[nl + 4] = 0
    elif ist[nl + 3] == 0:
        if has_nh:
            ist[nl] = _DISABLED
        ist[nl + 1] = _DISABLED
    elif not math.isfinite(pq[0] + pq[1] + pq[2]):
        if has_nh:
            ist[nl] = _INVALID
        ist[nl + 1] = _INVALID
    else:
        m, reject, reversed_ = _contact(x, Pc, nh, pq, has_nh, nb, geo, H, nu, m, ist, d2, nl)
        if reject:
            ist[nl + 4] += 1
            if ist[nl + 4] > geo[_OPT + 3]:
                ist[nl + 3] = 0
        elif ist[nl] == USED or ist[nl + 1] == USED:
            ist[nl + 4] = 0
    ist[nl + 2] = m
    ist[nl + 5] = reversed_
    d2[nl + 2] = 0.0
    if m:
        d2[nl + 2] = _joint_update(x, Pc, Pn, b_t, R_b, H, nu, m, nb, geo)
    else:
        Pn[:, :] = Pc


def warm_up(ekf) -> None:
    """Compile (or load from the cache) the kernel for the array types of ``ekf``'s step (one signature for
    every filter: the sizes are not part of it), on copies of its arrays, before a loop needs it."""
    n = ekf.P.shape[0]
    ekf_step(ekf.x.copy(), np.eye(n), np.empty((n, n)), np.zeros(3), np.eye(3), np.zeros((ekf.n_landmarks, 2)),
             np.zeros(3), np.zeros(3), -1.0, 0, ekf._geo, ekf._ist.copy(), ekf._d2.copy())


def load_kernel(compiled: bool | None = None) -> None:
    """Compile the kernel (or load it from numba's cache) through a filter of the study set-up, as a filter's
    construction would: for a process that must not pay it later (the estimation spare before its ``go``)."""
    from pbvic.objects import PAPER_LANDMARKS_O

    from .ekf import EKFConfig, ObjectPoseEKF
    from .study import study_camera
    from .surfaces import Plane

    ObjectPoseEKF(study_camera(), Plane(), PAPER_LANDMARKS_O, EKFConfig(camera_bias="pose"), compiled=compiled)


if __name__ == "__main__":  # deploy/setup.sh: compile and cache the kernel
    import time

    t0 = time.perf_counter()
    if AVAILABLE:
        load_kernel(compiled=True)
    print(f"pbvic.estimation.compiled: kernel {'ready' if AVAILABLE else 'not available (no numba)'} "
          f"in {time.perf_counter() - t0:.1f} s")
