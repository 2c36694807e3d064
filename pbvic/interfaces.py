"""Abstract devices: arm, force/torque sensor, frame grabber, and the clock they stamp samples with.

Shaped after ros2_control's hardware components (ANCHORS.md §3): everything expensive happens in the
lifecycle transitions, which may raise and then leave the device in ``ERROR`` with the reason kept; the
real-time surface (``read``, ``write``) never raises and reports problems through ``Status`` and counters.

Lifecycle::

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE
         ^                        |  ^                   |
         |                        |  +---deactivate------+
         +------- recover --- ERROR <--- (any failure)
    close() from any state -> FINALIZED

Implementations override the ``on_*`` hooks, ``read`` and (arm) ``write``.
"""

from __future__ import annotations

import abc
import enum
import threading
import time
from dataclasses import dataclass, field

from pbvic.types import CameraFrame, JointCommand, JointState, Status, WrenchSample

__all__ = [
    "Clock",
    "MonotonicClock",
    "LifecycleState",
    "LifecycleError",
    "DeviceCounters",
    "Device",
    "Arm",
    "ForceTorqueSensor",
    "FrameGrabber",
]


class Clock(abc.ABC):
    """Source of ``t_ns`` stamps. Real devices use the monotonic clock; lockstep simulation a simulated one."""

    @abc.abstractmethod
    def now_ns(self) -> int: ...


class MonotonicClock(Clock):
    def now_ns(self) -> int:
        return time.monotonic_ns()


class LifecycleState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"
    FINALIZED = "finalized"


class LifecycleError(RuntimeError):
    """A lifecycle transition was asked for in a state that does not allow it."""


@dataclass
class DeviceCounters:
    """Counters every device keeps; drivers add their own fields in subclasses."""

    received: int = 0  # samples/packets accepted
    dropped_malformed: int = 0  # rejected by the parser (size, magic, non-finite, ...)
    lost: int = 0  # gaps in the device's sequence
    duplicates: int = 0  # repeated or out-of-order sequence numbers
    stale_reads: int = 0  # reads that returned STALE or LOST
    extra: dict = field(default_factory=dict)


class Device(abc.ABC):
    """Lifecycle-managed device. Subclasses implement the ``on_*`` hooks; the base enforces the order."""

    #: a sample older than this is reported ``STALE`` by ``read`` (seconds); drivers set it from config
    stale_after_s: float = 0.005

    def __init__(self, name: str, clock: Clock | None = None):
        self.name = name
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.state = LifecycleState.UNCONFIGURED
        self.error: str | None = None
        self.counters = DeviceCounters()

    # --- hooks for implementations -------------------------------------------------------------------
    def on_configure(self) -> None:
        """Open connections, read calibration, allocate buffers. May raise."""

    def on_activate(self) -> None:
        """Start streaming. May raise."""

    def on_deactivate(self) -> None:
        """Stop streaming, keep the connection."""

    def on_close(self) -> None:
        """Release everything. Must not raise; called from any state."""

    def on_error(self) -> None:
        """Bring the device to a safe state after a failure (stop streaming, leave open mode)."""

    # --- transitions -----------------------------------------------------------------------------------
    def _transition(self, allowed: tuple[LifecycleState, ...], hook, target: LifecycleState) -> None:
        if self.state not in allowed:
            raise LifecycleError(
                f"{self.name}: cannot go to {target.value} from {self.state.value}"
                + (f" (error: {self.error})" if self.error else "")
            )
        try:
            hook()
        except Exception as exc:  # the reason is kept; the device goes to ERROR and stays safe
            self.fail(f"{hook.__name__}: {exc}")
            raise
        self.state = target

    def configure(self) -> "Device":
        self._transition((LifecycleState.UNCONFIGURED,), self.on_configure, LifecycleState.INACTIVE)
        return self

    def activate(self) -> "Device":
        self._transition((LifecycleState.INACTIVE,), self.on_activate, LifecycleState.ACTIVE)
        return self

    def deactivate(self) -> "Device":
        self._transition((LifecycleState.ACTIVE,), self.on_deactivate, LifecycleState.INACTIVE)
        return self

    def recover(self) -> "Device":
        """From ``ERROR`` back to ``UNCONFIGURED`` (after ``on_close``), ready for ``configure``."""
        if self.state is not LifecycleState.ERROR:
            raise LifecycleError(f"{self.name}: recover() needs the error state, not {self.state.value}")
        self.on_close()
        self.error = None
        self.state = LifecycleState.UNCONFIGURED
        return self

    def fail(self, reason: str) -> None:
        """Enter ``ERROR`` with a reason; called by the device itself on a fatal fault. Never raises."""
        self.error = reason
        self.state = LifecycleState.ERROR
        try:
            self.on_error()
        except Exception as exc:  # noqa: BLE001 - a failing safe-stop is recorded, not raised
            self.error = f"{reason}; on_error failed: {exc}"

    def close(self) -> None:
        if self.state is LifecycleState.FINALIZED:
            return
        if self.state is LifecycleState.ACTIVE:
            try:
                self.on_deactivate()
            except Exception as exc:  # noqa: BLE001
                self.error = f"deactivate on close: {exc}"
        self.on_close()
        self.state = LifecycleState.FINALIZED

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def active(self) -> bool:
        return self.state is LifecycleState.ACTIVE

    def age_status(self, t_sample_ns: int, valid: bool = True) -> Status:
        """Status of a sample taken at ``t_sample_ns`` judged now: OK, STALE (too old) or LOST (none)."""
        if t_sample_ns < 0:
            return Status.LOST
        if self.state is LifecycleState.ERROR:
            return Status.ERROR
        if not valid:
            return Status.ERROR
        if self.clock.now_ns() - t_sample_ns > int(self.stale_after_s * 1e9):
            return Status.STALE
        return Status.OK


class Arm(Device):
    """A position-controlled arm: joint state in, joint position set-point out.

    ``clocked`` arms (C4G Open, RSI, the lockstep simulation) deliver one state per controller cycle:
    ``wait_state`` blocks until it arrives and so paces the control loop. Free-running arms return
    immediately from ``wait_state`` with the latest state.
    """

    n_joints: int = 6
    clocked: bool = False
    #: cycle period of the arm's controller [s]
    period_s: float = 0.001
    stale_after_s: float = 0.002  # two 1 ms cycles

    @abc.abstractmethod
    def read(self) -> JointState:
        """Latest joint state with its status. Never raises, never blocks."""

    @abc.abstractmethod
    def write(self, cmd: JointCommand) -> bool:
        """Queue a joint set-point for the next cycle. Never raises; ``False`` if it was not accepted
        (wrong shape, non-finite, device not active)."""

    def wait_state(self, timeout_s: float) -> JointState:
        """Block until the next state of a clocked arm (or ``timeout_s``); others return ``read()``."""
        return self.read()


class ForceTorqueSensor(Device):
    """Six-axis force/torque sensor; ``read`` gives the raw sensor-frame wrench (see WrenchSample)."""

    rate_hz: float = 1000.0
    stale_after_s: float = 0.003  # three 1 kHz samples

    @abc.abstractmethod
    def read(self) -> WrenchSample:
        """Latest wrench with its status. Never raises, never blocks."""

    def bias(self) -> bool:
        """Ask the device for a hardware/software bias (tare) if it has one; ``False`` if it has none.
        The wrench pipeline also tares in software, so this is optional."""
        return False


class FrameGrabber(Device):
    """Camera behind a frame grabber (or a feature-level camera): ``read`` gives the latest frame,
    ``wait_for`` blocks until a newer one has come (what the estimation process is paced by).

    Implementations store each new frame where ``read`` finds it, then call :meth:`notify_frame` (from their
    capture thread or subscriber callback): ``wait_for`` sleeps on that condition, it never polls."""

    width: int = 640
    height: int = 480
    rate_hz: float = 26.0
    stale_after_s: float = 0.1  # 2.5 frame periods at 26 Hz

    def __init__(self, name: str, clock: Clock | None = None):
        super().__init__(name, clock)
        self._frame_cond = threading.Condition()

    @abc.abstractmethod
    def read(self) -> CameraFrame:
        """Latest frame, stamped with its exposure time. Never raises, never blocks."""

    def notify_frame(self) -> None:
        """A new frame is readable: wake :meth:`wait_for`. Called by the grabber's producer after storing it."""
        with self._frame_cond:
            self._frame_cond.notify_all()

    def wait_for(self, after_seq: int = -1, timeout_s: float = 1.0) -> CameraFrame:
        """The newest frame with ``seq > after_seq``, as soon as it is readable; else at ``timeout_s`` the
        newest frame as :meth:`read` judges it (LOST when there is none). Sleeps on the producer's
        notification: no core burnt, one ``CameraFrame`` per wake-up. It waits out the timeout also when
        nothing can come (not active, a file at its end, a failed device): a caller's loop around it never
        spins. For the estimation loop, tools and tests; never for the 1 kHz loop."""
        deadline = None
        with self._frame_cond:
            while True:
                frame = self.read()
                if frame.seq > after_seq:
                    return frame
                now = time.monotonic()
                if deadline is None:
                    deadline = now + timeout_s
                if now >= deadline:
                    return frame
                self._frame_cond.wait(deadline - now)
