"""The one percentile helper of pbvic: every statistic and bench figure over a set of samples goes through
:func:`percentiles`, so ``p50``/``p99``/``p999`` mean the same thing (numpy's linear interpolation between
order statistics) in every report.

The real-time loops do not keep their samples: :class:`pbvic.runtime.processes.scheduler.LoopStats` bins them in a
log histogram and reads its percentiles from there (a bound of the bin, not an interpolation).
"""

from __future__ import annotations

import numpy as np

__all__ = ["percentiles", "percentile_key"]


def percentile_key(p: float, prefix: str = "") -> str:
    """``50 → "p50"``, ``99.9 → "p999"``."""
    return f"{prefix}p{p:g}".replace(".", "")


def percentiles(samples, ps=(50, 99), *, scale: float = 1.0, prefix: str = "", with_max: bool = False,
                with_n: bool = True, digits: int | None = None) -> dict:
    """``{"p50": …, "p99": …}`` of ``samples`` times ``scale`` (the keys from :func:`percentile_key`, each with
    ``prefix``), with ``max`` and the count ``n`` when asked. Non-finite samples are left out; without a finite
    sample every figure is ``None`` (JSON has no NaN). ``digits``: rounded to that many decimals."""
    a = np.asarray(samples, dtype=float).ravel()
    a = a[np.isfinite(a)] * scale
    keys = [percentile_key(p, prefix) for p in ps]
    if with_max:
        keys.append(f"{prefix}max")
    if a.size == 0:
        out = dict.fromkeys(keys)
    else:
        values = [float(v) for v in np.percentile(a, list(ps))]
        if with_max:
            values.append(float(a.max()))
        if digits is not None:
            values = [round(v, digits) for v in values]
        out = dict(zip(keys, values))
    if with_n:
        out[f"{prefix}n"] = int(a.size)
    return out
