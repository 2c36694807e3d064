"""Camera frames over Zenoh: a publishing camera node and a subscribing :class:`FrameGrabber`.

Key ``pbvic/<robot>/camera/frame``; payload = :mod:`drivers.frames_codec` layout v1 (40-byte header +
pixels). Large payloads go through Zenoh shared memory when this zenoh wheel has it (``zenoh.shm``, detected
at run time; eclipse-zenoh 1.10.2 from PyPI has it) and it works on this host, else as plain bytes. A
subscriber reads both the same way (``payload.to_bytes()``), so SHM is a transport detail only.

A smart camera (one that finds the landmarks itself) publishes ``Features`` messages
(:mod:`pbvic.wire.messages`) on ``pbvic/<robot>/camera/features`` instead: :class:`ZenohFeatureCamera`
is its grabber. Both grabbers are devices of the registry (``[devices.camera] kind = "zenoh"``,
``payload = "image"`` or ``"features"``) and are waited on with ``FrameGrabber.wait_for``.

Sessions are loopback-only by default: :func:`zenoh_config` (the runtime's, :mod:`pbvic.wire.zenoh_config`,
re-exported here) builds a peer config with explicit listen/connect endpoints, multicast scouting and gossip
off, and refuses non-loopback endpoints unless ``allow_remote``.

CLI (manual tests)::

    python -m drivers.zenoh_frames publish --video FILE --connect tcp/127.0.0.1:7447 [--robot r1] [--loop]
    python -m drivers.zenoh_frames publish --synthetic 640x480 --listen tcp/127.0.0.1:7447 --seconds 5
    python -m drivers.zenoh_frames listen --listen tcp/127.0.0.1:7447 --seconds 5
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

import numpy as np

from drivers import frames_codec as codec
from pbvic.interfaces import Clock, FrameGrabber
from pbvic.wire.zenoh_config import free_tcp_port, zenoh_config
from pbvic.types import CameraFrame, Status

try:
    import zenoh
except ImportError:  # pragma: no cover
    zenoh = None

__all__ = [
    "frame_key",
    "features_key",
    "zenoh_config",
    "free_tcp_port",
    "shm_supported",
    "FramePublisher",
    "ZenohFrameGrabber",
    "ZenohFeatureCamera",
    "main",
]


def frame_key(robot: str) -> str:
    if not robot or any(c in robot for c in "/*$#?"):
        raise ValueError(f"robot name must be one non-empty key chunk, got {robot!r}")
    return f"pbvic/{robot}/camera/frame"


def features_key(robot: str) -> str:
    """The key a smart camera publishes its landmark points (``Features``) on."""
    return frame_key(robot).rsplit("/", 1)[0] + "/features"


def shm_supported() -> bool:
    """Whether this zenoh wheel exposes the SHM API (``zenoh.shm.ShmProvider``)."""
    return zenoh is not None and hasattr(zenoh, "shm") and hasattr(getattr(zenoh, "shm"), "ShmProvider")


class FramePublisher:
    """Camera node side: publishes frames on ``pbvic/<robot>/camera/frame``.

    robot: key chunk; key: override the whole key.
    session: an open ``zenoh.Session`` to use (not closed by us); else ``config`` (a ``zenoh.Config``,
      see :func:`zenoh_config`) opens our own session.
    use_shm: ``"auto"`` (SHM for payloads >= ``shm_threshold`` bytes when available), ``True`` (same, and
      ``shm_reason`` tells why it is not used), ``False`` (plain bytes always).
    shm_pool_bytes: size of the SHM pool (default 8 frames of 640×480×3).
    express, priority, congestion: publisher QoS; frames default to express, ``DATA_HIGH``, DROP on
      congestion (a late frame is worse than a missing one: the grabber counts the gap).

    ``publish(image, t_ns, seq=None) -> bool``; ``publish_frame(CameraFrame)``; ``publish_raw(bytes)``
    (tests: malformed payloads). Counters in ``self.stats``. Use as a context manager or ``close()``.
    """

    def __init__(
        self,
        robot: str = "robot",
        *,
        session=None,
        config=None,
        key: str | None = None,
        use_shm: bool | str = "auto",
        shm_threshold: int = 64 * 1024,
        shm_pool_bytes: int = 8 * 640 * 480 * 3,
        express: bool = True,
        priority: str = "DATA_HIGH",
        congestion: str = "DROP",
    ):
        if zenoh is None:  # pragma: no cover
            raise RuntimeError("eclipse-zenoh is not installed")
        if session is None and config is None:
            raise ValueError("give a zenoh session or a config (see zenoh_config)")
        self.key = key or frame_key(robot)
        self._own = session is None
        self.session = zenoh.open(config) if session is None else session
        self.stats = Counter(published=0, shm=0, plain=0, shm_alloc_failed=0, put_failed=0, raw=0)
        self.shm_threshold = int(shm_threshold)
        self._seq = 0
        self._provider = None
        self.shm_reason: str | None = None
        if use_shm in (True, "auto"):
            if not shm_supported():
                self.shm_reason = "this zenoh wheel has no zenoh.shm API"
            else:
                try:
                    self._provider = zenoh.shm.ShmProvider.default_backend(int(shm_pool_bytes))
                    self._policy = zenoh.shm.GarbageCollect(zenoh.shm.Defragment())
                except Exception as exc:  # noqa: BLE001 - e.g. RLIMIT_MEMLOCK, no /dev/shm
                    self._provider = None
                    self.shm_reason = f"SHM provider could not be created: {exc}"
        else:
            self.shm_reason = "disabled"
        try:
            self.publisher = self.session.declare_publisher(
                self.key,
                express=express,
                priority=getattr(zenoh.Priority, priority),
                congestion_control=getattr(zenoh.CongestionControl, congestion),
            )
        except Exception:
            self.close()
            raise

    @property
    def shm_active(self) -> bool:
        return self._provider is not None

    def wait_matching(self, timeout_s: float = 5.0) -> bool:
        """Block until at least one subscriber matches the key (or timeout); True if one does."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self.publisher.matching_status.matching:
                    return True
            except Exception:  # noqa: BLE001
                return False
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def publish(self, image: np.ndarray, t_ns: int, seq: int | None = None) -> bool:
        """Encode and put one frame. ``seq`` defaults to an internal counter (0, 1, 2, ...); giving it
        moves the counter on. Raises ``ValueError`` for an image the layout cannot carry; returns
        ``False`` if the put failed."""
        if seq is None:
            seq = self._seq
        header = codec.encode_header(image, seq, t_ns)
        body = codec.payload_bytes(image)
        self._seq = int(seq) + 1
        n = len(header) + len(body)
        payload = None
        if self._provider is not None and n >= self.shm_threshold:
            try:
                buf = self._provider.alloc(n, policy=self._policy)
                buf[0 : len(header)] = header
                buf[len(header) : n] = body
                payload = buf
            except Exception:  # noqa: BLE001 - pool exhausted: fall back to plain bytes, counted
                self.stats["shm_alloc_failed"] += 1
                payload = None
        used_shm = payload is not None
        if payload is None:
            payload = header + body
        try:
            self.publisher.put(payload)
        except Exception:  # noqa: BLE001
            self.stats["put_failed"] += 1
            return False
        self.stats["published"] += 1
        self.stats["shm" if used_shm else "plain"] += 1
        return True

    def publish_frame(self, frame: CameraFrame) -> bool:
        if frame.image is None:
            raise ValueError("frame has no image")
        return self.publish(frame.image, frame.t_ns, frame.seq)

    def publish_raw(self, data: bytes) -> bool:
        """Put arbitrary bytes on the key (tests of the receiver's strictness)."""
        try:
            self.publisher.put(bytes(data))
        except Exception:  # noqa: BLE001
            self.stats["put_failed"] += 1
            return False
        self.stats["raw"] += 1
        return True

    def close(self) -> None:
        pub = getattr(self, "publisher", None)
        if pub is not None:
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self.publisher = None
        if self._own and self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass
        self.session = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ZenohFrameGrabber(FrameGrabber):
    """Subscribes to ``pbvic/<robot>/camera/frame`` and keeps the latest valid frame.

    robot / key: as :class:`FramePublisher`. session or config: as :class:`FramePublisher`; our own session
    is opened in ``configure`` and closed in ``close``. expect_shape: ``(H, W)`` or ``(H, W, C)``; other
    dimensions are dropped as ``"dims"``. rate_hz: nominal rate (26). stale_after_s: default 2.5 periods.
    lost_after_s: age at which ``read`` says LOST (default 1 s).

    The subscriber callback never raises: malformed payloads are dropped and counted in
    ``counters.dropped_malformed`` and ``counters.extra["rejected"][reason]``; sequence gaps count
    ``counters.lost``; repeated/older seq numbers count ``counters.duplicates`` and are dropped (a jump
    back of more than ``restart_window`` frames, or to 0, is taken as a publisher restart and accepted,
    counted in ``extra["restarts"]``). ``extra["arrival_ns"]`` is the local arrival stamp of the latest frame.
    """

    def __init__(
        self,
        robot: str = "robot",
        *,
        name: str = "camera",
        clock: Clock | None = None,
        session=None,
        config=None,
        key: str | None = None,
        expect_shape: tuple[int, ...] | None = None,
        rate_hz: float = 26.0,
        stale_after_s: float | None = None,
        lost_after_s: float = 1.0,
        restart_window: int = 1000,
    ):
        super().__init__(name, clock)
        if session is None and config is None:
            raise ValueError("give a zenoh session or a config (see zenoh_config)")
        self.key = key or frame_key(robot)
        self._session_arg, self._config = session, config
        self.session = None
        self._subscriber = None
        self.expect_shape = tuple(expect_shape) if expect_shape is not None else None
        if self.expect_shape is not None:
            self.height, self.width = self.expect_shape[:2]
        self.rate_hz = float(rate_hz)
        self.stale_after_s = stale_after_s if stale_after_s is not None else 2.5 / self.rate_hz
        self.lost_after_s = lost_after_s
        self.restart_window = restart_window
        self._latest: tuple[int, int, np.ndarray] | None = None
        self._last_seq: int | None = None
        self.counters.extra.update(rejected=Counter(), restarts=0, arrival_ns=-1, callback_errors=0)

    # --- lifecycle ----------------------------------------------------------------------------------
    def on_configure(self) -> None:
        if zenoh is None:  # pragma: no cover
            raise RuntimeError("eclipse-zenoh is not installed")
        self.session = self._session_arg if self._session_arg is not None else zenoh.open(self._config)

    def on_activate(self) -> None:
        self._subscriber = self.session.declare_subscriber(self.key, self._on_sample)

    def on_deactivate(self) -> None:
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                pass

    def on_error(self) -> None:
        self.on_deactivate()

    def on_close(self) -> None:
        self.on_deactivate()
        if self.session is not None and self._session_arg is None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass
        self.session = None

    # --- what a payload carries (the features camera overrides these two) --------------------------
    def _decode(self, data: bytes):
        """``(t_ns, seq, value)`` of a payload, or the reason it is rejected (a str)."""
        d = codec.decode(data, self.expect_shape)
        return (d.t_ns, d.seq, d.image) if d.ok else d.reason

    def _frame(self, t_ns: int, seq: int, status: Status, value) -> CameraFrame:
        return CameraFrame(t_ns=t_ns, seq=seq, status=status, image=None if status is Status.LOST else value)

    # --- subscriber callback (zenoh's thread) --------------------------------------------------------
    def _reject(self, reason: str) -> None:
        self.counters.dropped_malformed += 1
        self.counters.extra["rejected"][reason] += 1

    def _on_sample(self, sample) -> None:
        try:
            arrival = self.clock.now_ns()
            try:
                data = sample.payload.to_bytes()
            except Exception:  # noqa: BLE001
                self._reject("type")
                return
            decoded = self._decode(data)
            if isinstance(decoded, str):
                self._reject(decoded)
                return
            t_ns, seq, value = decoded
            with self._frame_cond:  # wait_for reads under it: a frame and its wake-up are one step
                last = self._last_seq
                if last is not None:
                    if seq == last or (seq < last and seq != 0 and last - seq <= self.restart_window):
                        self.counters.duplicates += 1
                        return
                    if seq < last:
                        self.counters.extra["restarts"] += 1
                    elif seq > last + 1:
                        self.counters.lost += seq - last - 1
                self._last_seq = seq
                self._latest = (t_ns, seq, value)
                self.counters.received += 1
                self.counters.extra["arrival_ns"] = arrival
                self._frame_cond.notify_all()
        except Exception:  # noqa: BLE001 - never into zenoh's callback thread
            self.counters.extra["callback_errors"] += 1

    # --- real-time surface --------------------------------------------------------------------------
    def read(self) -> CameraFrame:
        """Latest frame: OK, STALE (older than ``stale_after_s``), LOST (none, too old or not active)."""
        try:
            latest = self._latest
            if latest is None:
                self.counters.stale_reads += 1
                return CameraFrame(t_ns=-1, seq=-1, status=Status.LOST)
            t, seq, value = latest
            if not self.active:
                self.counters.stale_reads += 1
                return CameraFrame(t_ns=t, seq=seq, status=Status.ERROR if self.error else Status.LOST)
            age = self.clock.now_ns() - t
            if age > self.lost_after_s * 1e9:
                self.counters.stale_reads += 1
                return self._frame(t, seq, Status.LOST, value)
            if age > self.stale_after_s * 1e9:
                self.counters.stale_reads += 1
                return self._frame(t, seq, Status.STALE, value)
            return self._frame(t, seq, Status.OK, value)
        except Exception:  # noqa: BLE001
            return CameraFrame(t_ns=-1, seq=-1, status=Status.ERROR)


class ZenohFeatureCamera(ZenohFrameGrabber):
    """A smart camera's landmark points: subscribes to ``pbvic/<robot>/camera/features`` (``Features``
    messages of :mod:`pbvic.wire.messages`, what the simulated cell's smart camera and any camera node that
    finds the landmarks itself publish) and keeps the newest frame (``CameraFrame.points``, no image).

    The same device as :class:`ZenohFrameGrabber` (session, lifecycle, counters, seq gaps/duplicates/restarts,
    ages, ``wait_for``); a message is rejected by its decode reason (``extra["rejected"]``). A frame the
    camera itself marked not OK keeps the worse of its status and the age's."""

    def __init__(self, robot: str = "robot", *, key: str | None = None, **kw):
        kw.pop("expect_shape", None)
        # STALE only when the stream is gone (default ``lost_after_s``), not after 2.5 periods: the points are
        # stamped with their exposure and the estimator places a late frame in its history itself; judged
        # stale, every frame of a smart camera behind a loaded link (> 95 ms) would be thrown away
        kw.setdefault("stale_after_s", kw.get("lost_after_s", 1.0))
        super().__init__(robot, key=key or features_key(robot), **kw)

    def _decode(self, data: bytes):
        from pbvic.wire.messages import Features

        d = Features.decode(data)
        if not d.ok:
            return d.reason
        f = d.value
        return f.t_ns, f.seq, (Status(f.status), f.points)

    def _frame(self, t_ns: int, seq: int, status: Status, value) -> CameraFrame:
        own, points = value
        return CameraFrame(t_ns=t_ns, seq=seq, status=max(status, own), image=None, points=points)


# --- CLI ------------------------------------------------------------------------------------------------
def _parse_size(s: str) -> tuple[int, int]:
    w, _, h = s.lower().partition("x")
    return int(w), int(h)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.zenoh_frames", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("publish", "listen"):
        p = sub.add_parser(name)
        p.add_argument("--connect", action="append", default=[], help="endpoint, e.g. tcp/127.0.0.1:7447")
        p.add_argument("--listen", action="append", default=[], help="endpoint to listen on")
        p.add_argument("--robot", default="robot")
        p.add_argument("--seconds", type=float, default=None, help="stop after this long")
        p.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
    pp = sub.choices["publish"]
    src = pp.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", help="video file to stream (paced at its native fps)")
    src.add_argument("--synthetic", metavar="WxH", help="synthetic grey frames of this size")
    pp.add_argument("--fps", type=float, default=26.0, help="rate of --synthetic frames")
    pp.add_argument("--loop", action="store_true", help="loop the video file")
    pp.add_argument("--gray", action="store_true", help="convert the video to grey")
    pp.add_argument("--no-shm", action="store_true",
                    help="plain payloads, and SHM transport off in the session (no implicit SHM either)")
    args = ap.parse_args(argv)
    no_shm = getattr(args, "no_shm", False)
    cfg = zenoh_config(args.listen, args.connect, allow_remote=args.allow_remote,
                       shared_memory=False if no_shm else None)
    deadline = time.monotonic() + args.seconds if args.seconds else float("inf")

    if args.cmd == "listen":
        g = ZenohFrameGrabber(args.robot, config=cfg)
        with g:
            g.configure().activate()
            seq = -1
            while time.monotonic() < deadline:
                f = g.wait_for(seq, timeout_s=1.0)
                if f.seq > seq:
                    seq = f.seq
                    age_ms = (time.monotonic_ns() - f.t_ns) / 1e6
                    shape = None if f.image is None else f.image.shape
                    print(f"seq={f.seq} status={f.status.name} shape={shape} age={age_ms:.2f}ms", flush=True)
            c = g.counters
            print(f"received={c.received} lost={c.lost} malformed={c.dropped_malformed}", flush=True)
        return 0

    pub = FramePublisher(args.robot, config=cfg, use_shm=not args.no_shm)
    try:
        print(f"publishing on {pub.key} (shm: {'on' if pub.shm_active else pub.shm_reason})", flush=True)
        pub.wait_matching(timeout_s=min(5.0, args.seconds or 5.0))
        if args.synthetic:
            w, h = _parse_size(args.synthetic)
            period = 1.0 / args.fps
            t_next = time.monotonic()
            i = 0
            while time.monotonic() < deadline:
                img = np.full((h, w), i % 256, np.uint8)
                pub.publish(img, time.monotonic_ns())
                i += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
        else:
            from drivers.opencv_grabber import OpenCVGrabber

            g = OpenCVGrabber(args.video, playback="realtime", loop=args.loop, grayscale=args.gray)
            with g:
                g.configure().activate()
                seq = -1
                while time.monotonic() < deadline:
                    f = g.read()
                    if f.seq > seq and f.image is not None:
                        seq = f.seq
                        pub.publish(f.image, f.t_ns, f.seq)
                    elif g.eof:
                        break
                    time.sleep(0.002)
        print(f"published {dict(pub.stats)}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        pub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
