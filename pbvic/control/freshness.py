"""Whether a stamped value is fresh: the one rule every age check of an estimate uses (the controller, the
safety supervisor, the activation check and the task start).

An age is ``now − stamp``. A stamp in the future gives a negative age, which ``age < limit`` passes for
ever — a clock that jumped or a forged stamp would make an old estimate look new. So a value stamped more
than :data:`FUTURE_TOLERANCE_S` ahead is not fresh (it fails closed), and neither is a NaN age.
"""

from __future__ import annotations

__all__ = ["FUTURE_TOLERANCE_S", "is_fresh", "age_text"]

#: how far ahead of the judging clock a stamp may be [s]: an exposure is always in the past, so this covers
#: only the time base's uncertainty (the control link refuses the same lead at intake: FUTURE_TOLERANCE_NS)
FUTURE_TOLERANCE_S = 0.005


def is_fresh(age_s: float, max_age_s: float) -> bool:
    """``age_s`` within ``[−FUTURE_TOLERANCE_S, max_age_s]`` (NaN: not fresh)."""
    return -FUTURE_TOLERANCE_S <= age_s <= max_age_s


def age_text(age_s: float) -> str:
    """The age for a human: ``"0.734 s old"`` or ``"stamped 12.0 ms in the future"``."""
    if age_s < -FUTURE_TOLERANCE_S:
        return f"stamped {-age_s * 1e3:.1f} ms in the future"
    return f"{age_s:.3f} s old"
