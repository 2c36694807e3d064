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
