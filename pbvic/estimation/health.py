"""Health of the object estimate, judged step by step from the EKF's own reports (MATH §2.4, §5.4).

The estimation task feeds :meth:`EstimatorHealth.update` with every EKF step's
:class:`~pbvic.estimation.ekf.StepReport` and the pose covariance; the verdict
(:class:`~pbvic.types.EstimatorVerdict`, a small int) goes to the safety supervisor — directly in lockstep,
as a field of the estimate message between the real-time processes.

* ``FAILED``: the filter is not to be trusted —
  a non-finite or too large pose covariance (its largest position or orientation σ beyond the bound);
  the innovation statistics over the last ``window`` seconds: the accepted items' NIS per row above
  ``nis_max`` (a consistent filter gives about 1: the gate already cuts the tail, so a mean near the gate
  means the innovations are systematically too large), or more than ``rejected_max`` of the gated items
  rejected (the tracking or the contact model has been lost).
* ``DEGRADED``: fewer than ``min_landmarks`` (4) image points used for more than ``landmark_loss_time``:
  the 6-DOF pose is not observable from the image (MATH §2.4); the estimate rides on what is still trusted
  (the contact rows in contact, the prediction).
* ``OK`` otherwise (also before the first step).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from pbvic.types import EstimatorVerdict

__all__ = ["HealthParams", "EstimatorHealth"]


def _positive(v, name: str, *, integer: bool = False, at_most: float | None = None) -> None:
    ok = not isinstance(v, bool) and isinstance(v, int if integer else (int, float))
    if not ok or not math.isfinite(v) or v <= 0 or (at_most is not None and v > at_most):
        what = "a positive integer" if integer else "a positive finite number"
        raise ValueError(f"{name}: expected {what}{f' ≤ {at_most:g}' if at_most is not None else ''}, got {v!r}")


@dataclass(frozen=True)
class HealthParams:
    """Bounds of :class:`EstimatorHealth` (the ``estimator_*`` and ``landmark_loss_s`` keys of ``[safety]``)."""

    window: float = 1.0  #: [s] of steps the innovation statistics are taken over
    nis_max: float = 3.0  #: mean NIS per row of the accepted items over the window
    rejected_max: float = 0.5  #: share of the gated items rejected over the window
    min_rows: int = 20  #: rows in the window below which the NIS statistic is not judged (too few)
    position_std_max: float = 0.05  #: [m] largest σ of the pose covariance's position block
    orientation_std_max: float = math.radians(10.0)  #: [rad] largest σ of its orientation block
    min_landmarks: int = 4  #: image points the 6-DOF pose needs (MATH §2.4)
    landmark_loss_time: float = 1.0  #: [s] with fewer points before the verdict is DEGRADED

    def __post_init__(self):
        for name in ("window", "nis_max", "position_std_max", "orientation_std_max", "landmark_loss_time"):
            _positive(getattr(self, name), name)
        _positive(self.rejected_max, "rejected_max", at_most=1.0)
        _positive(self.min_rows, "min_rows", integer=True)
        _positive(self.min_landmarks, "min_landmarks", integer=True, at_most=8)


class EstimatorHealth:
    """Verdict on the estimate after each EKF step; ``reason`` says why it is not OK."""

    def __init__(self, params: HealthParams | None = None):
        self.params = params if params is not None else HealthParams()
        self.verdict = EstimatorVerdict.OK
        self.reason = ""
        self.steps = 0
        #: steps per verdict, and the worst verdict seen with its first reason (for the summary)
        self.counts = {v.name: 0 for v in EstimatorVerdict}
        self.worst = EstimatorVerdict.OK
        self.worst_reason = ""
        self.nis_per_row = float("nan")  # of the last window
        self.rejected_share = float("nan")
        self.position_std = float("nan")
        self.orientation_std = float("nan")
        self._win: deque = deque()  # (t, nis, dof, gated, rejected) of the steps in the window
        self._sums = [0.0, 0, 0, 0]
        self._t_landmarks = None  # last time enough landmarks were used (None: no step yet)

    def reset(self) -> None:
        """Forget the history (a re-initialised filter)."""
        self.__init__(self.params)

    def update(self, t: float, report, pose_covariance=None) -> EstimatorVerdict:
        """Take one EKF step at time ``t`` [s]: its report (``nis``, ``dof``, ``d2``, ``rejected``,
        ``n_points``) and the 6×6 pose covariance (``[δo, δθ]``, None: not judged)."""
        p = self.params
        self.steps += 1
        win, s = self._win, self._sums
        gated, rejected = len(report.d2), len(report.rejected)
        win.append((t, float(report.nis), int(report.dof), gated, rejected))
        s[0] += float(report.nis)
        s[1] += int(report.dof)
        s[2] += gated
        s[3] += rejected
        while win and win[0][0] < t - p.window:
            _, a, b, c, d = win.popleft()
            s[0] -= a
            s[1] -= b
            s[2] -= c
            s[3] -= d
        if report.n_points >= p.min_landmarks or self._t_landmarks is None:
            self._t_landmarks = t
        self.nis_per_row = s[0] / s[1] if s[1] else float("nan")
        self.rejected_share = s[3] / s[2] if s[2] else float("nan")
        verdict, reason = EstimatorVerdict.OK, ""
        if pose_covariance is not None:
            P = np.asarray(pose_covariance, dtype=float)
            if P.shape[0] < 6 or not np.all(np.isfinite(P[:6, :6])):
                verdict, reason = EstimatorVerdict.FAILED, "pose covariance is not finite"
            else:
                self.position_std = math.sqrt(max(float(np.linalg.eigvalsh(P[:3, :3])[-1]), 0.0))
                self.orientation_std = math.sqrt(max(float(np.linalg.eigvalsh(P[3:6, 3:6])[-1]), 0.0))
                if self.position_std > p.position_std_max:
                    verdict, reason = EstimatorVerdict.FAILED, (
                        f"position σ {self.position_std * 1e3:.1f} mm > {p.position_std_max * 1e3:g} mm")
                elif self.orientation_std > p.orientation_std_max:
                    verdict, reason = EstimatorVerdict.FAILED, (
                        f"orientation σ {math.degrees(self.orientation_std):.2f}° > "
                        f"{math.degrees(p.orientation_std_max):g}°")
        if verdict is EstimatorVerdict.OK:
            if s[1] >= p.min_rows and self.nis_per_row > p.nis_max:
                verdict, reason = EstimatorVerdict.FAILED, (
                    f"NIS {self.nis_per_row:.2f} per row over {p.window:g} s > {p.nis_max:g}")
            elif s[2] and self.rejected_share > p.rejected_max:
                verdict, reason = EstimatorVerdict.FAILED, (
                    f"{self.rejected_share:.0%} of the items rejected over {p.window:g} s > {p.rejected_max:.0%}")
            elif t - self._t_landmarks > p.landmark_loss_time:
                verdict, reason = EstimatorVerdict.DEGRADED, (
                    f"fewer than {p.min_landmarks} landmarks for {t - self._t_landmarks:.2f} s "
                    f"(> {p.landmark_loss_time:g} s)")
        self.verdict, self.reason = verdict, reason
        self.counts[verdict.name] += 1
        if verdict > self.worst:
            self.worst, self.worst_reason = verdict, reason
        return verdict

    def snapshot(self) -> dict:
        """The summary's view (plain values)."""
        return {"verdict": self.verdict.name, "reason": self.reason, "worst": self.worst.name,
                "worst_reason": self.worst_reason, "steps_by_verdict": dict(self.counts),
                "nis_per_row": self.nis_per_row, "rejected_share": self.rejected_share}
