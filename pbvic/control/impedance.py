"""Position-based impedance with a compliant frame (MATH.md §6).

Translational part (§6.1), on ``e = p_d − p_r``::

    M_p ë + D_p ė + K_p e = h ,   h = −h_e   (h_e: environment on the robot, §0.3)

Rotational part (§6.2), geometrically consistent, in the compliant frame r, on ``Q_rd = {η, ε}`` of
``^rR_d = R_rᵀ R_d`` and ``Δω = R_rᵀ(ω_d − ω_r)``::

    M_o Δω̇ + D_o Δω + K'_o ε = ^r m ,   K'_o = 2 Eᵀ(η, ε) K_o ,   ^r m = R_rᵀ m ,  m = −m_e

Both are integrated with semi-implicit (symplectic) Euler: the velocity first, then the position with the
*new* velocity. Explicit Euler is unstable with the paper's parameters in stiff contact (§6.4). The
quaternion is propagated by a left product, ``Q ← normalise(Exp(T Δω) ⊗ Q)``, because ``Δω`` is the
angular velocity of d relative to r expressed in r (``d/dt ^rR_d = S(Δω) ^rR_d``).

``impedance_step`` is a plain step function with explicit state (``ImpedanceState``). The state holds plain
Python floats: on 3-vectors and quaternions inline float math is several times cheaper than numpy calls,
which dominate at 1 kHz. ``impedance_step_unchecked`` is the unchecked kernel the controller calls every tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbvic.control.layouts import IMP_LAYOUT, IMP_SIZE, BufferList
from pbvic.spatial import quat_to_rot_unchecked, rot_to_quat_unchecked

__all__ = [
    "ImpedanceParams",
    "PAPER_IMPEDANCE",
    "ImpedanceState",
    "PackedImpedanceState",
    "GainRamp",
    "impedance_step",
    "translational_energy",
    "rotational_energy",
    "rotational_stiffness_moment",
]


def _spd3(value, name: str) -> np.ndarray:
    """Scalar, 3-vector (diagonal) or 3×3 symmetric positive definite → 3×3 array, else ValueError."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = float(a) * np.eye(3)
    elif a.shape == (3,):
        a = np.diag(a)
    elif a.shape != (3, 3):
        raise ValueError(f"{name}: expected a scalar, a 3-vector (diagonal) or a 3×3 matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got {a.tolist()}")
    if np.abs(a - a.T).max() > 1e-9 * max(1.0, np.abs(a).max()):
        raise ValueError(f"{name}: expected a symmetric matrix, got {a.tolist()}")
    a = 0.5 * (a + a.T)
    w = np.linalg.eigvalsh(a)
    if w.min() <= 0.0:
        raise ValueError(f"{name}: expected a positive definite matrix, got eigenvalues {w.tolist()}")
    return a


def _flat(a: np.ndarray) -> tuple:
    return tuple(float(x) for x in a.ravel())


#: the paper's impedance (MATH.md §9): ``ImpedanceParams(**PAPER_IMPEDANCE)``
PAPER_IMPEDANCE = {"M_p": 40.0, "D_p": 26.3, "K_p": 1020.0, "M_o": 15.0, "D_o": 17.4, "K_o": 3.0}


@dataclass(frozen=True)
class ImpedanceParams:
    """Impedance matrices (scalar = isotropic, 3-vector = diagonal, or full 3×3 SPD).

    The defaults are pbvic's, and the only place they are defined (the scenario and deployment configs take
    theirs from here): the paper's values (MATH.md §9, :data:`PAPER_IMPEDANCE`) but ``D_p = 1000``. The
    paper's ``D_p = 26.3`` is very underdamped in stiff contact (ζ ≈ 0.01, unstable with ≥ 1 ms of extra
    loop delay, §6.4); 1000 damps the contact mode behind an industrial servo to ζ ≈ 0.4 (README, "The
    paper's damping").
    """

    M_p: object = 40.0
    D_p: object = 1000.0
    K_p: object = 1020.0
    M_o: object = 15.0
    D_o: object = 17.4
    K_o: object = 3.0
    # derived, flattened row-major gains for the float kernel
    _g: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        mats = {n: _spd3(getattr(self, n), n) for n in _NAMES}
        for n, a in mats.items():
            a.setflags(write=False)
            object.__setattr__(self, n, a)
        object.__setattr__(self, "_g", _gains(mats))

    def matrices(self) -> dict:
        """The six 3×3 matrices by name (read-only arrays)."""
        return {n: getattr(self, n) for n in _NAMES}


_NAMES = ("M_p", "D_p", "K_p", "M_o", "D_o", "K_o")


def _isotropic(mats: dict) -> bool:
    return all(np.array_equal(a, a[0, 0] * np.eye(3)) for a in mats.values())


def _gains(mats: dict) -> dict:
    """The kernel's flattened gains of the six matrices."""
    Mpi = np.linalg.inv(mats["M_p"])
    Moi = np.linalg.inv(mats["M_o"])
    return {
        # isotropic (all scalar multiples of I, the paper's case): the kernel takes a scalar fast path
        "iso": _isotropic(mats),
        "mpi": float(Mpi[0, 0]),
        "mpid": float((Mpi @ mats["D_p"])[0, 0]),
        "mpik": float((Mpi @ mats["K_p"])[0, 0]),
        "moi": float(Moi[0, 0]),
        "moid": float((Moi @ mats["D_o"])[0, 0]),
        "ko": float(mats["K_o"][0, 0]),
        "Mpi": _flat(Mpi),
        "MpiD": _flat(Mpi @ mats["D_p"]),
        "MpiK": _flat(Mpi @ mats["K_p"]),
        "Moi": _flat(Moi),
        "MoiD": _flat(Moi @ mats["D_o"]),
        "Ko": _flat(mats["K_o"]),
    }


class GainRamp:
    """Bumpless change of the impedance gains: the six matrices go linearly from ``start`` (a dict of 3×3
    arrays, the gains in force now) to ``target`` over ``ticks`` steps, written into the kernel's gain
    dict ``g`` in place before each step; the impedance state (``e``, ``ė``, ``Q_rd``, ``Δω``) is left
    alone, so the compliant frame moves continuously while its dynamics change. A convex combination of
    SPD matrices is SPD: every intermediate set is a valid impedance. The last step writes the target's
    own gains (the same floats as an impedance built with them). Isotropic start and target take a scalar
    path (a few float operations per tick); otherwise each tick inverts two 3×3 matrices."""

    __slots__ = ("g", "start", "target", "ticks", "k", "_iso", "_s0", "_s1")

    def __init__(self, g: dict, start: dict, target: ImpedanceParams, ticks: int):
        if not isinstance(target, ImpedanceParams):
            raise ValueError("target: expected an ImpedanceParams")
        if isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 1:
            raise ValueError(f"ticks: expected an integer ≥ 1, got {ticks!r}")
        self.g, self.target, self.ticks, self.k = g, target, ticks, 0
        self.start = {n: np.array(start[n], dtype=float) for n in _NAMES}
        tm = target.matrices()
        self._iso = _isotropic(self.start) and _isotropic(tm)
        self._s0 = [float(self.start[n][0, 0]) for n in _NAMES]
        self._s1 = [float(tm[n][0, 0]) for n in _NAMES]

    @property
    def done(self) -> bool:
        return self.k >= self.ticks

    @property
    def fraction(self) -> float:
        return min(1.0, self.k / self.ticks)

    def matrices(self) -> dict:
        """The matrices in force after the last step."""
        s, tm = self.fraction, self.target.matrices()
        return {n: self.start[n] + s * (tm[n] - self.start[n]) for n in _NAMES}

    def step(self) -> None:
        """Advance one tick and write the gains of the new fraction into ``g``."""
        if self.k >= self.ticks:
            return
        self.k += 1
        g = self.g
        if self.k == self.ticks:
            g.update(self.target._g)
            return
        s = self.k / self.ticks
        if self._iso:
            m, d, k, mo, do, ko = (a + s * (b - a) for a, b in zip(self._s0, self._s1))
            g["iso"] = True
            g["mpi"], g["mpid"], g["mpik"] = 1.0 / m, d / m, k / m
            g["moi"], g["moid"], g["ko"] = 1.0 / mo, do / mo, ko
        else:
            g.update(_gains(self.matrices()))


class ImpedanceState:
    """Explicit state of the impedance filter plus its last outputs (plain float lists, mutated in place).

    State: ``e = p_d − p_r``, ``de = ė``, ``Q_rd = [η, εx, εy, εz]`` (of ``R_rᵀ R_d``), ``dw = Δω``
    (in the compliant frame). Outputs: ``p_r, q_r ([w,x,y,z]), v_r, w_r`` in the base frame.
    """

    __slots__ = ("e", "de", "Q_rd", "dw", "p_r", "q_r", "v_r", "w_r")

    def __init__(self):
        self.e = [0.0, 0.0, 0.0]
        self.de = [0.0, 0.0, 0.0]
        self.Q_rd = [1.0, 0.0, 0.0, 0.0]
        self.dw = [0.0, 0.0, 0.0]
        self.p_r = [0.0, 0.0, 0.0]
        self.q_r = [1.0, 0.0, 0.0, 0.0]
        self.v_r = [0.0, 0.0, 0.0]
        self.w_r = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        """Back to the free-space equilibrium (``p_r = p_d``, ``R_r = R_d``)."""
        self.e[:] = (0.0, 0.0, 0.0)
        self.de[:] = (0.0, 0.0, 0.0)
        self.Q_rd[:] = (1.0, 0.0, 0.0, 0.0)
        self.dw[:] = (0.0, 0.0, 0.0)

    def R_r(self) -> np.ndarray:
        return quat_to_rot_unchecked(np.array(self.q_r))


class PackedImpedanceState(ImpedanceState):
    """:class:`ImpedanceState` in one float64 array ``buf`` for the compiled step (pbvic/control/compiled.py,
    tested against :func:`impedance_step_unchecked` to 1e-12). The vectors read as float lists as the
    reference's do (:class:`~pbvic.control.layouts.BufferList`, off the tick's path); ``outputs`` are the
    array views of ``p_r, q_r, v_r, w_r`` the compiled CLIK takes. ``gains``: the packed gains, loaded by
    :meth:`load_gains` whenever the gain dict changes."""

    __slots__ = ("buf", "gains", "outputs", "_lists", "_kernel")

    def __init__(self, buf: np.ndarray | None = None, gains: np.ndarray | None = None):
        """``buf, gains``: float64 views to live in (the fused tick's arena), new arrays by default."""
        from pbvic.control import compiled

        self.buf = np.zeros(IMP_SIZE) if buf is None else buf
        self.buf[:] = 0.0
        self.buf[IMP_LAYOUT["Q_rd"][0]] = self.buf[IMP_LAYOUT["q_r"][0]] = 1.0
        views = {name: self.buf[off:off + size] for name, (off, size) in IMP_LAYOUT.items()}
        self._lists = {name: BufferList(v) for name, v in views.items()}
        self.outputs = (views["p_r"], views["q_r"], views["v_r"], views["w_r"])
        self.gains = np.zeros(compiled.IMP_GAINS_SIZE) if gains is None else gains
        self._kernel = compiled.impedance_step_packed
        compiled.warm_up_tick()  # compiled (or loaded from the cache) here, before any loop runs

    e = property(lambda self: self._lists["e"].refresh())
    de = property(lambda self: self._lists["de"].refresh())
    Q_rd = property(lambda self: self._lists["Q_rd"].refresh())
    dw = property(lambda self: self._lists["dw"].refresh())
    p_r = property(lambda self: self._lists["p_r"].refresh())
    q_r = property(lambda self: self._lists["q_r"].refresh())
    v_r = property(lambda self: self._lists["v_r"].refresh())
    w_r = property(lambda self: self._lists["w_r"].refresh())

    def load_gains(self, g: dict, dt: float) -> None:
        from pbvic.control.compiled import pack_impedance_gains

        pack_impedance_gains(g, dt, self.gains)

    def step_unchecked(self, p_d, q_d, v_d, w_d, h_e, m_e) -> bool:
        """:func:`impedance_step_unchecked` with the loaded gains (the vectors: indexables of floats); returns
        whether the compliant frame ``p_r, q_r`` is finite."""
        return self._kernel(self.gains, self.buf, (*p_d, *q_d, *v_d, *w_d, *h_e, *m_e))


def _mv(A: tuple, x0: float, x1: float, x2: float) -> tuple[float, float, float]:
    return (
        A[0] * x0 + A[1] * x1 + A[2] * x2,
        A[3] * x0 + A[4] * x1 + A[5] * x2,
        A[6] * x0 + A[7] * x1 + A[8] * x2,
    )


def impedance_step_unchecked(st: ImpedanceState, g: dict, dt: float, p_d, q_d, v_d, w_d, h_e, m_e) -> None:
    """Unchecked kernel: every vector argument is an indexable of floats (list, tuple); ``q_d`` unit."""
    # --- translation (§6.1): velocity first, then position with the new velocity -----------------------
    e, de = st.e, st.de
    e0, e1, e2 = e
    d0, d1, d2 = de
    iso = g["iso"]
    if iso:
        mpi, mpid, mpik = g["mpi"], g["mpid"], g["mpik"]
        d0 += dt * (-mpi * h_e[0] - mpid * d0 - mpik * e0)
        d1 += dt * (-mpi * h_e[1] - mpid * d1 - mpik * e1)
        d2 += dt * (-mpi * h_e[2] - mpid * d2 - mpik * e2)
    else:
        a0, a1, a2 = _mv(g["Mpi"], -h_e[0], -h_e[1], -h_e[2])
        b0, b1, b2 = _mv(g["MpiD"], d0, d1, d2)
        c0, c1, c2 = _mv(g["MpiK"], e0, e1, e2)
        d0 += dt * (a0 - b0 - c0)
        d1 += dt * (a1 - b1 - c1)
        d2 += dt * (a2 - b2 - c2)
    e0 += dt * d0
    e1 += dt * d1
    e2 += dt * d2
    e[0], e[1], e[2] = e0, e1, e2
    de[0], de[1], de[2] = d0, d1, d2
    pr, vr = st.p_r, st.v_r
    pr[0], pr[1], pr[2] = p_d[0] - e0, p_d[1] - e1, p_d[2] - e2
    vr[0], vr[1], vr[2] = v_d[0] - d0, v_d[1] - d1, v_d[2] - d2

    # --- rotation (§6.2) ----------------------------------------------------------------------------------
    dw = st.dw
    n, x, y, z = st.Q_rd
    dw0, dw1, dw2 = dw
    qw, qx, qy, qz = q_d
    # Q_r = Q_d ⊗ Q_rd*  (R_r = R_d ^rR_dᵀ)
    rw = qw * n + qx * x + qy * y + qz * z
    rx = -qw * x + qx * n - qy * z + qz * y
    ry = -qw * y + qx * z + qy * n - qz * x
    rz = -qw * z - qx * y + qy * x + qz * n
    # ^r m = R_rᵀ (−m_e): rotate by the conjugate of Q_r (u = −r_vec)
    mx, my, mz = -m_e[0], -m_e[1], -m_e[2]
    ux, uy, uz = -rx, -ry, -rz
    tx = 2.0 * (uy * mz - uz * my)
    ty = 2.0 * (uz * mx - ux * mz)
    tz = 2.0 * (ux * my - uy * mx)
    rm0 = mx + rw * tx + (uy * tz - uz * ty)
    rm1 = my + rw * ty + (uz * tx - ux * tz)
    rm2 = mz + rw * tz + (ux * ty - uy * tx)
    # K'_o ε = 2 Eᵀ K_o ε = 2 (η k + ε × k),  k = K_o ε
    if iso:  # K'_o ε = 2 k η ε  (ε × ε = 0)
        k2n = 2.0 * g["ko"] * n
        moi, moid = g["moi"], g["moid"]
        dw0 += dt * (moi * (rm0 - k2n * x) - moid * dw0)
        dw1 += dt * (moi * (rm1 - k2n * y) - moid * dw1)
        dw2 += dt * (moi * (rm2 - k2n * z) - moid * dw2)
    else:
        k0, k1, k2 = _mv(g["Ko"], x, y, z)
        s0 = 2.0 * (n * k0 + (y * k2 - z * k1))
        s1 = 2.0 * (n * k1 + (z * k0 - x * k2))
        s2 = 2.0 * (n * k2 + (x * k1 - y * k0))
        a0, a1, a2 = _mv(g["Moi"], rm0 - s0, rm1 - s1, rm2 - s2)
        b0, b1, b2 = _mv(g["MoiD"], dw0, dw1, dw2)
        dw0 += dt * (a0 - b0)
        dw1 += dt * (a1 - b1)
        dw2 += dt * (a2 - b2)
    dw[0], dw[1], dw[2] = dw0, dw1, dw2
    # Q_rd ← normalise(Exp(T Δω) ⊗ Q_rd)
    px, py, pz = dt * dw0, dt * dw1, dt * dw2
    th = math.sqrt(px * px + py * py + pz * pz)
    if th < 1e-8:
        ew, s = 1.0 - th * th / 8.0, 0.5
    else:
        ew, s = math.cos(0.5 * th), math.sin(0.5 * th) / th
    ex, ey, ez = s * px, s * py, s * pz
    n2 = ew * n - ex * x - ey * y - ez * z
    x2 = ew * x + ex * n + ey * z - ez * y
    y2 = ew * y - ex * z + ey * n + ez * x
    z2 = ew * z + ex * y - ey * x + ez * n
    inv = 1.0 / math.sqrt(n2 * n2 + x2 * x2 + y2 * y2 + z2 * z2)
    n, x, y, z = n2 * inv, x2 * inv, y2 * inv, z2 * inv
    Q = st.Q_rd
    Q[0], Q[1], Q[2], Q[3] = n, x, y, z
    # outputs with the new state: Q_r = Q_d ⊗ Q_rd*,  ω_r = ω_d − R_r Δω
    rw = qw * n + qx * x + qy * y + qz * z
    rx = -qw * x + qx * n - qy * z + qz * y
    ry = -qw * y + qx * z + qy * n - qz * x
    rz = -qw * z - qx * y + qy * x + qz * n
    qr = st.q_r
    qr[0], qr[1], qr[2], qr[3] = rw, rx, ry, rz
    tx = 2.0 * (ry * dw2 - rz * dw1)
    ty = 2.0 * (rz * dw0 - rx * dw2)
    tz = 2.0 * (rx * dw1 - ry * dw0)
    wr = st.w_r
    wr[0] = w_d[0] - (dw0 + rw * tx + (ry * tz - rz * ty))
    wr[1] = w_d[1] - (dw1 + rw * ty + (rz * tx - rx * tz))
    wr[2] = w_d[2] - (dw2 + rw * tz + (rx * ty - ry * tx))


def _vec(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got {a.tolist()}")
    return a


def _orientation(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape == (3, 3):
        if not np.all(np.isfinite(a)) or np.abs(a.T @ a - np.eye(3)).max() > 1e-6 or np.linalg.det(a) < 0:
            raise ValueError(f"{name}: expected a finite proper rotation matrix")
        return rot_to_quat_unchecked(a)
    a = _vec(a, 4, name)
    nrm = math.sqrt(float(a @ a))
    if abs(nrm - 1.0) > 1e-6:
        raise ValueError(f"{name}: expected a unit quaternion [w,x,y,z], got norm {nrm}")
    return a if abs(nrm - 1.0) < 1e-15 else a / nrm  # keep a unit input bit-exact


def impedance_step(state: ImpedanceState, params: ImpedanceParams, dt: float, p_d, q_d, v_d, w_d, h_e, m_e):
    """One impedance step (validated). ``q_d`` is a unit quaternion [w,x,y,z] or a rotation matrix R_d.

    ``h_e, m_e``: force and moment of the environment on the robot, in base axes, the moment about the
    compliant-frame origin (the tip). Mutates ``state``; returns ``(p_r, q_r, v_r, w_r)`` as new arrays.
    """
    if not isinstance(params, ImpedanceParams):
        raise ValueError("params: expected an ImpedanceParams")
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt: expected a positive finite step, got {dt}")
    args = [
        _vec(p_d, 3, "p_d").tolist(),
        _orientation(q_d, "q_d").tolist(),
        _vec(v_d, 3, "v_d").tolist(),
        _vec(w_d, 3, "w_d").tolist(),
        _vec(h_e, 3, "h_e").tolist(),
        _vec(m_e, 3, "m_e").tolist(),
    ]
    impedance_step_unchecked(state, params._g, dt, *args)
    return np.array(state.p_r), np.array(state.q_r), np.array(state.v_r), np.array(state.w_r)


# --- diagnostics used by tests and telemetry ---------------------------------------------------------------


def translational_energy(state: ImpedanceState, params: ImpedanceParams) -> float:
    e, de = np.array(state.e), np.array(state.de)
    return 0.5 * float(de @ params.M_p @ de) + 0.5 * float(e @ params.K_p @ e)


def rotational_energy(state: ImpedanceState, params: ImpedanceParams) -> float:
    """``½ Δωᵀ M_o Δω + 2 εᵀ K_o ε``."""
    dw, eps = np.array(state.dw), np.array(state.Q_rd[1:])
    return 0.5 * float(dw @ params.M_o @ dw) + 2.0 * float(eps @ params.K_o @ eps)


def rotational_stiffness_moment(Q_rd, K_o) -> np.ndarray:
    """``K'_o ε = 2 Eᵀ(η, ε) K_o ε`` (compliant-frame axes)."""
    Q = np.asarray(Q_rd, dtype=float)
    eta, eps = Q[0], Q[1:]
    K = _spd3(K_o, "K_o")
    k = K @ eps
    return 2.0 * (eta * k + np.cross(eps, k))
