"""The runtime bus: one small publish/subscribe interface, in memory (:class:`MemoryBus`) or over Zenoh
(:class:`ZenohBus`).

Keys are relative to the robot's prefix ``pbvic/<robot>/`` given at construction: on a bus for robot
``r1``, ``bus.publisher("estimator/pose")`` publishes on ``pbvic/r1/estimator/pose``. Subscription keys
may use Zenoh's wildcards as whole chunks: ``*`` (one chunk) and ``**`` (any number of chunks)::

    pub = bus.publisher("estimator/pose", realtime=True, express=True)
    pub.put(payload)                       # bytes; never blocks: Zenoh drops it on congestion
    est = bus.latest("estimator/pose")     # est.take() -> newest payload not taken yet, or None (~µs)
    rows = bus.queue("control/rows", 64)   # rows.drain() -> [(key, payload), ...] since the last drain
    mon = bus.queue("**", 1024)            # every key of the robot; keys come back relative ("arm/state")
    tok = bus.alive("control")             # liveliness token pbvic/<robot>/alive/control
    w = bus.on_alive("**", lambda name, alive: ...)   # existing tokens first, then changes
    bus.queryable("cmd/mode", lambda key, payload: b"ok")   # raise in the handler: an error reply
    bus.query("cmd/mode", b"hold", timeout_s=1.0)  # -> reply bytes, BusError if none or an error reply

A queryable's handler may return a ``concurrent.futures.Future`` instead of the reply: the reply goes out
when the future completes (its exception: an error reply), and the handler's thread is free meanwhile —
for a command that takes seconds while other queries must still be answered. A query that nothing
answered raises :class:`NoAnswer` (a BusError): no queryable, or access control denied it (both look the
same to the querier, RUNTIME.md §1).

``drain()`` always returns ``(key, payload)`` pairs (key relative to the prefix), oldest first, whether or
not the subscription has wildcards. A queue is bounded: when full the oldest sample is dropped and counted
in ``dropped``. Every handle (publisher, subscription, token, watch, queryable) has ``close()``; closing the
bus closes them all.

:class:`MemoryBus` delivers synchronously inside ``put`` (deterministic: lockstep simulation, replay,
tests). :class:`ZenohBus` is a Zenoh session (peer, client or router) opened on explicit endpoints only
(multicast scouting off, loopback unless ``allow_remote``; see :mod:`pbvic.wire.zenoh_config`).
Publishers use congestion control DROP, priority ``REAL_TIME`` when ``realtime`` (else ``DATA``), express as
asked. ``latest`` is a ``RingChannel(1)`` and ``queue`` a ``RingChannel(capacity)`` handler: ``take`` and
``drain`` are non-blocking ``try_recv`` calls, no Python callback thread is involved. A ``FifoChannel``
would block Zenoh's receive thread when full, stalling every other subscription of the session (the
control process's estimate among them); a ring never does. The ring drops the oldest sample out of our
sight, so a Zenoh queue counts drops from the gaps in the sequence numbers of pbvic messages
(:mod:`pbvic.wire.messages` header, per key, from the first sample drained; a sequence going back is a
restarted publisher), which also counts what congestion dropped on the way. Liveliness watches and
queryables run their callbacks on Zenoh's callback thread (not for the 1 kHz path). Opening a session
whose connect endpoint does not answer raises :class:`BusError` naming the endpoint within
``connect_timeout_s`` (+ 1 s to tell which of several).
"""

from __future__ import annotations

import abc
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future

from pbvic.wire.messages import peek_header
from pbvic.wire.zenoh_config import zenoh_config

__all__ = [
    "BusError",
    "NoAnswer",
    "Bus",
    "Publisher",
    "Latest",
    "Queue",
    "Handle",
    "MemoryBus",
    "ZenohBus",
    "check_key",
    "key_matches",
]

_FORBIDDEN = set("#?$ \t\r\n")
MAX_QUEUE = 65536
_PROBE_S = 1.0


class BusError(RuntimeError):
    """A bus operation failed in a way the caller must see (session not opened, query not answered)."""


class NoAnswer(BusError):
    """A query that nothing answered: no queryable on the key, not reachable, or denied by access control."""


def check_key(key: str, *, wildcards: bool = False, what: str = "key") -> str:
    """``key`` if it is a valid relative key (``part/signal``), else ValueError naming it."""
    if not isinstance(key, str) or not key:
        raise ValueError(f"bus {what}: expected a non-empty string like 'estimator/pose', got {key!r}")
    chunks = key.split("/")
    for i, c in enumerate(chunks):
        if not c:
            raise ValueError(f"bus {what} {key!r}: empty chunk (leading, trailing or double '/')")
        if _FORBIDDEN & set(c):
            raise ValueError(f"bus {what} {key!r}: characters #?$ and whitespace are not allowed")
        if "*" in c:
            if not wildcards:
                raise ValueError(f"bus {what} {key!r}: wildcards are only allowed in subscriptions")
            if c not in ("*", "**"):
                raise ValueError(f"bus {what} {key!r}: a wildcard must be a whole chunk, '*' or '**'")
            if i > 0 and chunks[i - 1] == "**":  # zenoh accepts only the canonical form
                raise ValueError(f"bus {what} {key!r}: write '{'**' if c == '**' else '*/**'}' for '**/{c}'")
    return key


def key_matches(pattern: str, key: str) -> bool:
    """Whether the concrete ``key`` matches ``pattern`` (``*``: one chunk, ``**``: zero or more chunks)."""
    pat, k = pattern.split("/"), key.split("/")
    memo: dict = {}

    def m(i: int, j: int) -> bool:
        if (i, j) in memo:
            return memo[(i, j)]
        if i == len(pat):
            r = j == len(k)
        elif pat[i] == "**":
            r = m(i + 1, j) or (j < len(k) and m(i, j + 1))
        else:
            r = j < len(k) and (pat[i] == "*" or pat[i] == k[j]) and m(i + 1, j + 1)
        memo[(i, j)] = r
        return r

    return m(0, 0)


def _check_robot(robot: str) -> str:
    if not isinstance(robot, str) or not robot or "/" in robot or "*" in robot or _FORBIDDEN & set(robot):
        raise ValueError(f"bus robot name: expected one key chunk like 'r1', got {robot!r}")
    return robot


def _payload(payload) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    raise TypeError(f"bus payload: expected bytes, got {type(payload).__name__}")


# --- handles ----------------------------------------------------------------------------------------------
class Handle:
    """Something declared on a bus (token, watch, queryable): ``close()`` undeclares it (idempotent)."""

    def __init__(self, close: Callable[[], None]):
        self._close = close

    def close(self) -> None:
        c, self._close = self._close, None
        if c is not None:
            c()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Publisher(abc.ABC):
    """Puts payloads on one key. ``sent`` and ``failed`` count puts; ``put`` never raises for transport
    reasons (a closed bus or a refused put is counted in ``failed``)."""

    def __init__(self, key: str):
        self.key = key
        self.sent = 0
        self.failed = 0

    @abc.abstractmethod
    def put(self, payload: bytes) -> None: ...

    @abc.abstractmethod
    def matched(self, timeout_s: float = 0.0) -> bool:
        """Whether a subscription matches the key (waits up to ``timeout_s`` for one)."""

    @abc.abstractmethod
    def close(self) -> None: ...


class Latest(abc.ABC):
    """Subscription keeping only the newest payload of one concrete key."""

    def __init__(self, key: str):
        self.key = key

    @abc.abstractmethod
    def take(self) -> bytes | None:
        """The newest payload not taken yet, or ``None``. Never blocks."""

    @abc.abstractmethod
    def close(self) -> None: ...


class Queue(abc.ABC):
    """Bounded subscription keeping every payload since the last drain (oldest dropped when full)."""

    def __init__(self, key: str, capacity: int):
        self.key = key
        self.capacity = capacity
        self.dropped = 0

    @abc.abstractmethod
    def drain(self) -> list[tuple[str, bytes]]:
        """``(relative key, payload)`` pairs received since the last drain, oldest first. Never blocks."""

    @abc.abstractmethod
    def close(self) -> None: ...


class Bus(abc.ABC):
    """Publish/subscribe on the keys of one robot (``pbvic/<robot>/...``)."""

    def __init__(self, robot: str):
        self.robot = _check_robot(robot)
        self.prefix = f"pbvic/{robot}/"
        self.closed = False
        self.callback_errors = 0  # exceptions raised by on_alive callbacks (swallowed, counted)

    def key(self, rel: str, *, wildcards: bool = False) -> str:
        """The full key of a relative key."""
        return self.prefix + check_key(rel, wildcards=wildcards)

    def relative(self, full: str) -> str:
        return full[len(self.prefix):] if full.startswith(self.prefix) else full

    @staticmethod
    def _capacity(capacity: int) -> int:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or not 1 <= capacity <= MAX_QUEUE:
            raise ValueError(f"bus queue capacity: expected an integer 1..{MAX_QUEUE}, got {capacity!r}")
        return capacity

    @abc.abstractmethod
    def publisher(self, key: str, *, realtime: bool = False, express: bool = False) -> Publisher: ...

    @abc.abstractmethod
    def latest(self, key: str) -> Latest: ...

    @abc.abstractmethod
    def queue(self, key: str, capacity: int = 256) -> Queue: ...

    @abc.abstractmethod
    def alive(self, name: str) -> Handle:
        """Declare the liveliness token ``alive/<name>`` until the handle (or the bus) is closed."""

    @abc.abstractmethod
    def on_alive(self, pattern: str, callback: Callable[[str, bool], None]) -> Handle:
        """Call ``callback(name, alive)`` for the tokens matching ``alive/<pattern>``: the existing ones first,
        then every appearance and disappearance. Exceptions in the callback are counted in ``callback_errors``."""

    @abc.abstractmethod
    def queryable(self, key: str, handler: Callable[[str, bytes], bytes]) -> Handle:
        """Answer queries on ``key`` (wildcards allowed) with ``handler(relative key, payload) -> reply`` (or
        a Future of it); an exception in the handler becomes an error reply carrying its message."""

    @abc.abstractmethod
    def query(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> bytes:
        """The first reply to a query on ``key``; BusError (naming the key) on an error reply, NoAnswer when
        no queryable answered within ``timeout_s`` (access control denying it looks the same)."""

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _safe_callback(self, callback, *args) -> None:
        try:
            callback(*args)
        except Exception:  # noqa: BLE001 - never into the bus's delivery path
            self.callback_errors += 1


# --- in memory --------------------------------------------------------------------------------------------
class _MemSub:
    __slots__ = ("pattern", "push")

    def __init__(self, pattern: str, push):
        self.pattern, self.push = pattern, push


class _MemPublisher(Publisher):
    def __init__(self, bus: "MemoryBus", key: str):
        super().__init__(key)
        self._bus = bus
        self._open = True

    def put(self, payload: bytes) -> None:
        data = _payload(payload)
        if not self._open or self._bus.closed:
            self.failed += 1
            return
        self._bus._deliver(self.key, data)
        self.sent += 1

    def matched(self, timeout_s: float = 0.0) -> bool:
        return any(key_matches(s.pattern, self.key) for s in self._bus._subs)

    def close(self) -> None:
        self._open = False


class _MemLatest(Latest):
    def __init__(self, bus: "MemoryBus", key: str):
        super().__init__(key)
        self._value: bytes | None = None
        self._sub = _MemSub(key, self._push)
        self._bus = bus
        bus._add(self._sub)

    def _push(self, key: str, data: bytes) -> None:
        self._value = data

    def take(self) -> bytes | None:
        if self._value is None:  # nothing to take (checked every 1 ms tick): no lock; a put racing it is
            return None  # taken on the next call, as if it had come a moment later
        with self._bus._lock:
            v, self._value = self._value, None
        return v

    def close(self) -> None:
        self._bus._remove(self._sub)


class _MemQueue(Queue):
    def __init__(self, bus: "MemoryBus", key: str, capacity: int):
        super().__init__(key, capacity)
        self._items: deque = deque(maxlen=capacity)
        self._sub = _MemSub(key, self._push)
        self._bus = bus
        bus._add(self._sub)

    def _push(self, key: str, data: bytes) -> None:
        if len(self._items) == self.capacity:
            self.dropped += 1
        self._items.append((key, data))

    def drain(self) -> list[tuple[str, bytes]]:
        with self._bus._lock:
            out = list(self._items)
            self._items.clear()
        return out

    def close(self) -> None:
        self._bus._remove(self._sub)


class MemoryBus(Bus):
    """In-process bus: ``put`` delivers to every matching subscription before it returns, in the order the
    subscriptions were made. Thread-safe (one lock); QoS options are accepted and have no effect."""

    def __init__(self, robot: str = "robot"):
        super().__init__(robot)
        self._lock = threading.RLock()
        self._subs: list[_MemSub] = []
        self._matches: dict[tuple[str, str], bool] = {}  # key_matches(pattern, key) of the puts so far
        self._tokens: dict[str, int] = {}
        self._watches: list[tuple[str, Callable]] = []
        self._queryables: list[tuple[str, Callable]] = []

    def _check_open(self) -> None:
        if self.closed:
            raise BusError(f"bus for robot {self.robot!r} is closed")

    def _add(self, sub: _MemSub) -> None:
        with self._lock:
            self._check_open()
            self._subs.append(sub)

    def _remove(self, sub: _MemSub) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def _deliver(self, rel: str, data: bytes) -> None:
        with self._lock:
            # key_matches is a pure function of two strings; the few (pattern, key) pairs of a bus repeat
            # on every put (the control rows every 10 ms), so each is matched once
            seen = self._matches
            for s in self._subs:
                hit = seen.get((s.pattern, rel))
                if hit is None:
                    if len(seen) >= 4096:  # a bus of ever new keys: bounded
                        seen.clear()
                    hit = seen[(s.pattern, rel)] = key_matches(s.pattern, rel)
                if hit:
                    s.push(rel, data)

    def publisher(self, key: str, *, realtime: bool = False, express: bool = False) -> Publisher:
        self.key(key)
        self._check_open()
        return _MemPublisher(self, key)

    def latest(self, key: str) -> Latest:
        self.key(key)
        return _MemLatest(self, key)

    def queue(self, key: str, capacity: int = 256) -> Queue:
        self.key(key, wildcards=True)
        return _MemQueue(self, key, self._capacity(capacity))

    def alive(self, name: str) -> Handle:
        rel = "alive/" + check_key(name, what="liveliness name")
        with self._lock:
            self._check_open()
            self._tokens[name] = self._tokens.get(name, 0) + 1
            if self._tokens[name] == 1:
                self._notify(rel, name, True)

        def close():
            with self._lock:
                if name not in self._tokens:  # the bus was closed
                    return
                self._tokens[name] -= 1
                if self._tokens[name] == 0:
                    del self._tokens[name]
                    self._notify(rel, name, False)

        return Handle(close)

    def _notify(self, rel: str, name: str, alive: bool) -> None:
        for pattern, cb in list(self._watches):
            if key_matches(pattern, rel):
                self._safe_callback(cb, name, alive)

    def on_alive(self, pattern: str, callback: Callable[[str, bool], None]) -> Handle:
        entry = ("alive/" + check_key(pattern, wildcards=True, what="liveliness pattern"), callback)
        with self._lock:
            self._check_open()
            self._watches.append(entry)
            for name in list(self._tokens):
                if key_matches(entry[0], "alive/" + name):
                    self._safe_callback(callback, name, True)
        return Handle(lambda: self._discard(self._watches, entry))

    def _discard(self, items: list, entry) -> None:
        with self._lock:
            if entry in items:
                items.remove(entry)

    def queryable(self, key: str, handler: Callable[[str, bytes], bytes]) -> Handle:
        entry = (check_key(key, wildcards=True), handler)
        with self._lock:
            self._check_open()
            self._queryables.append(entry)
        return Handle(lambda: self._discard(self._queryables, entry))

    def query(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> bytes:
        check_key(key)
        data = _payload(payload)
        with self._lock:
            handlers = [h for p, h in self._queryables if key_matches(p, key)]
        if self.closed or not handlers:
            raise NoAnswer(f"bus query {self.prefix}{key}: no queryable answered")
        try:
            reply = handlers[0](key, data)
            if isinstance(reply, Future):
                reply = reply.result(timeout=timeout_s)
            return _payload(reply)
        except TimeoutError:
            raise BusError(f"bus query {self.prefix}{key}: error reply: Timeout") from None
        except Exception as exc:  # noqa: BLE001 - the handler's error is the reply
            raise BusError(f"bus query {self.prefix}{key}: error reply: {exc}") from None

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._subs.clear()
            self._watches.clear()
            self._queryables.clear()
            self._tokens.clear()


# --- Zenoh ------------------------------------------------------------------------------------------------
class _ZPublisher(Publisher):
    def __init__(self, bus: "ZenohBus", key: str, pub):
        super().__init__(key)
        self._bus, self._pub = bus, pub

    def put(self, payload: bytes) -> None:
        data = _payload(payload)
        try:
            self._pub.put(data)
            self.sent += 1
        except Exception:  # noqa: BLE001 - closed session or publisher: counted, never raised into a loop
            self.failed += 1

    def matched(self, timeout_s: float = 0.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self._pub.matching_status.matching:
                    return True
            except Exception:  # noqa: BLE001
                return False
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)

    def close(self) -> None:
        self._bus._undeclare(self._pub)


class _ZLatest(Latest):
    def __init__(self, bus: "ZenohBus", key: str, sub):
        super().__init__(key)
        self._bus, self._sub = bus, sub

    def take(self) -> bytes | None:
        try:
            s = self._sub.try_recv()
        except Exception:  # noqa: BLE001 - closed
            return None
        return None if s is None else s.payload.to_bytes()

    def close(self) -> None:
        self._bus._undeclare(self._sub)


class _ZQueue(Queue):
    def __init__(self, bus: "ZenohBus", key: str, capacity: int, sub):
        super().__init__(key, capacity)
        self._bus, self._sub = bus, sub
        self._last_seq: dict[str, int] = {}

    def drain(self) -> list[tuple[str, bytes]]:
        out = []
        plen = len(self._bus.prefix)
        for _ in range(self.capacity):  # what is in the ring now; later arrivals wait for the next drain
            try:
                s = self._sub.try_recv()
            except Exception:  # noqa: BLE001 - closed
                break
            if s is None:
                break
            key, data = str(s.key_expr)[plen:], s.payload.to_bytes()
            h = peek_header(data)
            if h is not None:
                last = self._last_seq.get(key)
                if last is not None and h.seq > last + 1:
                    self.dropped += h.seq - last - 1
                self._last_seq[key] = h.seq
            out.append((key, data))
        return out

    def close(self) -> None:
        self._bus._undeclare(self._sub)


class ZenohBus(Bus):
    """A Zenoh session on explicit endpoints.

    robot: key chunk of the prefix. listen, connect: endpoints such as ``tcp/127.0.0.1:7447`` (at least one).
    mode: ``peer`` (default), ``client`` or ``router``. connect_timeout_s: every connect endpoint must answer
    within this time, else :class:`BusError` naming the ones that did not (afterwards a lost link is retried
    in the background). user, password: credentials this session presents; dictionary_file: the
    ``user:password`` file a listening session checks (RUNTIME.md §1). allow_remote: allow non-loopback
    endpoints. shared_memory: force Zenoh's SHM transport on/off (None: Zenoh's default). extra:
    further config entries ``{json_path: value}`` (e.g. ``access_control``).

    ``session`` is the open ``zenoh.Session`` (e.g. for a ``drivers.zenoh_frames`` grabber on the same
    session); the bus closes it.
    """

    def __init__(
        self,
        robot: str,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        mode: str = "peer",
        connect_timeout_s: float = 3.0,
        user: str | None = None,
        password: str | None = None,
        dictionary_file: str | None = None,
        allow_remote: bool = False,
        shared_memory: bool | None = None,
        extra: dict | None = None,
    ):
        super().__init__(robot)
        import zenoh

        self._z = zenoh
        self.listen, self.connect, self.mode = list(listen), list(connect), mode
        self._auth = {"user": user, "password": password}
        cfg = zenoh_config(self.listen, self.connect, mode=mode, connect_timeout_s=connect_timeout_s, user=user,
                           password=password, dictionary_file=dictionary_file, allow_remote=allow_remote,
                           shared_memory=shared_memory, extra=extra)
        self._lock = threading.Lock()
        self._entities: list = []
        t0 = time.monotonic()
        try:
            self.session = zenoh.open(cfg)
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError; re-raised as a BusError naming the endpoint
            raise BusError(self._open_error(exc, connect_timeout_s, time.monotonic() - t0)) from None

    def _open_error(self, exc: Exception, timeout_s: float, waited_s: float) -> str:
        msg = str(exc).split(" at /", 1)[0]  # zenoh appends its source location
        where = f"zenoh {self.mode} session for robot {self.robot!r}"
        if "listener" in msg:  # zenoh names the endpoint it could not bind (a port in use, an address not here)
            failed = [e for e in self.listen if re.search(re.escape(e.split("/", 1)[1]) + r"(?!\d)", msg)]
            failed = failed or self.listen
            return f"{where}: cannot listen on {', '.join(failed)}: {msg}"
        if self.connect and "connect" in msg:
            silent = self.connect
            if len(self.connect) > 1:  # zenoh names them all: find which did not answer
                silent = self._silent_endpoints() or self.connect
            hint = "is the other process running and listening there?"
            if self._auth["user"] is not None:
                hint += " Or it refused user " + repr(self._auth["user"])
            return (f"{where}: connect endpoint{'s' if len(silent) > 1 else ''} {', '.join(silent)} did not "
                    f"answer within {timeout_s:g} s (waited {waited_s:.1f} s; {hint})")
        return f"{where} (listen={self.listen}, connect={self.connect}) did not open: {msg}"

    def _silent_endpoints(self) -> list[str]:
        ok: dict[str, bool] = {}

        def probe(ep: str) -> None:
            try:
                s = self._z.open(zenoh_config(connect=[ep], mode="client", connect_timeout_s=_PROBE_S,
                                              allow_remote=True, **self._auth))
                s.close()
                ok[ep] = True
            except Exception:  # noqa: BLE001
                ok[ep] = False

        threads = [threading.Thread(target=probe, args=(ep,), daemon=True) for ep in self.connect]
        for t in threads:
            t.start()
        for t in threads:
            t.join(_PROBE_S + 2.0)
        return [ep for ep in self.connect if not ok.get(ep, False)]

    # --- entities -----------------------------------------------------------------------------------------
    def _declare(self, what: str, make):
        """Declare an entity with ``make()`` and keep it for close(); BusError if the bus is closed or Zenoh
        refuses (the key is checked before)."""
        if self.closed:
            raise BusError(f"bus for robot {self.robot!r} is closed")
        try:
            entity = make()
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError
            raise BusError(f"bus for robot {self.robot!r}: cannot declare {what}: {exc}") from None
        with self._lock:
            closed = self.closed
            if not closed:
                self._entities.append(entity)
        if closed:  # closed meanwhile by another thread
            self._undeclare_quietly(entity)
            raise BusError(f"bus for robot {self.robot!r} is closed")
        return entity

    @staticmethod
    def _undeclare_quietly(entity) -> None:
        try:
            entity.undeclare()
        except Exception:  # noqa: BLE001 - already gone with the session
            pass

    def _undeclare(self, entity) -> None:
        with self._lock:
            if entity not in self._entities:
                return
            self._entities.remove(entity)
        self._undeclare_quietly(entity)

    def publisher(self, key: str, *, realtime: bool = False, express: bool = False) -> Publisher:
        z, full = self._z, self.key(key)
        pub = self._declare(f"a publisher on {full}", lambda: self.session.declare_publisher(
            full, congestion_control=z.CongestionControl.DROP,
            priority=z.Priority.REAL_TIME if realtime else z.Priority.DATA, express=bool(express)))
        return _ZPublisher(self, key, pub)

    def latest(self, key: str) -> Latest:
        from zenoh.handlers import RingChannel

        full = self.key(key)
        sub = self._declare(f"a subscriber on {full}", lambda: self.session.declare_subscriber(full, RingChannel(1)))
        return _ZLatest(self, key, sub)

    def queue(self, key: str, capacity: int = 256) -> Queue:
        from zenoh.handlers import RingChannel

        capacity, full = self._capacity(capacity), self.key(key, wildcards=True)
        sub = self._declare(f"a subscriber on {full}",
                            lambda: self.session.declare_subscriber(full, RingChannel(capacity)))
        return _ZQueue(self, key, capacity, sub)

    def alive(self, name: str) -> Handle:
        full = self.key("alive/" + check_key(name, what="liveliness name"))
        tok = self._declare(f"the token {full}", lambda: self.session.liveliness().declare_token(full))
        return Handle(lambda: self._undeclare(tok))

    def on_alive(self, pattern: str, callback: Callable[[str, bool], None]) -> Handle:
        full = self.key("alive/" + check_key(pattern, wildcards=True, what="liveliness pattern"), wildcards=True)
        start = len(self.prefix) + len("alive/")
        put = self._z.SampleKind.PUT

        def on_sample(sample) -> None:
            self._safe_callback(callback, str(sample.key_expr)[start:], sample.kind == put)

        sub = self._declare(f"a liveliness watch on {full}",
                            lambda: self.session.liveliness().declare_subscriber(full, on_sample, history=True))
        return Handle(lambda: self._undeclare(sub))

    def queryable(self, key: str, handler: Callable[[str, bytes], bytes]) -> Handle:
        plen = len(self.prefix)

        def answer(query, reply=None, error: Exception | None = None) -> None:
            try:
                if error is None:
                    query.reply(query.key_expr, _payload(reply))
                    return
            except Exception as exc:  # noqa: BLE001 - e.g. a reply that is not bytes: an error reply
                error = exc
            try:
                query.reply_err(f"{type(error).__name__}: {error}".encode())
            except Exception:  # noqa: BLE001
                self.callback_errors += 1

        def on_query(query) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                reply = handler(str(query.key_expr)[plen:], payload)
            except Exception as exc:  # noqa: BLE001 - the handler's error is the reply
                answer(query, error=exc)
                return
            if not isinstance(reply, Future):
                answer(query, reply)
                return

            def done(fut: Future) -> None:  # a deferred reply; dropping the query ends the querier's stream
                exc = fut.exception()
                answer(query, None if exc is not None else fut.result(), exc)
                try:
                    query.drop()
                except Exception:  # noqa: BLE001
                    self.callback_errors += 1

            reply.add_done_callback(done)

        full = self.key(key, wildcards=True)
        q = self._declare(f"a queryable on {full}", lambda: self.session.declare_queryable(full, on_query))
        return Handle(lambda: self._undeclare(q))

    def query(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> bytes:
        full = self.key(key)
        try:
            replies = self.session.get(full, payload=_payload(payload), timeout=float(timeout_s))
            for r in replies:
                if r.ok is not None:
                    return r.ok.payload.to_bytes()
                raise BusError(f"bus query {full}: error reply: {r.err.payload.to_string()}")
        except BusError:
            raise
        except Exception as exc:  # noqa: BLE001 - closed session etc.
            raise BusError(f"bus query {full}: {exc}") from None
        raise NoAnswer(f"bus query {full}: no queryable answered within {timeout_s:g} s (none declared, "
                       f"not reachable, or denied by access control)")

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            entities, self._entities = self._entities, []
        for e in reversed(entities):
            self._undeclare_quietly(e)
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
