"""The safety supervisor's common tick as one compiled kernel (numba).

Nearly every tick of a run is the same: no trip, the start guard released, fresh streams, finite samples,
the force and moment inside their limits, a good estimator verdict and a proposal that breaks no joint limit,
so the proposal goes through untouched. :func:`safety_step_packed` judges exactly that case over packed state
and commits it; any other tick (a limit reached, a clamp, a trip, a stale stream, the guard, a NaN) it leaves
untouched and returns ``FALLBACK``, and :class:`pbvic.control.safety.SafetySupervisor` runs its Python
reference on it. The kernel reproduces the reference's operations in their order, so the two are bit for bit
the same (tests/test_safety_compiled.py drives both through random runs with every kind of event).

The supervisor keeps its state in Python lists; while this path runs, the kernel's arrays own it
(``S``: float64, ``I``: int64, offsets below) and the supervisor moves it between the two when the path
changes (a few µs, only then).
"""

from __future__ import annotations

import numpy as np

from pbvic.control.compiled import AVAILABLE, njit_kernel
from pbvic.control.layouts import WRENCH_LAYOUT

__all__ = ["AVAILABLE", "N", "S_SIZE", "I_SIZE", "PASSED", "FALLBACK", "safety_step_packed", "warm_up",
           "T_SENT", "F2", "M2", "PEAK_F", "PEAK_M", "SENT", "V_PREV", "LO", "HI", "VMAX", "AMAX", "STEP_MAX",
           "FLIM2", "MLIM2", "ARM_MAX_AGE", "FT_MAX_AGE", "EST_MAX_AGE", "DT", "FUTURE_TOL", "ARM_OK_NS",
           "ARM_OK_SET", "FT_OK_NS", "FT_OK_SET", "HAS_SENT"]

N = 6  # joints
#: S (float64): the time of the last command sent (NaN: none), ‖h_e‖² and ‖m‖² of the last measured tick, the
#: peaks, the last command sent, the velocity of its step; then the parameters
T_SENT, F2, M2, PEAK_F, PEAK_M, SENT, V_PREV = 0, 1, 2, 3, 4, 5, 11
LO, HI, VMAX, AMAX = 17, 23, 29, 35
STEP_MAX, FLIM2, MLIM2, ARM_MAX_AGE, FT_MAX_AGE, EST_MAX_AGE, DT, FUTURE_TOL = 41, 42, 43, 44, 45, 46, 47, 48
S_SIZE = 49
#: I (int64): the newest valid arm and F/T stamps (and whether there is one), whether a command was sent
ARM_OK_NS, ARM_OK_SET, FT_OK_NS, FT_OK_SET, HAS_SENT = 0, 1, 2, 3, 4
I_SIZE = 5
#: where the wrench pipeline's buffer holds the sensor moment and the raw h_e (the status's m_sensor, h_e_raw)
_M_S, _H_RAW = WRENCH_LAYOUT["m_s_comp"][0], WRENCH_LAYOUT["h_e_unfiltered"][0]

PASSED, FALLBACK = 0, 1


@njit_kernel
def safety_step_packed(S, I, q, f, tq, w, qc, now_ns, js_t_ns, ws_t_ns, est_t_ns, flags):
    """The common tick (``SafetySupervisor._step`` with ``state == "active"``, no trip, both samples' status OK,
    no controller fault, verdict OK): ``q`` the joint state's positions, ``f, tq`` the F/T sample's, ``w`` the
    wrench pipeline's buffer, ``qc`` the proposal; ``flags`` bit 0: the controller measured this tick, bit 1:
    an estimate is in use (``est_t_ns`` its stamp). PASSED: the proposal goes through, the state committed;
    FALLBACK: nothing read was good enough, nothing written."""
    if q.shape[0] != N or qc.shape[0] != N:
        return FALLBACK
    s = 0.0
    for i in range(N):
        s += q[i]
    if not np.isfinite(s):
        return FALLBACK
    if not np.isfinite(f[0] + f[1] + f[2]) or not np.isfinite(tq[0] + tq[1] + tq[2]):
        return FALLBACK
    measured = (flags & 1) != 0
    f2 = 0.0
    m2 = 0.0
    if measured:
        h0, h1, h2 = w[_H_RAW], w[_H_RAW + 1], w[_H_RAW + 2]
        m0, m1, mz = w[_M_S], w[_M_S + 1], w[_M_S + 2]
        f2 = h0 * h0 + h1 * h1 + h2 * h2
        m2 = m0 * m0 + m1 * m1 + mz * mz
        if not f2 <= S[FLIM2] or not m2 <= S[MLIM2]:
            return FALLBACK
    # the watchdogs, on the stamps this tick's samples refresh
    if (now_ns - js_t_ns) * 1e-9 > S[ARM_MAX_AGE] or (now_ns - ws_t_ns) * 1e-9 > S[FT_MAX_AGE]:
        return FALLBACK
    if flags & 2:
        age = (now_ns - est_t_ns) * 1e-9
        if not (-S[FUTURE_TOL] <= age <= S[EST_MAX_AGE]):
            return FALLBACK
    # the joint limits (SafetySupervisor._limit's first pass)
    s = 0.0
    for i in range(N):
        s += qc[i]
    if not np.isfinite(s) or I[HAS_SENT] == 0:
        return FALLBACK
    t = now_ns * 1e-9
    t_sent = S[T_SENT]
    dtc = t - t_sent if t_sent == t_sent else S[DT]
    if not dtc > 0.0:
        dtc = S[DT]
    step_max = S[STEP_MAX]
    inv = 1.0 / dtc
    for i in range(N):
        x = qc[i]
        dx = x - S[SENT + i]
        vi = dx * inv
        vm = S[VMAX + i]
        if (vi > vm or -vi > vm or abs(vi - S[V_PREV + i]) > S[AMAX + i] * dtc or x < S[LO + i] or x > S[HI + i]
                or abs(dx) > step_max):
            return FALLBACK
    # passed: commit
    for i in range(N):
        x = qc[i]
        S[V_PREV + i] = (x - S[SENT + i]) * inv
        S[SENT + i] = x
    S[T_SENT] = t
    I[ARM_OK_NS] = js_t_ns
    I[ARM_OK_SET] = 1
    I[FT_OK_NS] = ws_t_ns
    I[FT_OK_SET] = 1
    if measured:
        if f2 > S[PEAK_F] * S[PEAK_F]:
            S[PEAK_F] = np.sqrt(f2)
        if m2 > S[PEAK_M] * S[PEAK_M]:
            S[PEAK_M] = np.sqrt(m2)
        S[F2] = f2
        S[M2] = m2
    return PASSED


_warmed = False


def warm_up() -> None:
    """Compile (or load from the cache) the kernel for the tick's types: read-only samples and proposal (a
    writeable array converts to that signature), then no other: any other type is refused (TypeError, the
    supervisor runs the reference) instead of compiling in a running loop."""
    global _warmed
    if not AVAILABLE or _warmed:
        return
    ro = np.zeros(N)
    ro.setflags(write=False)
    w = np.zeros(15)
    w.setflags(write=False)
    safety_step_packed(np.zeros(S_SIZE), np.zeros(I_SIZE, dtype=np.int64), ro, ro[:3], ro[3:], w, ro, 0, 0, 0, 0, 3)
    safety_step_packed.disable_compile()
    _warmed = True


if __name__ == "__main__":  # deploy/setup.sh: compile and cache the kernel
    import time

    t0 = time.perf_counter()
    warm_up()
    print(f"pbvic.control.compiled_safety: kernel {'ready' if AVAILABLE else 'not available (no numba)'} "
          f"in {time.perf_counter() - t0:.1f} s")
