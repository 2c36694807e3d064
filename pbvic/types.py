"""Timestamped samples exchanged between devices, tasks and recordings.

Samples are small frozen dataclasses. ``t_ns`` is an integer nanosecond stamp of the monotonic clock (or of
the simulated clock in lockstep), set where the sample was *taken* (packet arrival, image exposure), never
where it is consumed. ``seq`` is the device's own sequence number (monotonic per stream). ``status`` tells
a consumer whether it may act on the sample. Arrays inside samples are made read-only so that a sample
handed to several consumers cannot be changed by one of them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields

import numpy as np

__all__ = [
    "Status",
    "JointState",
    "JointCommand",
    "WrenchSample",
    "CameraFrame",
    "EstimatorVerdict",
    "ObjectEstimate",
    "frozen_array",
    "slot_constructor",
]


class Status(enum.IntEnum):
    """Quality of a sample as the device reports it on its non-raising ``read``."""

    OK = 0  # fresh and valid
    STALE = 1  # the latest valid sample, but older than the stream's age limit: do not act on it
    LOST = 2  # no sample yet, or the stream is gone (timeout, disconnect)
    ERROR = 3  # the device reports a fault (status bits, error state); the values are not trusted


class EstimatorVerdict(enum.IntEnum):
    """The estimator's health as the safety supervisor acts on it (a small int: one byte in a message).

    ``DEGRADED``: the estimate rides on the measurements still trusted (fewer than 4 landmarks for longer
    than the configured time: the contact rows and the prediction carry it); ``FAILED``: the filter is not
    to be trusted (innovation statistics or covariance out of bounds)."""

    OK = 0
    DEGRADED = 1
    FAILED = 2


def frozen_array(x, dtype=float) -> np.ndarray:
    """Copy ``x`` into a new read-only array."""
    a = np.array(x, dtype=dtype)
    a.setflags(write=False)
    return a


#: the empty read-only array: the dq of a sample that gives none (one shared object)
EMPTY = frozen_array(np.zeros(0))


def slot_constructor(cls):
    """``make(*values)``: a new ``cls`` with every field given, positionally, in field order, set through
    the class's slot descriptors — the object the dataclass ``__init__`` builds, for about half its cost
    (a frozen dataclass's ``__init__`` goes through ``object.__setattr__`` per field). For the samples and
    commands the 1 kHz loops build every tick; only for slotted dataclasses without ``__post_init__``."""
    if hasattr(cls, "__post_init__") or "__slots__" not in cls.__dict__:
        raise TypeError(f"{cls.__name__}: slot_constructor needs a slotted dataclass without __post_init__")
    names = [f.name for f in fields(cls)]
    ns = {"_new": object.__new__, "_cls": cls}
    lines = []
    for i, n in enumerate(names):
        ns[f"_set{i}"] = cls.__dict__[n].__set__
        lines.append(f"    _set{i}(o, {n})")
    src = f"def make({', '.join(names)}):\n    o = _new(_cls)\n" + "\n".join(lines) + "\n    return o\n"
    exec(src, ns)  # noqa: S102 - built from the field names, as dataclasses builds __init__
    return ns["make"]


@dataclass(frozen=True, slots=True)
class JointState:
    """Measured joint positions [rad] and velocities [rad/s] of the arm."""

    t_ns: int
    seq: int
    status: Status
    q: np.ndarray
    dq: np.ndarray = field(default_factory=lambda: EMPTY)

    @property
    def ok(self) -> bool:
        return self.status is Status.OK


@dataclass(frozen=True, slots=True)
class JointCommand:
    """Joint position set-point [rad] (and optional feed-forward velocity [rad/s]) for the arm's servo."""

    t_ns: int
    q: np.ndarray
    dq: np.ndarray = field(default_factory=lambda: EMPTY)


@dataclass(frozen=True, slots=True)
class WrenchSample:
    """Raw wrench in the sensor frame: ``force`` [N] and ``torque`` [N·m], as the sensor reports it
    (environment on the tool side of the sensor, bias not removed, tool weight included)."""

    t_ns: int
    seq: int
    status: Status
    force: np.ndarray
    torque: np.ndarray

    @property
    def ok(self) -> bool:
        return self.status is Status.OK


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One camera frame. ``t_ns`` is the exposure time.

    ``image`` is an ``H×W`` (grey) or ``H×W×3`` uint8 array. A feature-level camera (simulation without
    rendering, or a smart camera) leaves ``image`` as ``None`` and fills ``points``: an ``N×2`` array of
    pixel coordinates in the OpenCV convention, one row per landmark in the object's landmark order, with
    ``NaN`` rows for landmarks not seen.
    """

    t_ns: int
    seq: int
    status: Status
    image: np.ndarray | None = None
    points: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status is Status.OK


@dataclass(frozen=True)
class ObjectEstimate:
    """What the estimator publishes: pose of the object in the base frame and its covariance, and the object's
    velocity (``v`` of its origin, ``w`` angular, base frame) at the same time (zeros: not estimated)."""

    t_ns: int
    seq: int
    status: Status
    p: np.ndarray
    q: np.ndarray
    P: np.ndarray = field(repr=False)
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    w: np.ndarray = field(default_factory=lambda: np.zeros(3))
