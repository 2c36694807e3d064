import numpy as np
import pytest

from pbvic.estimation.history import ControlHistory


def test_window_and_at_across_wrap():
    h = ControlHistory(capacity=50)
    for k in range(120):  # wraps twice
        h.append(k * 1_000_000, [k, 0, 0], [0, 0, 2 * k], in_contact=k >= 100)
    assert len(h) == 50
    s = h.window(104_000_000, 110_000_000)  # rows 105..110
    assert s.p_tip[0] == pytest.approx(np.mean(range(105, 111)))
    assert s.h_e[2] == pytest.approx(2 * np.mean(range(105, 111)))
    assert s.in_contact and s[4] == 6 and s.t_ns == 110_000_000
    assert not h.window(95_000_000, 105_000_000).in_contact  # a row before contact spoils the window
    assert h.at(110_500_000).p_tip[0] == 110
    assert h.at(1_000) is None  # older than anything kept
    assert h.window(200_000_000, 300_000_000) is None


def test_capacity_validated():
    with pytest.raises(ValueError, match="capacity"):
        ControlHistory(1)


@pytest.mark.parametrize("capacity", [2, 7, 50])
def test_extend_leaves_the_ring_as_appends_do(capacity):
    """extend (one batch of the control stream) against append row by row: the same ring, across wraps,
    with batches longer than the ring too."""
    rng = np.random.default_rng(3)
    a, b = ControlHistory(capacity), ControlHistory(capacity)
    k = 0
    for n in (1, 3, capacity - 1, capacity, capacity + 1, 2 * capacity + 3, 5, 1):
        n = max(n, 1)
        t = np.arange(k, k + n, dtype=np.int64) * 1_000_000
        p, h = rng.standard_normal((n, 3)), rng.standard_normal((n, 3))
        c = rng.random(n) < 0.5
        for i in range(n):
            a.append(int(t[i]), p[i], h[i], bool(c[i]))
        b.extend(t, p, h, c)
        k += n
        assert a._n == b._n and len(a) == len(b)
        for x, y in ((a._t, b._t), (a._p, b._p), (a._h, b._h), (a._c, b._c)):
            assert np.array_equal(x, y)
        wa, wb = a.window(-1, int(t[-1])), b.window(-1, int(t[-1]))
        assert wa[0] == wb[0] and wa[3:] == wb[3:]
        assert np.array_equal(wa[1], wb[1]) and np.array_equal(wa[2], wb[2])
