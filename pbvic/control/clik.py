"""Closed-loop inverse kinematics with damped least squares and variable damping (MATH.md §7).

    e_P = p_r − p_e(q_c) ,   e_O = vec(Q_r ⊗ Q_e*)   (Q_r in the hemisphere of Q_e)
    v   = [ṗ_r + K_P e_P ; ω_r + K_O e_O]
    q̇   = J_sᵀ (J_s J_sᵀ + λ² I)⁻¹ v_s ,   λ² = (1 − (σ_min/ε_s)²) λ²_max if σ_min < ε_s else 0
    q_c ← clamp(q_c + T clamp(q̇))

``J_s`` and ``v_s`` are J (tip, LOCAL_WORLD_ALIGNED) and v with the angular rows multiplied by a
characteristic length ``ℓ`` (0.3 m), so that σ_min mixes consistent units (m/rad); with λ = 0 the result
is the same as J⁻¹v.

σ_min is the expensive part, and an SVD per tick is not affordable. J is square (6×6), so with λ = 0
``q̇ = J⁻¹ v`` (the scaling cancels). Each tick solves ``J X = [v | S⁻¹]`` by one LU (LAPACK ``dgesv``),
``S = diag(1,1,1,ℓ,ℓ,ℓ)``: the first column is q̇, the others are ``J_s⁻¹``. Because
``‖J_s⁻¹‖_F² = Σ 1/σ_i² ≤ 6/σ_min²``, the bound ``σ_min² ≥ 1/‖J_s⁻¹‖_F²`` is within a factor √6 in σ.
When that bound already exceeds ``ε_s²`` no damping is needed and nothing else is computed. Otherwise (or if
the LU is singular) the eigenvalues of ``J_s J_sᵀ`` are computed (``dsyev``) and, if σ_min < ε_s, the damped
system ``(J_s J_sᵀ + λ²I) y = v_s`` is solved by Cholesky (``dposv``), ``q̇ = J_sᵀ y``.

Joint rates are limited by scaling the whole q̇ (keeps the Cartesian direction), joint positions by
clipping to the model's limits (minus a margin). Since one step moves a joint by at most ``dq_max·T``, the
position check is skipped for as many steps as the smallest slack measured at the last check allows.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from pbvic.kinematics import Kinematics
from pbvic.spatial import rot_to_quat_floats

__all__ = ["ClikParams", "Clik", "CompiledClik", "make_clik"]

_dposv = lapack.dposv
_dsyev = lapack.dsyev
_dgesv = lapack.dgesv
_NAN = float("nan")
_mul = operator.mul  # C-level callables: map() over them beats a Python loop
_sub = operator.sub


def _num(x, name, *, positive=True, nonneg=False):
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {x!r}") from None
    if not math.isfinite(v) or (positive and not nonneg and v <= 0.0) or (nonneg and v < 0.0):
        raise ValueError(f"{name}: expected a {'non-negative' if nonneg else 'positive'} finite number, got {x!r}")
    return v


@dataclass(frozen=True)
class ClikParams:
    K_P: float = 500.0  # [1/s]
    K_O: float = 1000.0  # [1/s]; e_O ≈ ½ rotation vector, so the loop gain is K_O/2 (MATH §7)
    eps_s: float = 0.05  # σ_min threshold of the scaled Jacobian [m/rad]
    lambda_max: float = 0.05  # [m/rad]
    char_length: float = 0.3  # ℓ [m]
    dt: float = 0.001  # [s]
    dq_max: object = 3.0  # joint-rate limit [rad/s], scalar or per joint (the model has no velocity limits)
    limit_margin: float = 0.0  # [rad] kept from the model's position limits

    def __post_init__(self):
        for n in ("K_P", "K_O", "eps_s", "char_length", "dt"):
            object.__setattr__(self, n, _num(getattr(self, n), n))
        object.__setattr__(self, "lambda_max", _num(self.lambda_max, "lambda_max", nonneg=True))
        object.__setattr__(self, "limit_margin", _num(self.limit_margin, "limit_margin", nonneg=True))
        d = np.asarray(self.dq_max, dtype=float)
        if d.ndim > 1 or d.size == 0 or not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise ValueError(f"dq_max: expected a positive finite scalar or vector, got {self.dq_max!r}")
        if self.dt * self.K_P >= 2.0 or self.dt * self.K_O / 2.0 >= 2.0:
            raise ValueError(f"K_P, K_O: discrete stability needs dt·K_P < 2 and dt·K_O/2 < 2 (MATH §7), "
                             f"got dt={self.dt}, K_P={self.K_P}, K_O={self.K_O}")


class Clik:
    """CLIK integrator; state ``q_c`` (the joint set-point). Diagnostics of the last step:
    ``sigma_min`` (NaN when the cheap bound made it unnecessary), ``lambda2``, ``e_P``, ``e_O``
    (float tuples), ``dq``; counters ``rate_limited``, ``pos_limited``, ``eig_evals``, ``steps``.
    Change ``q_c`` only through :meth:`reset` (a float mirror of it is kept for the clamping)."""

    def __init__(self, kin: Kinematics, params: ClikParams | None = None, q0=None):
        self.kin = kin
        self.params = params if params is not None else ClikParams()
        P = self.params
        n = kin.nv
        if n != 6:
            raise ValueError(f"Clik: needs a 6-joint arm (square 6×n DLS), got n={n}")
        dq = np.broadcast_to(np.asarray(P.dq_max, dtype=float), (n,)).astype(float)
        self._dq_max_inv_l = (1.0 / dq).tolist()
        self._dq_uniform = float(dq[0]) if np.all(dq == dq[0]) else None
        self._step_max = float(dq.max()) * P.dt  # largest joint move in one step [rad]
        self._skip = 0  # steps before the next joint-limit check
        self.q_lo = kin.q_min + P.limit_margin
        self.q_hi = kin.q_max - P.limit_margin
        self._lo_l = self.q_lo.tolist()
        self._hi_l = self.q_hi.tolist()
        if np.any(self.q_lo >= self.q_hi):
            raise ValueError("limit_margin: leaves no room inside the joint limits")
        ell = P.char_length
        self._row_scale = np.array([1.0, 1.0, 1.0, ell, ell, ell]).reshape(6, 1)
        self._Js = np.zeros((6, n))
        self._A = np.zeros((6, 6))
        self._v = np.zeros(6)
        self._dq_l = [0.0] * n
        self._B = np.zeros((6, 7), order="F")
        self._B[:, 1:] = np.diag([1.0, 1.0, 1.0, 1.0 / ell, 1.0 / ell, 1.0 / ell])
        self._B0 = self._B[:, 0]
        self._kp, self._ko, self._dt = P.K_P, P.K_O, P.dt
        self._eps2 = P.eps_s * P.eps_s
        self._lmax2 = P.lambda_max * P.lambda_max
        self._init_state(n, dq)
        if q0 is not None:
            self.reset(q0)

    def _init_state(self, n: int, dq: np.ndarray) -> None:
        """The integrator's state and the last step's diagnostics (the compiled CLIK keeps them in its buffers)."""
        self.q_c = np.zeros(n)
        self._q_l = [0.0] * n  # float mirror of q_c for the per-joint clamping
        self.sigma_min = float("nan")
        self.lambda2 = 0.0
        self.e_P = (0.0, 0.0, 0.0)  # position error of the last step (tuple, rebound each step)
        self.e_O = (0.0, 0.0, 0.0)
        self.rate_limited = 0
        self.pos_limited = 0
        self.eig_evals = 0
        self.steps = 0

    def q_finite(self) -> bool:
        """Whether the joint set-point is finite (after a step on non-finite input it is not)."""
        return math.isfinite(sum(self._q_l))

    def reset(self, q0) -> None:
        q0 = self.kin.check_q(q0, "q0")
        np.clip(q0, self.q_lo, self.q_hi, out=self.q_c)
        self._q_l = self.q_c.tolist()
        self._dq_l = [0.0] * self.kin.nv
        self._skip = 0

    # --- validated entry ------------------------------------------------------------------------------------
    def step(self, p_r, q_r, v_r, w_r) -> np.ndarray:
        """One CLIK step toward ``p_r, q_r`` ([w,x,y,z]) with feed-forward ``v_r, w_r``; returns a copy of q_c."""
        self._step(*(a.tolist() for a in _checked_reference(p_r, q_r, v_r, w_r)))
        return self.q_c.copy()

    # --- kernel ---------------------------------------------------------------------------------------------
    @property
    def dq(self) -> np.ndarray:
        """Joint rate of the last step (after the rate limit)."""
        return np.array(self._dq_l)

    def _step(self, p_r, q_r, v_r, w_r) -> bool:
        """The unchecked step; returns :meth:`q_finite` (the tick's check, without a call of its own)."""
        kin = self.kin
        J = kin.update_tip_jacobian(self.q_c)
        pe0, pe1, pe2 = kin.p_tip.tolist()
        ew, ex, ey, ez = rot_to_quat_floats(kin.R_tip.tolist())
        rw, rx, ry, rz = q_r
        if rw * ew + rx * ex + ry * ey + rz * ez < 0.0:
            rw, rx, ry, rz = -rw, -rx, -ry, -rz
        # e_O = η_e ε_r − η_r ε_e − ε_r × ε_e  (sign of Q_e irrelevant: the hemisphere flip above)
        eo0 = ew * rx - rw * ex - (ry * ez - rz * ey)
        eo1 = ew * ry - rw * ey - (rz * ex - rx * ez)
        eo2 = ew * rz - rw * ez - (rx * ey - ry * ex)
        ep0, ep1, ep2 = p_r[0] - pe0, p_r[1] - pe1, p_r[2] - pe2
        self.e_P = (ep0, ep1, ep2)
        self.e_O = (eo0, eo1, eo2)
        kp, ko = self._kp, self._ko
        v = (
            v_r[0] + kp * ep0,
            v_r[1] + kp * ep1,
            v_r[2] + kp * ep2,
            w_r[0] + ko * eo0,
            w_r[1] + ko * eo1,
            w_r[2] + ko * eo2,
        )
        self._B0[:] = v  # column 0 of B (a view bound once)
        lam2 = 0.0
        self.sigma_min = _NAN
        _, _, X, info = _dgesv(J, self._B)
        if info == 0:
            xf = X.ravel("F")  # a view (X is Fortran-ordered): q̇, then the columns of J_s⁻¹
            qd = xf[:6].tolist()
            xs = xf[6:]
            # the bound 1/‖J_s⁻¹‖_F² does not prove σ_min ≥ ε_s: look closer
            need_eig = float(xs.dot(xs)) * self._eps2 > 1.0
        else:
            need_eig = True
        if need_eig:
            self.eig_evals += 1
            Js, A = self._Js, self._A
            np.multiply(J, self._row_scale, out=Js)
            np.dot(Js, Js.T, out=A)
            mu = max(float(_dsyev(A, compute_v=0)[0][0]), 0.0)
            self.sigma_min = math.sqrt(mu)
            if mu < self._eps2 or info != 0:
                lam2 = max((1.0 - mu / self._eps2) * self._lmax2, 1e-12)
                A.flat[::7] += lam2
                ell = self.params.char_length
                vs = self._v
                vs[:] = v
                vs[3:] *= ell
                _, y, info2 = _dposv(A, vs)
                if info2 != 0:  # A + λ²I is PD for finite input; anything else: do not move
                    self.lambda2 = lam2
                    return self.q_finite()
                qd = np.dot(Js.T, y).tolist()
        self.lambda2 = lam2
        # joint-rate limit by uniform scaling (keeps the Cartesian direction), then the position limits
        if self._dq_uniform is not None:
            dqm = self._dq_uniform
            hi_ = max(qd)
            lo_ = -min(qd)
            r = (hi_ if hi_ > lo_ else lo_) / dqm
        else:
            r = max(map(_mul, map(abs, qd), self._dq_max_inv_l))
        if r > 1.0:
            k = 1.0 / r
            qd = [k * a for a in qd]
            self.rate_limited += 1
        dt = self._dt
        q = [a + dt * b for a, b in zip(self._q_l, qd)]
        # Each step moves a joint by at most dq_max·dt, so after measuring the smallest slack to the limits
        # the next check can wait until that slack could be used up (exact, not a heuristic).
        self._skip -= 1
        if self._skip <= 0:
            lo, hi = self._lo_l, self._hi_l
            slack = min(min(map(_sub, q, lo)), min(map(_sub, hi, q)))
            if slack < 0.0:
                q = [lo[i] if a < lo[i] else hi[i] if a > hi[i] else a for i, a in enumerate(q)]
                self.pos_limited += 1
                slack = 0.0
            self._skip = int(slack / self._step_max)
        self._q_l = q
        self._dq_l = qd
        self.q_c[:] = q
        self.steps += 1
        return math.isfinite(sum(q))


class CompiledClik(Clik):
    """:class:`Clik` whose step is the compiled kernel (pbvic/control/compiled.py: FK and Jacobian of the
    chain, the same solve, limits and counters, tested against :class:`Clik` to 1e-12). ``q_c`` is a view into
    the kernel's buffers; the diagnostics are read from them. The kernels are compiled (or loaded from their
    cache) here, before any loop runs."""

    def __init__(self, kin: Kinematics, params: ClikParams | None = None, q0=None, *, chain=None, st=None, geo=None,
                 ist=None):
        """``st, geo``: the float64 views its buffers live in, ``ist`` the int64 one (the fused tick's arena; new
        arrays by default)."""
        from pbvic.control import compiled

        self._compiled = compiled
        self._chain = chain if chain is not None else compiled.chain_of(kin)
        self._views = st, geo, ist
        super().__init__(kin, params, q0)
        compiled.warm_up(self._chain)

    def _init_state(self, n: int, dq: np.ndarray) -> None:
        P = self.params
        b = self._buf = self._compiled.ClikBuffers(self._chain, *self._views)
        b.par[:] = (P.K_P, P.K_O, P.dt, self._eps2, self._lmax2, P.char_length,
                    self._dq_uniform if self._dq_uniform is not None else -1.0, self._step_max)
        b.dq_inv[:] = 1.0 / dq
        b.lo[:], b.hi[:] = self.q_lo, self.q_hi
        b.diag[0] = _NAN
        self.q_c = b.q_c
        self._kernel = self._compiled.clik_step_packed

    def reset(self, q0) -> None:
        super().reset(q0)
        b = self._buf
        b.ist[self._compiled.IST_SKIP] = 0
        b.dq[:] = 0.0

    def step(self, p_r, q_r, v_r, w_r) -> np.ndarray:
        self._step(*_checked_reference(p_r, q_r, v_r, w_r))
        return self.q_c.copy()

    def _step(self, p_r, q_r, v_r, w_r) -> bool:
        """The kernel on C-contiguous writeable float64 arrays (the compiled impedance's outputs): no conversion
        here, and another array type would compile another signature."""
        b = self._buf  # a failed damped system leaves q_c where it was, as the reference does
        return self._kernel(b.geo, b.st, b.ist, p_r, q_r, v_r, w_r)

    def q_finite(self) -> bool:
        return math.isfinite(self.q_c.sum())

    @property
    def dq(self) -> np.ndarray:
        return self._buf.dq.copy()

    sigma_min = property(lambda self: float(self._buf.diag[0]))
    lambda2 = property(lambda self: float(self._buf.diag[1]))
    e_P = property(lambda self: tuple(self._buf.diag[2:5].tolist()))
    e_O = property(lambda self: tuple(self._buf.diag[5:8].tolist()))
    rate_limited = property(lambda self: int(self._buf.counts[0]))
    pos_limited = property(lambda self: int(self._buf.counts[1]))
    eig_evals = property(lambda self: int(self._buf.counts[2]))
    steps = property(lambda self: int(self._buf.counts[3]))


def _checked_reference(p_r, q_r, v_r, w_r) -> list:
    """The validated step's arguments as new float64 arrays (finite, the right shapes, ``q_r`` unit)."""
    vals = []
    for x, n, name in ((p_r, 3, "p_r"), (q_r, 4, "q_r"), (v_r, 3, "v_r"), (w_r, 3, "w_r")):
        a = np.array(x, dtype=np.float64)
        if a.shape != (n,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: expected a finite vector of shape ({n},), got {x!r}")
        vals.append(a)
    nq = math.sqrt(sum(c * c for c in vals[1].tolist()))
    if abs(nq - 1.0) > 1e-6:
        raise ValueError(f"q_r: expected a unit quaternion, got norm {nq}")
    return vals


def make_clik(kin: Kinematics, params: ClikParams | None = None, q0=None, compiled: bool | None = None) -> Clik:
    """The CLIK of the tick: compiled where numba is installed and the arm is a chain its kernels cover (the
    reference otherwise); ``compiled`` True requires it, False asks for the reference. The environment
    variable ``PBVIC_COMPILED=0`` asks for the reference too (a comparison, a machine without a compiler)."""
    from pbvic.control import compiled as comp

    if not comp.wanted(compiled):
        return Clik(kin, params, q0)
    try:
        chain = comp.chain_of(kin)
    except ValueError:
        if compiled:
            raise
        return Clik(kin, params, q0)
    return CompiledClik(kin, params, q0, chain=chain)
