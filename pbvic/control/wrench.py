"""F/T pre-processing at 1 kHz (MATH.md §3.1, §0.3) and contact detection with hysteresis.

``WrenchPipeline`` turns the raw sensor-frame wrench into ``h_e, m_e``: the force and moment of the
environment on the robot, in base axes, the moment taken about the compliant-frame origin (the tip):

1. sign (the device convention), bias removal (``tare()`` or ``set_bias``);
2. tool gravity compensation in the sensor frame: a tool of mass ``m`` with centre of gravity ``c_s`` adds
   ``f_g = m R_sᵀ g`` and ``m_g = c_s × f_g`` to the reading (g = [0, 0, −9.81] in base);
3. rotation to base ``h_e = R_s f_s``, ``m_e,s = R_s m_s``;
4. moment transport to the tip ``m_e = m_e,s + (p_s − p_tip) × h_e``;
5. first-order low-pass, exact discretisation ``α = 1 − exp(−2π f_c dt)`` (delay budget: MATH §6.4);
6. deadband on the force norm and on the moment norm (outputs below it are zero).

Sign (§0.3): the raw reading is the wrench the environment applies to the tool side of the sensor (the
``WrenchSample`` convention), so a tool pressed down on a table gives ``h_e`` pointing up. A device that
reports the opposite (the tool on the sensor) is handled with ``sensor_sign = −1``.

Non-finite samples are rejected and counted; the outputs keep their last good values. The per-tick work is
inline float math (3-vectors), which beats numpy call overhead at this size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pbvic.control.layouts import (CONTACT_SCALARS, CONTACT_SIZE, WRENCH_LAYOUT, WRENCH_PAR_SIZE, WRENCH_SCALARS,
                                   WRENCH_SIZE, BufferList, buffer_scalar)

__all__ = ["WrenchParams", "WrenchPipeline", "CompiledWrenchPipeline", "ContactDetector", "CompiledContactDetector"]


def _num(x, name, *, positive=False, nonneg=False) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {x!r}") from None
    if not math.isfinite(v) or (positive and v <= 0.0) or (nonneg and v < 0.0):
        kind = "positive" if positive else "non-negative" if nonneg else "finite"
        raise ValueError(f"{name}: expected a {kind} finite number, got {x!r}")
    return v


def _v3(x, name) -> tuple[float, float, float]:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite 3-vector, got {x!r}")
    return float(a[0]), float(a[1]), float(a[2])


@dataclass(frozen=True)
class WrenchParams:
    """Defaults: the shipped tool (``arm6.xml`` body ``tool``: 0.6 kg, CoG 7 cm along the sensor z)."""

    tool_mass: float = 0.6  # [kg]
    tool_com_s: tuple = (0.0, 0.0, 0.07)  # [m], sensor frame
    gravity: tuple = (0.0, 0.0, -9.81)  # [m/s²], base frame
    cutoff_hz: float = 100.0  # low-pass cutoff; 0 disables the filter
    dt: float = 0.001  # sample period [s]
    deadband_force: float = 0.05  # [N]
    deadband_moment: float = 0.005  # [N·m]
    sensor_sign: float = 1.0  # +1: reading = environment on the tool; −1: the opposite convention
    bias_force: tuple = (0.0, 0.0, 0.0)  # [N], sensor frame, subtracted after the sign
    bias_torque: tuple = (0.0, 0.0, 0.0)  # [N·m]

    def __post_init__(self):
        object.__setattr__(self, "tool_mass", _num(self.tool_mass, "tool_mass", nonneg=True))
        object.__setattr__(self, "cutoff_hz", _num(self.cutoff_hz, "cutoff_hz", nonneg=True))
        object.__setattr__(self, "dt", _num(self.dt, "dt", positive=True))
        object.__setattr__(self, "deadband_force", _num(self.deadband_force, "deadband_force", nonneg=True))
        object.__setattr__(self, "deadband_moment", _num(self.deadband_moment, "deadband_moment", nonneg=True))
        for n in ("tool_com_s", "gravity", "bias_force", "bias_torque"):
            object.__setattr__(self, n, _v3(getattr(self, n), n))
        if self.sensor_sign not in (1, -1, 1.0, -1.0):
            raise ValueError(f"sensor_sign: expected +1 or -1, got {self.sensor_sign!r}")
        object.__setattr__(self, "sensor_sign", float(self.sensor_sign))

    @property
    def alpha(self) -> float:
        return 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * self.dt) if self.cutoff_hz > 0.0 else 1.0


class WrenchPipeline:
    """Outputs (float lists, updated in place): ``h_e``, ``m_e`` (filtered, deadband, base, moment at tip),
    ``h_e_unfiltered``, ``m_e_unfiltered``; ``f_s_comp``, ``m_s_comp`` (compensated, sensor frame).
    Counters: ``accepted``, ``rejected_nonfinite``."""

    #: the packed state compiled readers take (the compiled pipeline's; the reference keeps lists, no buffer)
    buffer = None

    def __init__(self, params: WrenchParams | None = None):
        self.params = params if params is not None else WrenchParams()
        P = self.params
        self._alpha = P.alpha
        self._sign = P.sensor_sign
        self._m = P.tool_mass
        self._c = P.tool_com_s
        self._g = P.gravity
        self._db_f2 = P.deadband_force**2
        self._db_m2 = P.deadband_moment**2
        self.bias_force = list(P.bias_force)
        self.bias_torque = list(P.bias_torque)
        self.f_s_comp = [0.0, 0.0, 0.0]
        self.m_s_comp = [0.0, 0.0, 0.0]
        self.h_e_unfiltered = [0.0, 0.0, 0.0]
        self.m_e_unfiltered = [0.0, 0.0, 0.0]
        self._hf = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # filter state
        self.h_e = [0.0, 0.0, 0.0]
        self.m_e = [0.0, 0.0, 0.0]
        self.accepted = 0
        self.rejected_nonfinite = 0
        self._primed = False
        self._tare_left = 0  # readings still to average for a pending tare
        self._tare_n = 0
        self._tare_sum = [0.0] * 6

    # --- bias -----------------------------------------------------------------------------------------------
    def set_bias(self, force, torque) -> None:
        self.bias_force[:] = _v3(force, "bias force")
        self.bias_torque[:] = _v3(torque, "bias torque")

    def tare(self, samples: int = 1) -> None:
        """Take the compensated reading as additional bias (call with the tool at rest in free space).

        ``samples = 1`` uses the current reading; ``samples > 1`` averages the next ``samples`` readings
        (a single reading carries the sensor noise into the bias for good) and applies the mean then;
        ``tare_pending`` is true until it has."""
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ValueError(f"tare samples: expected an integer ≥ 1, got {samples!r}")
        if samples > 1:
            self._tare_left = samples
            self._tare_n = samples
            self._tare_sum = [0.0] * 6
            return
        if self.accepted == 0:
            raise ValueError("tare: no wrench sample accepted yet")
        self._apply_tare(self.f_s_comp + self.m_s_comp)

    @property
    def tare_pending(self) -> bool:
        return self._tare_left > 0

    def _apply_tare(self, w) -> None:
        for i in range(3):
            self.bias_force[i] += w[i]
            self.bias_torque[i] += w[3 + i]
            self.f_s_comp[i] = 0.0
            self.m_s_comp[i] = 0.0
        self._primed = False  # restart the filter from the next (now unbiased) sample

    def reset_filter(self) -> None:
        self._primed = False

    # --- per sample -----------------------------------------------------------------------------------------
    def step(self, force_s, torque_s, R_base_sensor, p_base_sensor, p_base_tip) -> bool:
        """Validated shapes; a non-finite value is rejected and counted (returns ``False``), never raised."""
        f = np.asarray(force_s, dtype=float)
        t = np.asarray(torque_s, dtype=float)
        R = np.asarray(R_base_sensor, dtype=float)
        ps = np.asarray(p_base_sensor, dtype=float)
        pt = np.asarray(p_base_tip, dtype=float)
        for a, shape, name in ((f, (3,), "force_s"), (t, (3,), "torque_s"), (R, (3, 3), "R_base_sensor"),
                               (ps, (3,), "p_base_sensor"), (pt, (3,), "p_base_tip")):
            if a.shape != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
        return self._step(f.tolist(), t.tolist(), R.tolist(), ps.tolist(), pt.tolist())

    def _step(self, f, t, R, ps, pt) -> bool:
        """Kernel: ``f, t, ps, pt`` 3 floats, ``R`` 3×3 nested rows (``ndarray.tolist()``)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        if not math.isfinite(f[0] + f[1] + f[2] + t[0] + t[1] + t[2] + r00 + r01 + r02 + r10 + r11 + r12 + r20
                             + r21 + r22 + ps[0] + ps[1] + ps[2] + pt[0] + pt[1] + pt[2]):
            self.rejected_nonfinite += 1
            return False
        s, bf, bt = self._sign, self.bias_force, self.bias_torque
        # tool weight in the sensor frame, f_g = m R_sᵀ g, m_g = c × f_g
        g0, g1, g2 = self._g
        m = self._m
        fg0 = m * (r00 * g0 + r10 * g1 + r20 * g2)
        fg1 = m * (r01 * g0 + r11 * g1 + r21 * g2)
        fg2 = m * (r02 * g0 + r12 * g1 + r22 * g2)
        c0, c1, c2 = self._c
        fs0 = s * f[0] - bf[0] - fg0
        fs1 = s * f[1] - bf[1] - fg1
        fs2 = s * f[2] - bf[2] - fg2
        ms0 = s * t[0] - bt[0] - (c1 * fg2 - c2 * fg1)
        ms1 = s * t[1] - bt[1] - (c2 * fg0 - c0 * fg2)
        ms2 = s * t[2] - bt[2] - (c0 * fg1 - c1 * fg0)
        fc, mc = self.f_s_comp, self.m_s_comp
        fc[0], fc[1], fc[2] = fs0, fs1, fs2
        mc[0], mc[1], mc[2] = ms0, ms1, ms2
        if self._tare_left:
            ts = self._tare_sum
            ts[0] += fs0
            ts[1] += fs1
            ts[2] += fs2
            ts[3] += ms0
            ts[4] += ms1
            ts[5] += ms2
            self._tare_left -= 1
            if not self._tare_left:
                n = self._tare_n
                self._apply_tare([v / n for v in ts])
                return self._step(f, t, R, ps, pt)  # this sample again, with the new bias
        # to base
        h0 = r00 * fs0 + r01 * fs1 + r02 * fs2
        h1 = r10 * fs0 + r11 * fs1 + r12 * fs2
        h2 = r20 * fs0 + r21 * fs1 + r22 * fs2
        a0 = r00 * ms0 + r01 * ms1 + r02 * ms2
        a1 = r10 * ms0 + r11 * ms1 + r12 * ms2
        a2 = r20 * ms0 + r21 * ms1 + r22 * ms2
        # about the tip: m_tip = m_s + (p_s − p_tip) × h_e
        d0, d1, d2 = ps[0] - pt[0], ps[1] - pt[1], ps[2] - pt[2]
        a0 += d1 * h2 - d2 * h1
        a1 += d2 * h0 - d0 * h2
        a2 += d0 * h1 - d1 * h0
        hu, mu = self.h_e_unfiltered, self.m_e_unfiltered
        hu[0], hu[1], hu[2] = h0, h1, h2
        mu[0], mu[1], mu[2] = a0, a1, a2
        y = self._hf
        if self._primed:
            al = self._alpha
            y[0] += al * (h0 - y[0])
            y[1] += al * (h1 - y[1])
            y[2] += al * (h2 - y[2])
            y[3] += al * (a0 - y[3])
            y[4] += al * (a1 - y[4])
            y[5] += al * (a2 - y[5])
        else:  # start the filter at the first sample: no start-up transient from zero
            y[0], y[1], y[2], y[3], y[4], y[5] = h0, h1, h2, a0, a1, a2
            self._primed = True
        he, me = self.h_e, self.m_e
        if y[0] * y[0] + y[1] * y[1] + y[2] * y[2] < self._db_f2:
            he[0] = he[1] = he[2] = 0.0
        else:
            he[0], he[1], he[2] = y[0], y[1], y[2]
        if y[3] * y[3] + y[4] * y[4] + y[5] * y[5] < self._db_m2:
            me[0] = me[1] = me[2] = 0.0
        else:
            me[0], me[1], me[2] = y[3], y[4], y[5]
        self.accepted += 1
        return True


def _buffer_vector(name: str, off: int, size: int) -> property:
    """A vector of the packed pipeline: read as its float list (refreshed), assigned into the buffer."""

    def get(self):
        return self._lists[name].refresh()

    def set_(self, value):
        self._w[off:off + size] = value

    return property(get, set_)


def _buffer_scalar(off: int, kind) -> property:
    def set_(self, value):
        self._w[off] = value

    return property(lambda self: kind(self._w[off]), set_)


class CompiledWrenchPipeline(WrenchPipeline):
    """:class:`WrenchPipeline` whose per-sample step is the compiled kernel (pbvic/control/compiled.py, tested
    against the reference bit for bit): its state and outputs live in one float64 array; the vectors read as
    float lists as the reference's do (refreshed on access), the tare and bias code is the reference's. The
    kernel is compiled (or loaded from its cache) here, before any loop runs."""

    def __init__(self, params: WrenchParams | None = None, state: np.ndarray | None = None,
                 par: np.ndarray | None = None):
        """``state, par``: float64 views to live in (the fused tick's arena), new arrays by default."""
        from pbvic.control import compiled

        self._w = np.zeros(WRENCH_SIZE) if state is None else state
        self._w[:] = 0.0
        self._lists = {name: BufferList(self._w[off:off + size]) for name, (off, size) in WRENCH_LAYOUT.items()}
        super().__init__(params)
        self._par = np.zeros(WRENCH_PAR_SIZE) if par is None else par
        self._par[:] = (self._sign, self._m, *self._c, *self._g, self._alpha, self._db_f2, self._db_m2)
        self._kernel = compiled.wrench_step_packed
        compiled.warm_up_tick()

    @property
    def buffer(self) -> np.ndarray:
        """The packed state (offsets: pbvic.control.layouts.WRENCH_LAYOUT), live: what compiled readers take."""
        return self._w

    def step(self, force_s, torque_s, R_base_sensor, p_base_sensor, p_base_tip) -> bool:
        f = np.asarray(force_s, dtype=float)
        t = np.asarray(torque_s, dtype=float)
        # the kernel's argument types: Pinocchio's rotation is column-major, every other array C
        R = np.asfortranarray(R_base_sensor, dtype=np.float64)
        ps = np.array(p_base_sensor, dtype=np.float64)
        pt = np.array(p_base_tip, dtype=np.float64)
        for a, shape, name in ((f, (3,), "force_s"), (t, (3,), "torque_s"), (R, (3, 3), "R_base_sensor"),
                               (ps, (3,), "p_base_sensor"), (pt, (3,), "p_base_tip")):
            if a.shape != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
        return self._step(f.tolist(), t.tolist(), R, ps, pt)

    def _step(self, f, t, R, ps, pt) -> bool:
        """Kernel: ``f, t`` 3 floats, ``R`` the column-major 3×3 float64 array (Pinocchio's), ``ps, pt`` float64
        arrays."""
        return self._kernel(self._par, self._w, (*f, *t), R, ps, pt)


for _name, (_off, _size) in WRENCH_LAYOUT.items():
    setattr(CompiledWrenchPipeline, _name, _buffer_vector(_name, _off, _size))
for _name, (_off, _kind) in WRENCH_SCALARS.items():
    setattr(CompiledWrenchPipeline, _name, _buffer_scalar(_off, _kind))


class ContactDetector:
    """Established contact: ``‖h_e‖ > f_on`` continuously for at least ``t_on`` to enter; ``‖h_e‖ < f_off``
    to leave (MATH §3.1 item 4). ``update(t, h_e)`` with ``t`` in seconds returns ``in_contact``."""

    def __init__(self, f_on: float = 10.0, f_off: float = 5.0, t_on: float = 0.05):
        self.f_on = _num(f_on, "f_on", positive=True)
        self.f_off = _num(f_off, "f_off", positive=True)
        self.t_on = _num(t_on, "t_on", nonneg=True)
        if not self.f_off < self.f_on:
            raise ValueError(f"f_off: expected f_off < f_on for hysteresis, got f_off={f_off}, f_on={f_on}")
        self._f_on2 = self.f_on**2
        self._f_off2 = self.f_off**2
        self.in_contact = False
        self._t_above = None  # time the force first exceeded f_on in the current run
        self.transitions = 0
        self.t_changed = None
        self.rejected = 0

    def reset(self) -> None:
        self.in_contact = False
        self._t_above = None

    def update(self, t: float, h_e) -> bool:
        """Non-finite ``t`` or ``h_e`` is rejected (counted in ``rejected``) and leaves the state unchanged."""
        n2 = h_e[0] * h_e[0] + h_e[1] * h_e[1] + h_e[2] * h_e[2]
        if n2 - n2 != 0.0 or t - t != 0.0:
            self.rejected += 1
            return self.in_contact
        if self.in_contact:
            if n2 < self._f_off2:
                self.in_contact = False
                self._t_above = None
                self.transitions += 1
                self.t_changed = t
        elif n2 > self._f_on2:
            if self._t_above is None:
                self._t_above = t
            if t - self._t_above >= self.t_on - 1e-9:  # tolerance: tick times are sums of floats
                self.in_contact = True
                self.transitions += 1
                self.t_changed = t
        else:
            self._t_above = None
        return self.in_contact


class CompiledContactDetector(ContactDetector):
    """:class:`ContactDetector` whose update is the compiled kernel (pbvic/control/compiled_tick.py, tested
    against the reference bit for bit): its state in one float64 array (``layouts.CONTACT_SCALARS``, then
    f_on², f_off², t_on), read and written through the reference's names."""

    def __init__(self, f_on: float = 10.0, f_off: float = 5.0, t_on: float = 0.05, state: np.ndarray | None = None):
        """``state``: a float64 view to live in (the fused tick's arena), a new array by default."""
        from pbvic.control import compiled_tick

        self._cb = np.zeros(CONTACT_SIZE) if state is None else state
        self._cb[:] = 0.0
        super().__init__(f_on, f_off, t_on)
        self._cb[5:8] = self._f_on2, self._f_off2, self.t_on
        self._kernel = compiled_tick.contact_update_packed
        compiled_tick.warm_up()

    def update(self, t: float, h_e) -> bool:
        return self._kernel(self._cb, t, h_e[0], h_e[1], h_e[2])


for _name, (_off, _kind) in CONTACT_SCALARS.items():
    setattr(CompiledContactDetector, _name, buffer_scalar("_cb", _off, _kind))
