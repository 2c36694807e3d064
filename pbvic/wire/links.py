"""What the control and the estimation task exchange, over any :class:`~pbvic.wire.bus.Bus`
(DESIGN.md data flow): the control stream's rows one way, the object estimate the other.

* :class:`ControlLink` (control side): a rows sink for :class:`~pbvic.runtime.stack.session.ControlSession` (one row per
  tick into a preallocated :class:`~pbvic.wire.messages.RowBatch`), sent as ``control/rows`` every
  ``batch_rows`` rows or when flushed; :meth:`ControlLink.take_estimate` returns the newest
  ``estimator/pose`` not taken yet, decoded, or ``None``. Given the clock the control side judges ages by
  (``clock``: the arm's, the robot PC's), an estimate stamped more than ``future_tolerance_ns`` ahead of it
  is rejected and counted (``future_rejected``), never taken: its age would read negative — fresh for ever —
  to the controller's and the safety supervisor's staleness checks (an estimator on another host without
  its time base, :mod:`pbvic.wire.timebase`).
* :class:`EstimationLink` (estimation side): :meth:`EstimationLink.pull_rows` appends what arrived to the
  estimator's own :class:`~pbvic.estimation.history.ControlHistory`; :meth:`EstimationLink.publish` sends an
  estimate (express, real-time priority).

The same links run the lockstep simulation on a :class:`~pbvic.wire.bus.MemoryBus` (synchronous: the
estimator sees every row up to the frame once the control side has flushed) and the real-time processes on
a :class:`~pbvic.wire.bus.ZenohBus`. A payload that does not decode is counted (``stats``), never raised.
"""

from __future__ import annotations

from pbvic.wire.bus import Bus
from pbvic.estimation.history import ControlHistory
from pbvic.wire.messages import ControlRows, DecodeStats, Estimate, RowBatch
from pbvic.types import EstimatorVerdict

__all__ = ["ROWS_KEY", "ESTIMATE_KEY", "FUTURE_TOLERANCE_NS", "ControlLink", "EstimationLink"]

ROWS_KEY = "control/rows"
ESTIMATE_KEY = "estimator/pose"
#: how far ahead of the control clock an estimate's stamp may be [ns]: an exposure is always in the past, so
#: this only covers the time base's uncertainty (≤ 2.5 ms, RTT/2 of its best round trip) and its drift
FUTURE_TOLERANCE_NS = 5_000_000


class ControlLink:
    def __init__(self, bus: Bus, batch_rows: int = 10, clock=None, future_tolerance_ns: int = FUTURE_TOLERANCE_NS):
        if not 1 <= batch_rows <= 256:
            raise ValueError(f"batch_rows: expected 1..256, got {batch_rows}")
        if future_tolerance_ns < 0:
            raise ValueError(f"future_tolerance_ns: expected >= 0, got {future_tolerance_ns}")
        self.batch_rows = batch_rows
        self._now_ns = clock.now_ns if clock is not None else None
        self.future_tolerance_ns = int(future_tolerance_ns)
        #: estimates rejected for a stamp ahead of the clock, and the largest lead seen [ns]
        self.future_rejected = 0
        self.max_future_lead_ns = 0
        self._batch = RowBatch(256)
        self._rows = bus.publisher(ROWS_KEY)
        self._estimate = bus.latest(ESTIMATE_KEY)
        self.stats = DecodeStats()
        self.estimates = 0
        #: the health verdict of the newest estimate taken (the safety supervisor acts on it)
        self.verdict = EstimatorVerdict.OK

    def append(self, t_ns: int, p_tip, h_e, in_contact: bool) -> None:
        """One row of the control stream (ControlSession's rows sink); sent when the batch is full."""
        b = self._batch
        b.append(t_ns, p_tip, h_e, in_contact)
        if len(b) >= self.batch_rows:
            self._rows.put(b.take(t_ns))

    def flush(self, t_ns: int) -> None:
        """Send the rows not sent yet (before an estimation step in lockstep; on stopping)."""
        payload = self._batch.take(t_ns)
        if payload is not None:
            self._rows.put(payload)

    @property
    def rows_dropped(self) -> int:
        """Rows the batch could not carry (non-finite, out of order, overflow)."""
        return self._batch.rejected + self._batch.overflow

    def take_estimate(self):
        """The newest estimate not taken yet as an ObjectEstimate, or ``None``; its health verdict is then
        in :attr:`verdict`."""
        payload = self._estimate.take()
        if payload is None:
            return None
        d = Estimate.decode(payload, self.stats)
        if not d.ok:
            return None
        if self._now_ns is not None:
            lead = d.value.t_ns - self._now_ns()
            if lead > self.future_tolerance_ns:
                self.future_rejected += 1
                self.max_future_lead_ns = max(self.max_future_lead_ns, lead)
                return None
        self.estimates += 1
        self.verdict = EstimatorVerdict(d.value.verdict)
        return d.value.to_object_estimate()


class EstimationLink:
    def __init__(self, bus: Bus, history: ControlHistory, capacity: int = 1024):
        self.history = history
        self._rows = bus.queue(ROWS_KEY, capacity)
        self._pub = bus.publisher(ESTIMATE_KEY, realtime=True, express=True)
        self.stats = DecodeStats()
        #: stamp of the newest row received (-1: none): a frame is complete once this reaches its exposure
        self.t_rows_ns = -1

    def pull_rows(self) -> int:
        """Append the rows that arrived to the history; returns how many batches were taken."""
        n = 0
        for _key, payload in self._rows.drain():
            d = ControlRows.decode(payload, self.stats)
            if d.ok:
                rows = d.value
                rows.append_to(self.history)
                self.t_rows_ns = max(self.t_rows_ns, int(rows.rows_t_ns[-1]))
                n += 1
        return n

    @property
    def rows_dropped(self) -> int:
        """Batches lost on the way (the queue's drop count: evicted or missing by sequence number)."""
        return self._rows.dropped

    def publish(self, est, report=None, verdict=EstimatorVerdict.OK) -> None:
        """Send ``est`` (an ObjectEstimate), with the frame's statistics from the EKF's step report and the
        estimator's health verdict."""
        points = report.n_points if report is not None else 0
        contact = sum(1 for u in report.used if u in ("n_h", "contact")) if report is not None else 0
        self._pub.put(Estimate.from_object_estimate(est, frame_seq=est.seq, points_used=points,
                                                    contact_rows=contact, verdict=int(verdict)).encode())
