"""What the estimation task needs from the control stream: tip position, force and contact state in time.

The control task appends one row per tick (no allocation: a preallocated ring); the estimation task asks
for the sample at an image's exposure time or the mean over the camera interval (MATH §3.1 step 5, §5.1).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ControlHistory", "ContactSample"]


class ContactSample(tuple):
    """``(t_ns, p_tip, h_e, in_contact, n_rows)``: means over a window, or one row."""

    __slots__ = ()

    @property
    def t_ns(self) -> int:
        return self[0]

    @property
    def p_tip(self) -> np.ndarray:
        return self[1]

    @property
    def h_e(self) -> np.ndarray:
        return self[2]

    @property
    def in_contact(self) -> bool:
        return self[3]


class ControlHistory:
    def __init__(self, capacity: int = 2048):
        if capacity < 2:
            raise ValueError(f"ControlHistory capacity: expected at least 2, got {capacity}")
        self.capacity = capacity
        self._t = np.full(capacity, -1, dtype=np.int64)
        self._p = np.zeros((capacity, 3))
        self._h = np.zeros((capacity, 3))
        self._c = np.zeros(capacity, dtype=bool)
        self._n = 0  # rows written in total

    def append(self, t_ns: int, p_tip, h_e, in_contact: bool) -> None:
        i = self._n % self.capacity
        self._t[i] = t_ns
        self._p[i] = p_tip
        self._h[i] = h_e
        self._c[i] = in_contact
        self._n += 1

    def extend(self, t_ns, p_tip, h_e, in_contact) -> None:
        """Rows in order (``t_ns`` (n,), ``p_tip``/``h_e`` (n, 3), ``in_contact`` (n,)): the ring as ``append``
        of each leaves it, in at most two slice copies per column instead of n row copies."""
        n = len(t_ns)
        cap = self.capacity
        skip = n - cap if n > cap else 0  # rows this call itself overwrites
        m = n - skip
        i0 = (self._n + skip) % cap
        first = min(m, cap - i0)
        for dst, src in ((self._t, t_ns), (self._p, p_tip), (self._h, h_e), (self._c, in_contact)):
            dst[i0:i0 + first] = src[skip:skip + first]
            if m > first:
                dst[:m - first] = src[skip + first:]
        self._n += n

    def __len__(self) -> int:
        return min(self._n, self.capacity)

    def _ordered(self):
        n = len(self)
        if self._n <= self.capacity:
            idx = np.arange(n)
        else:
            start = self._n % self.capacity
            idx = (np.arange(n) + start) % self.capacity
        return idx

    def window(self, t0_ns: int, t1_ns: int) -> ContactSample | None:
        """Mean tip position and force over ``t0 < t ≤ t1``; in contact only if every row was.
        ``None`` if the window holds no row (the control stream was not running)."""
        idx = self._ordered()
        t = self._t[idx]
        sel = idx[(t > t0_ns) & (t <= t1_ns)]
        if sel.size == 0:
            return None
        return ContactSample(
            (int(self._t[sel[-1]]), self._p[sel].mean(axis=0), self._h[sel].mean(axis=0), bool(self._c[sel].all()), int(sel.size))
        )

    def at(self, t_ns: int) -> ContactSample | None:
        """The last row at or before ``t_ns``."""
        idx = self._ordered()
        t = self._t[idx]
        k = int(np.searchsorted(t, t_ns, side="right")) - 1
        if k < 0:
            return None
        i = idx[k]
        return ContactSample((int(self._t[i]), self._p[i].copy(), self._h[i].copy(), bool(self._c[i]), 1))
