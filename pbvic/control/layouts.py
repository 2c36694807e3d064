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
