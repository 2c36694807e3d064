"""The packed buffers of the compiled kernels (pbvic/control/compiled.py): offsets shared by the kernels and
the classes that wrap them, importable without numba, and :class:`BufferList`, the float list by which the
wrappers show them."""

import numpy as np

#: the impedance state (float64, ``compiled.impedance_step_packed``): e, ė, Q_rd, Δω, then the outputs p_r,
#: q_r, v_r, w_r (the CLIK's reference, in its order): name -> (offset, size)
IMP_LAYOUT = {"e": (0, 3), "de": (3, 3), "Q_rd": (6, 4), "dw": (10, 3), "p_r": (13, 3), "q_r": (16, 4),
              "v_r": (20, 3), "w_r": (23, 3)}
IMP_SIZE = 26

#: the wrench pipeline (float64, ``compiled.wrench_step_packed``): name -> (offset, size)
WRENCH_LAYOUT = {"bias_force": (0, 3), "bias_torque": (3, 3), "f_s_comp": (6, 3), "m_s_comp": (9, 3),
                 "h_e_unfiltered": (12, 3), "m_e_unfiltered": (15, 3), "_hf": (18, 6), "h_e": (24, 3),
                 "m_e": (27, 3), "_tare_sum": (30, 6)}
#: its scalars: the filter's primed flag, the pending tare's readings left and count, the two counters
WRENCH_SCALARS = {"_primed": (36, bool), "_tare_left": (37, int), "_tare_n": (38, int), "accepted": (39, int),
                  "rejected_nonfinite": (40, int)}
WRENCH_SIZE = 41
#: its parameters: sign, tool mass, CoG (3), gravity (3), α, deadband² of the force and of the moment
WRENCH_PAR_SIZE = 11


def buffer_scalar(buffer: str, off: int, kind) -> property:
    """A scalar at ``off`` of the float64 array attribute ``buffer`` as a property of ``kind`` (bool, int, float;
    a float's NaN reads as None, and None is stored as NaN: "not set" in a packed state)."""

    def get(self):
        v = getattr(self, buffer)[off]
        if kind is float:
            return None if v != v else float(v)
        return kind(v)

    def set_(self, value):
        getattr(self, buffer)[off] = np.nan if value is None else value

    return property(get, set_)


class BufferList(list):
    """A float list mirroring a view of a compiled kernel's buffer: refreshed when its owner hands it out,
    written through to the buffer on item assignment (``st.e[:] = ...`` reaches the kernel's state)."""

    __slots__ = ("_view",)

    def __init__(self, view: np.ndarray):
        super().__init__(view.tolist())
        self._view = view

    def refresh(self) -> "BufferList":
        list.__setitem__(self, slice(None), self._view.tolist())
        return self

    def __setitem__(self, i, v) -> None:
        list.__setitem__(self, i, v)
        self._view[:] = self


#: the task planner's state (float64, ``compiled_tick.planner_step_packed``): its vectors (name -> (offset,
#: size)), then its scalars (name -> (offset, kind)); the settle ring's block minima and maxima follow at
#: PLAN_RING (n_blk each). None (no estimate yet, no target reached) is NaN.
PLAN_VECTORS = {"raw_p": (0, 3), "raw_q": (3, 4), "_mid_p": (7, 3), "_mid_q": (10, 4), "filt_p": (14, 3),
                "filt_q": (17, 4), "_a": (21, 3), "_va": (24, 3), "_target": (27, 3), "_anchor_o": (30, 3),
                "p_d": (33, 3), "q_d": (36, 4), "v_d": (40, 3), "w_d": (43, 3), "_p0": (46, 3), "_q0": (49, 4),
                "_goto_phi": (53, 3), "_ff_v": (80, 3), "_ff_w": (83, 3), "_ff_dp": (86, 3), "_ff_dq": (89, 4)}
PLAN_SCALARS = {"s": (56, float), "_phase": (57, int), "_moving": (58, bool), "t_target": (59, float),
                "t_hold_start": (60, float), "hold_timeout": (61, bool), "filter_limited": (62, int),
                "rejected": (63, int), "_blk_i": (64, int), "_blk_count": (65, int), "_blk_filled": (66, int),
                "has_estimate": (67, bool), "started": (68, bool), "t0": (69, float), "t_goto": (70, float),
                "_ff_on": (79, bool)}
#: filt_q's version (bumped whenever the reference rebinds its tuple) and the one the path's anchor was taken
#: at: the reference re-expresses its path point when ``filt_q is not _anchor_q``
PLAN_QVER, PLAN_ANCHOR_QVER = 71, 72
#: the goto profile (``TrapezoidProfile``): present, a_c, t_c, t_f, v_peak, L
PLAN_GOTO = 73
PLAN_RING = 93
#: the planner's parameters: α, two-stage, the filter's step limit, dt, a_c, v_c, target_tol, settle_pp,
#: t_hold, t_wait_max, the approach profile's t_f, p_i_o (3), p_f_o (3), u (3), q_o_d (4), blocks' ticks, blocks
PLAN_PAR_SIZE = 26

#: the contact detector (float64, ``compiled_tick.contact_update_packed``): in_contact, the time the force first
#: exceeded f_on (NaN: not above), transitions, t_changed (NaN: never), rejected, then f_on², f_off², t_on
CONTACT_SCALARS = {"in_contact": (0, bool), "_t_above": (1, float), "transitions": (2, int), "t_changed": (3, float),
                   "rejected": (4, int)}
CONTACT_SIZE = 8

#: ``compiled_tick.tick_packed``'s results (bits 0–2 of the int it returns; bit 3 in contact, from bit 4 the
#: planner's phase): OK; nothing done (joints or wrench of the wrong length or not finite, as the reference's
#: input checks hold); the compliant frame or the set-point went non-finite (the reference latches its fault)
TICK_OK, TICK_JOINT_INVALID, TICK_WRENCH_NONFINITE = 0, 1, 2
TICK_IMPEDANCE_NONFINITE, TICK_CLIK_NONFINITE, TICK_WRENCH_INVALID = 3, 4, 5
#: (negative: not this tick's path, nothing read or written) the planner has not started: the reference
#: sequence starts it
TICK_NOT_STARTED = -2
