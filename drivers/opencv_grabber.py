"""Frame grabber on OpenCV's ``VideoCapture``: V4L2 devices, GStreamer pipelines (where the build has it),
network streams (IP cameras), video files and image sequences, behind :class:`pbvic.interfaces.FrameGrabber`.

Sources (``kind="auto"`` guesses from ``source``)::

    OpenCVGrabber(0)                                   # V4L2 device index      -> kind "v4l2"
    OpenCVGrabber("/dev/video2")                       # V4L2 device path       -> kind "v4l2"
    OpenCVGrabber("videotestsrc ! videoconvert ! appsink")   # contains "!"     -> kind "gstreamer"
    OpenCVGrabber("http://cam.local/video.mjpg", latency_s=0.03)  # a URL    -> kind "stream"
    OpenCVGrabber("run.avi", playback="realtime")      # existing file           -> kind "file"
    OpenCVGrabber("f_%04d.png", timestamps_csv="t.csv")  # printf pattern       -> kind "images"

Time stamps (``CameraFrame.t_ns`` = exposure time on ``self.clock``, monotonic ns):

* V4L2: ``CAP_PROP_POS_MSEC`` is the kernel buffer stamp, CLOCK_MONOTONIC ms (PROTOCOLS.md §4.2); mapped
  onto ``self.clock`` with the offset between the two measured at activation (zero for the default
  :class:`~pbvic.interfaces.MonotonicClock`). A zero/implausible stamp falls back to the grab time
  (counted in ``counters.extra["ts_fallback"]``).
* GStreamer: buffer PTS relative to the first frame, anchored at the first frame's arrival.
* Network streams (``http://`` MJPEG, ``rtsp://``, … through FFmpeg): the arrival time (when ``grab``
  returned) minus ``latency_s``, the camera's exposure-to-network delay (measure it once, e.g. film a
  clock; default 0). FFmpeg's ``CAP_PROP_POS_MSEC`` means nothing here: the ``mpjpeg`` demuxer invents
  a 25 fps PTS (0, 40, 80 ms …) whatever the camera's rate [tested].
* Files: the frame's PTS plus a start stamp (``start_ns``, default ``clock.now_ns()`` at ``activate``).
* Image sequences: the sidecar CSV (``timestamps_csv``), relative to its first row plus the start stamp,
  or taken as they are with ``absolute_timestamps=True``; without a CSV, ``index / fps``.

Playback of files and image sequences:

* ``playback="realtime"``: a grab thread paces the file at its own time stamps (native fps) and keeps only
  the freshest frame, like a live camera; ``read`` judges age as for a live camera (OK / STALE / LOST).
* ``playback="fast"`` ("as fast as read", for replays): no thread; every ``read`` decodes the next frame
  and returns it ``OK`` with its recorded stamp; age is not judged.

Live sources (V4L2, GStreamer, streams) always use the grab thread with ``CAP_PROP_BUFFERSIZE=1`` (OpenCV's
V4L2 backend queues 4 buffers otherwise, PROTOCOLS.md §4.3), so the latest frame is never older than a period.
A network stream has no such property: what a reader leaves unread waits in the TCP buffers (measured
with the MJPEG emulator: a reader idle for 1 s then gets the frame of 1 s ago, not the newest), so the grab
thread reads every frame as it comes and ``read`` gives the newest. A stream that ends or breaks is
opened again (every ``reconnect_s``, counted in ``extra["reconnects"]``); meanwhile ``read`` ages the last
frame out (STALE, then LOST). The open and each read time out after ``timeout_s`` (FFmpeg's own default
is 30 s).

``wait_for(after_seq, timeout_s)`` (the :class:`~pbvic.interfaces.FrameGrabber` method) sleeps until the
grab thread has stored a newer frame; with ``playback="fast"`` each call decodes the next frame.

Dropped frames: a gap of more than 1.5 nominal periods between consecutive stamps counts
``round(gap/period) - 1`` lost frames; where a frame counter exists (the CSV's ``frame`` column) the counter
gap is used instead. Both go to ``counters.lost`` (one of them, never both) and ``seq`` advances by the
frames lost, so ``seq`` estimates the camera's own frame number. Frames replaced by a newer one before any
``read`` saw them are counted in ``counters.extra["overwritten"]`` (freshest-frame semantics, not a fault).

End of a file/sequence: ``read`` returns ``LOST`` (``image=None``, last ``t_ns``/``seq``), or with
``loop=True`` playback starts again with stamps continuing one period after the last frame.

Errors: a missing file/CSV raises ``FileNotFoundError`` in ``configure``; an unopenable device or file
raises :class:`CaptureOpenError`; a configuration this build cannot honour (GStreamer on the pip wheel, a
bad CSV, bad parameters) raises :class:`CaptureConfigError`. ``read`` never raises.
"""

from __future__ import annotations

import csv
import glob
import logging
import math
import os
import re
import threading
import time

import numpy as np

from pbvic.interfaces import Clock, FrameGrabber
from pbvic.types import CameraFrame, Status

try:  # imported lazily-safe: the module can be imported for its errors without OpenCV
    import cv2
except ImportError:  # pragma: no cover
    cv2 = None

__all__ = [
    "OpenCVGrabber",
    "CaptureConfigError",
    "CaptureOpenError",
    "gstreamer_available",
    "read_timestamps_csv",
]

log = logging.getLogger("pbvic.camera")

KINDS = ("auto", "v4l2", "gstreamer", "stream", "file", "images")
#: sources FFmpeg opens as network streams (kind "stream")
STREAM_SCHEMES = ("http://", "https://", "rtsp://", "rtsps://", "rtmp://", "tcp://", "udp://", "srt://")
PLAYBACKS = ("realtime", "fast")
_PATTERN = re.compile(r"%0?\d*d")


class CaptureConfigError(ValueError):
    """The grabber's configuration cannot be honoured (unsupported backend, bad CSV, bad parameter)."""


class CaptureOpenError(OSError):
    """The device or file exists (or was named) but OpenCV cannot open or decode it."""


def gstreamer_available() -> bool:
    """Whether this OpenCV build has GStreamer compiled in (``cv2.getBuildInformation()``).

    The PyPI wheels report ``GStreamer: NO`` although ``videoio_registry`` lists a GSTREAMER slot."""
    if cv2 is None:
        return False
    m = re.search(r"^\s*GStreamer:\s*(\S+)", cv2.getBuildInformation(), re.MULTILINE)
    return bool(m) and m.group(1).upper() != "NO"


def read_timestamps_csv(path: str) -> tuple[list[int], list[int] | None]:
    """Exposure stamps (ns) and optional frame counters from a sidecar CSV.

    With a header: a ``t_ns`` column (or ``t_s``/``t_ms``) and optionally ``frame`` (or ``seq``/``counter``).
    Without a header: one column ``t_ns``, or two columns ``frame,t_ns``. Stamps must be finite integers
    and non-decreasing; counters strictly increasing. Raises ``FileNotFoundError``/``CaptureConfigError``.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"timestamps CSV not found: {path}")
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r) and not r[0].startswith("#")]
    if not rows:
        raise CaptureConfigError(f"{path}: empty timestamps CSV")

    def _is_num(s: str) -> bool:
        try:
            float(s)
            return True
        except ValueError:
            return False

    header = None if all(_is_num(c) for c in rows[0]) else [c.strip().lower() for c in rows[0]]
    body = rows[1:] if header else rows
    scale = 1
    if header:
        t_col = next((header.index(k) for k in ("t_ns", "t_s", "t_ms") if k in header), None)
        if t_col is None:
            raise CaptureConfigError(f"{path}: header needs a t_ns (or t_s/t_ms) column, got {header}")
        scale = {"t_ns": 1, "t_s": 1_000_000_000, "t_ms": 1_000_000}[header[t_col]]
        c_col = next((header.index(k) for k in ("frame", "seq", "counter") if k in header), None)
    else:
        ncol = len(rows[0])
        if ncol == 1:
            t_col, c_col = 0, None
        elif ncol == 2:
            c_col, t_col = 0, 1
        else:
            raise CaptureConfigError(f"{path}: without a header give t_ns or frame,t_ns (got {ncol} columns)")
    stamps: list[int] = []
    counters: list[int] | None = [] if c_col is not None else None
    for lineno, r in enumerate(body, start=2 if header else 1):
        try:
            t = float(r[t_col]) * scale if scale != 1 else None
            t_ns = int(round(t)) if t is not None else int(r[t_col].strip())
            if t is not None and not math.isfinite(t):
                raise ValueError("non-finite")
            if counters is not None:
                counters.append(int(r[c_col].strip()))
        except (ValueError, IndexError, OverflowError) as exc:
            raise CaptureConfigError(f"{path}:{lineno}: bad row {r!r} ({exc})") from None
        if stamps and t_ns < stamps[-1]:
            raise CaptureConfigError(f"{path}:{lineno}: time stamps go backwards ({t_ns} < {stamps[-1]})")
        if counters is not None and len(counters) > 1 and counters[-1] <= counters[-2]:
            raise CaptureConfigError(f"{path}:{lineno}: frame counter not increasing")
        stamps.append(t_ns)
    if not stamps:
        raise CaptureConfigError(f"{path}: no time stamps")
    return stamps, counters


class OpenCVGrabber(FrameGrabber):
    """See the module docstring. Parameters:

    source: V4L2 index/path, GStreamer pipeline, stream URL, video file path, or image pattern (``f_%04d.png``).
    kind: ``"auto"`` | ``"v4l2"`` | ``"gstreamer"`` | ``"stream"`` | ``"file"`` | ``"images"``.
    grayscale: convert colour frames to ``H×W`` grey.
    playback: ``"realtime"`` (paced, freshest frame) or ``"fast"`` (next frame per ``read``); files/images.
    loop: restart files/sequences at the end instead of reporting ``LOST``.
    timestamps_csv: sidecar CSV of exposure stamps for an image sequence (see :func:`read_timestamps_csv`).
    absolute_timestamps: use the CSV stamps as they are (replay of a recording) instead of re-basing them.
    fps: nominal rate [Hz]; default the file's ``CAP_PROP_FPS``, else ``rate_hz`` (26).
    width, height: requested capture size for live sources (V4L2/GStreamer); ignored for files.
    buffer_size: ``CAP_PROP_BUFFERSIZE`` for live sources (1 = freshest).
    stale_after_s: age at which ``read`` says ``STALE`` (default 2.5 periods).
    lost_after_s: age at which ``read`` says ``LOST`` (default 1 s).
    start_ns: time base of files/sequences (default ``clock.now_ns()`` at ``activate``).
    latency_s: streams: exposure-to-arrival delay subtracted from the arrival stamp (default 0).
    timeout_s: streams: open and read timeout (default 5 s). reconnect_s: streams: wait before reopening.
    """

    def __init__(
        self,
        source: int | str,
        *,
        name: str = "camera",
        clock: Clock | None = None,
        kind: str = "auto",
        grayscale: bool = False,
        playback: str = "realtime",
        loop: bool = False,
        timestamps_csv: str | None = None,
        absolute_timestamps: bool = False,
        fps: float | None = None,
        width: int | None = None,
        height: int | None = None,
        buffer_size: int = 1,
        stale_after_s: float | None = None,
        lost_after_s: float = 1.0,
        start_ns: int | None = None,
        latency_s: float | None = None,
        timeout_s: float = 5.0,
        reconnect_s: float = 0.5,
    ):
        super().__init__(name, clock)
        if kind not in KINDS:
            raise CaptureConfigError(f"kind must be one of {KINDS}, got {kind!r}")
        if playback not in PLAYBACKS:
            raise CaptureConfigError(f"playback must be one of {PLAYBACKS}, got {playback!r}")
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise CaptureConfigError(f"fps must be positive, got {fps}")
        self.source = source
        self.kind = self._guess_kind(source) if kind == "auto" else kind
        self.grayscale = grayscale
        self.playback = playback
        self.loop = loop
        self.timestamps_csv = timestamps_csv
        self.absolute_timestamps = absolute_timestamps
        self._fps_arg = fps
        self.req_width, self.req_height = width, height
        self.buffer_size = buffer_size
        self._stale_arg = stale_after_s
        self.lost_after_s = lost_after_s
        self._start_arg = start_ns
        latency_s = 0.0 if latency_s is None else float(latency_s)
        if not (math.isfinite(latency_s) and 0.0 <= latency_s <= 1.0):
            raise CaptureConfigError(f"latency_s must be in [0, 1] s, got {latency_s}")
        if latency_s and self.kind != "stream":
            raise CaptureConfigError("latency_s applies to network streams only (V4L2 and files carry their stamps)")
        if not (timeout_s > 0 and reconnect_s >= 0):
            raise CaptureConfigError(f"timeout_s must be > 0 and reconnect_s >= 0, got {timeout_s}, {reconnect_s}")
        self.latency_ns = int(round(latency_s * 1e9))
        self.timeout_s, self.reconnect_s = float(timeout_s), float(reconnect_s)
        if self.live and playback == "fast":
            self.playback = "realtime"  # a live camera cannot be read faster than it runs
        self.counters.extra.update(
            overwritten=0, dropped_ts_gap=0, dropped_counter=0, grab_failures=0, ts_fallback=0,
            nonmonotonic=0, loops=0, eof=False, reconnects=0,
        )
        self._cap = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._latest: tuple[int, int, np.ndarray] | None = None  # (t_ns, seq, image)
        self._latest_read = True
        self._eof = False
        self._base_ns: int | None = None
        self._pending: tuple[np.ndarray, int, int | None] | None = None  # (image, rel_ns, counter)
        self._stamps: list[int] | None = None
        self._frame_counters: list[int] | None = None
        self._reset_stream_state()

    # --- properties ---------------------------------------------------------------------------------
    @property
    def live(self) -> bool:
        return self.kind in ("v4l2", "gstreamer", "stream")

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    @property
    def eof(self) -> bool:
        return self._eof

    @property
    def _absolute_stamps(self) -> bool:
        return self._stamps is not None and self.absolute_timestamps

    def _stamp(self, rel: int) -> int:
        return rel + self._loop_offset + (0 if self._absolute_stamps else self._base_ns)

    @staticmethod
    def _guess_kind(source) -> str:
        if isinstance(source, (int, np.integer)):
            return "v4l2"
        s = str(source)
        if s.lower().startswith(STREAM_SCHEMES):
            return "stream"
        if "!" in s:
            return "gstreamer"
        if s.startswith("/dev/video"):
            return "v4l2"
        if _PATTERN.search(s):
            return "images"
        return "file"

    def _reset_stream_state(self) -> None:
        self._index = 0  # frames taken from the current pass over the file
        self._seq = -1
        self._last_t: int | None = None
        self._last_counter: int | None = None
        self._last_rel = -1  # relative stamp of the last frame of this pass (files)
        self._loop_offset = 0
        self._gst_anchor: tuple[int, float] | None = None

    # --- lifecycle ----------------------------------------------------------------------------------
    def on_configure(self) -> None:
        if cv2 is None:  # pragma: no cover
            raise CaptureConfigError("OpenCV (cv2) is not installed")
        self._eof = False
        self.counters.extra["eof"] = False
        self._pending = None
        self._base_ns = None
        if self.kind == "images" and self.timestamps_csv is not None:
            self._stamps, self._frame_counters = read_timestamps_csv(self.timestamps_csv)
        elif self.timestamps_csv is not None:
            raise CaptureConfigError("timestamps_csv applies to image sequences only")
        self._cap = self._open()
        fps = self._fps_arg
        if fps is None and self.kind in ("file", "v4l2", "gstreamer"):  # a stream's CAP_PROP_FPS is made up
            f = self._cap.get(cv2.CAP_PROP_FPS)
            fps = f if math.isfinite(f) and 0 < f < 10_000 else None
        if fps is not None:
            self.rate_hz = float(fps)
        self.stale_after_s = self._stale_arg if self._stale_arg is not None else 2.5 / self.rate_hz
        w = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0)
        h = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        if w > 0 and h > 0:
            self.width, self.height = w, h
        self._reset_stream_state()

    def _open(self):
        src = self.source
        if self.kind == "v4l2":
            if isinstance(src, str) and not os.path.exists(src):
                raise FileNotFoundError(f"V4L2 device not found: {src}")
            index_or_path = int(src) if isinstance(src, (int, np.integer)) else src
            cap = cv2.VideoCapture(index_or_path, cv2.CAP_V4L2)
            if not cap.isOpened():
                cap.release()
                raise CaptureOpenError(f"cannot open V4L2 device {src!r} (busy, no permission or no such index)")
            self._set_live_props(cap)
            return cap
        if self.kind == "gstreamer":
            if not gstreamer_available():
                raise CaptureConfigError(
                    "this OpenCV build has no GStreamer (cv2.getBuildInformation(): 'GStreamer: NO'; the PyPI "
                    "opencv-python wheels never have it). Use a V4L2 device or a file, or run under a build "
                    "with GStreamer (e.g. Debian's python3-opencv)."
                )
            cap = cv2.VideoCapture(str(src), cv2.CAP_GSTREAMER)
            if not cap.isOpened():
                cap.release()
                raise CaptureOpenError(f"GStreamer pipeline did not start: {src!r}")
            self._set_live_props(cap)
            return cap
        if self.kind == "stream":
            ms = int(self.timeout_s * 1000)
            cap = cv2.VideoCapture(str(src), cv2.CAP_FFMPEG,
                                   [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms])
            if not cap.isOpened():
                cap.release()
                raise CaptureOpenError(f"OpenCV/FFMPEG cannot open the stream {src!r} within {self.timeout_s:g} s")
            return cap
        if self.kind == "file":
            if not os.path.isfile(str(src)):
                raise FileNotFoundError(f"video file not found: {src}")
            cap = cv2.VideoCapture(str(src), cv2.CAP_FFMPEG)
            if not cap.isOpened():
                cap.release()
                raise CaptureOpenError(f"OpenCV/FFMPEG cannot open video file {src!r}")
            return cap
        # images
        s = str(src)
        if not _PATTERN.search(s):
            raise CaptureConfigError(f"image sequence needs a printf pattern like f_%04d.png, got {s!r}")
        if not glob.glob(_PATTERN.sub("*", s)):
            raise FileNotFoundError(f"no image matches the sequence pattern {s!r}")
        cap = cv2.VideoCapture(s, cv2.CAP_IMAGES)
        if not cap.isOpened():
            cap.release()
            raise CaptureOpenError(f"OpenCV cannot open the image sequence {s!r} (numbering must be contiguous)")
        return cap

    def _set_live_props(self, cap) -> None:
        cap.set(cv2.CAP_PROP_BUFFERSIZE, int(self.buffer_size))
        if self.req_width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(self.req_width))
        if self.req_height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(self.req_height))
        if self._fps_arg:
            cap.set(cv2.CAP_PROP_FPS, float(self._fps_arg))

    def on_activate(self) -> None:
        if self._cap is None:
            raise CaptureOpenError("capture not open")
        now = self.clock.now_ns()
        # files: the next frame's relative stamp maps to now (or to start_ns on the first activation); on a
        # re-activation the time base moves by the pause, so no gap (and no false drop) appears
        old_base = self._base_ns
        if self._pending is not None:
            next_rel = self._pending[1]
        else:
            next_rel = self._last_rel + self.period_ns if self._last_rel >= 0 else 0
        if self._start_arg is not None and self._last_rel < 0:
            self._base_ns = int(self._start_arg)
        else:
            self._base_ns = now - next_rel - self._loop_offset
        if self.live:
            self._last_t = None  # what the camera did while we were not grabbing is not a drop
        elif self._last_t is not None and old_base is not None and not self._absolute_stamps:
            self._last_t += self._base_ns - old_base
        self._mono_offset = now - time.monotonic_ns()  # V4L2 stamps are CLOCK_MONOTONIC
        self._stop.clear()
        if self.live or self.playback == "realtime":
            self._thread = threading.Thread(target=self._run, name=f"{self.name}-grab", daemon=True)
            self._thread.start()

    @property
    def _join_s(self) -> float:
        # the grab thread may sit in a stream's read until its timeout: the capture is released only after it
        return 2.0 + (self.timeout_s if self.kind == "stream" else 0.0)

    def on_deactivate(self) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            t.join(timeout=self._join_s)

    def on_error(self) -> None:
        self._stop.set()

    def on_close(self) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None and t is not threading.current_thread():
            t.join(timeout=self._join_s)
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception:  # noqa: BLE001
                pass

    # --- frame acquisition --------------------------------------------------------------------------
    def _restart_pass(self) -> bool:
        """At the end of a file: rewind for ``loop``; returns False at a real end."""
        if not self.loop or self._index == 0:
            return False
        self._loop_offset += self._last_rel + self.period_ns
        self._index = 0
        self._last_rel = -1
        self.counters.extra["loops"] += 1
        try:
            self._cap.release()
        except Exception:  # noqa: BLE001
            pass
        self._cap = self._open()
        return True

    def _reconnect(self) -> None:
        """A stream ended or broke: open it again (every ``reconnect_s``) until it is back or we stop."""
        log.warning("%s: the stream %s ended or broke (no frame within %g s): opening it again", self.name,
                    self.source, self.timeout_s)
        while not self._stop.wait(self.reconnect_s):
            try:
                cap = self._open()
            except (CaptureOpenError, OSError):
                continue
            old, self._cap = self._cap, cap
            try:
                old.release()
            except Exception:  # noqa: BLE001
                pass
            self.counters.extra["reconnects"] += 1
            self._last_t = None  # the time the stream was away is not a run of dropped frames
            return

    def _next(self) -> tuple[np.ndarray, int, int | None] | None:
        """Decode the next frame: (image, t_ns, frame counter or None); None at the end of a file."""
        cap = self._cap
        if self.live:
            if not cap.grab():
                self.counters.extra["grab_failures"] += 1
                return None
            t_grab = self.clock.now_ns()
            ok, img = cap.retrieve()
            if not ok or img is None:
                self.counters.extra["grab_failures"] += 1
                return None
            if self.kind == "stream":
                return img, t_grab - self.latency_ns, None
            pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            if self.kind == "v4l2":
                t = int(pos_ms * 1e6) + self._mono_offset if math.isfinite(pos_ms) and pos_ms > 0 else -1
                if t < 0 or abs(t_grab - t) > 1_000_000_000:  # no stamp, or not CLOCK_MONOTONIC
                    self.counters.extra["ts_fallback"] += 1
                    t = t_grab
            else:  # gstreamer: PTS relative to the first frame, anchored at its arrival
                if not (math.isfinite(pos_ms) and pos_ms >= 0):
                    self.counters.extra["ts_fallback"] += 1
                    t = t_grab
                else:
                    if self._gst_anchor is None:
                        self._gst_anchor = (t_grab, pos_ms)
                    t = self._gst_anchor[0] + int((pos_ms - self._gst_anchor[1]) * 1e6)
            return img, t, None

        ok, img = cap.read()
        if not ok or img is None:
            if self._restart_pass():
                ok, img = self._cap.read()
            if not ok or img is None:
                return None
        i = self._index
        self._index += 1
        counter = None
        if self.kind == "file":
            pos_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
            rel = int(round(pos_ms * 1e6)) if math.isfinite(pos_ms) and pos_ms >= 0 else -1
            if rel < 0 or (rel == 0 and i > 0) or rel < self._last_rel:
                self.counters.extra["ts_fallback"] += 1
                rel = i * self.period_ns if self._last_rel < 0 else self._last_rel + self.period_ns
        elif self._stamps is not None:
            if i < len(self._stamps):
                rel = self._stamps[i] - (0 if self.absolute_timestamps else self._stamps[0])
                if self._frame_counters is not None:
                    counter = self._frame_counters[i]
            else:  # more images than CSV rows
                self.counters.extra["ts_fallback"] += 1
                rel = self._last_rel + self.period_ns
        else:
            rel = i * self.period_ns
        self._last_rel = rel
        return img, self._stamp(rel), counter

    def _account(self, t: int, counter: int | None) -> int:
        """Drop detection; returns the new frame's seq."""
        lost_ts = 0
        if self._last_t is not None:
            dt = t - self._last_t
            if dt <= 0:
                self.counters.extra["nonmonotonic"] += 1
            elif dt > 1.5 * self.period_ns:
                lost_ts = max(1, int(round(dt / self.period_ns)) - 1)
                self.counters.extra["dropped_ts_gap"] += lost_ts
        if counter is not None and self._last_counter is not None:
            lost = max(0, counter - self._last_counter - 1)
            self.counters.extra["dropped_counter"] += lost
        else:
            lost = lost_ts
        self.counters.lost += lost
        self._last_t = t
        if counter is not None:
            self._last_counter = counter
            seq = counter
        else:
            seq = self._seq + 1 + lost
        self._seq = seq
        return seq

    def _convert(self, img: np.ndarray) -> np.ndarray:
        if self.grayscale and img.ndim == 3:
            code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            img = cv2.cvtColor(img, code)
        img = np.ascontiguousarray(img)
        img.setflags(write=False)
        return img

    def _take(self) -> bool:
        nxt = self._next()
        if nxt is None:
            return False
        img, t, counter = nxt
        seq = self._account(t, counter)
        frame = (t, seq, self._convert(img))
        with self._lock:
            if self._latest is not None and not self._latest_read:
                self.counters.extra["overwritten"] += 1
            self._latest = frame
            self._latest_read = False
        self.counters.received += 1
        self.notify_frame()
        return True

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.live:
                    if not self._take():
                        if self.kind == "stream":
                            self._reconnect()
                        else:
                            self._stop.wait(0.005)  # device hiccup: retry; read() ages the last frame out
                    continue
                if self._pending is not None:  # the frame being paced when we were deactivated
                    img, rel, counter = self._pending
                    self._pending = None
                    nxt = (img, self._stamp(rel), counter)
                else:
                    nxt = self._next()
                if nxt is None:
                    # the stream is gone when the next frame is due and does not come: the last frame stays
                    # readable for one period, as it would from a camera
                    if self._last_t is not None:
                        while not self._stop.is_set():
                            wait = (self._last_t + self.period_ns - self.clock.now_ns()) / 1e9
                            if wait <= 0:
                                break
                            self._stop.wait(min(wait, 0.05))
                    self._eof = True
                    self.counters.extra["eof"] = True
                    return
                img, t, counter = nxt
                img = self._convert(img)
                # pace: release the frame at its exposure stamp (native fps)
                while not self._stop.is_set():
                    wait = (t - self.clock.now_ns()) / 1e9
                    if wait <= 0:
                        break
                    self._stop.wait(min(wait, 0.05))
                if self._stop.is_set():  # deactivated while pacing: deliver this frame after re-activation
                    self._pending = (img, self._last_rel, counter)
                    return
                seq = self._account(t, counter)
                with self._lock:
                    if self._latest is not None and not self._latest_read:
                        self.counters.extra["overwritten"] += 1
                    self._latest = (t, seq, img)
                    self._latest_read = False
                self.counters.received += 1
                self.notify_frame()
        except Exception as exc:  # noqa: BLE001 - the thread reports through the lifecycle, never dies silently
            log.exception("%s: grab thread failed", self.name)
            self.fail(f"grab thread: {exc}")

    # --- real-time surface --------------------------------------------------------------------------
    def read(self) -> CameraFrame:
        """Latest frame: OK / STALE / LOST (never raises, never blocks; ``playback="fast"`` decodes one
        frame per call)."""
        try:
            if self.playback == "fast" and not self.live and self.active and not self._eof:
                if not self._take():
                    self._eof = True
                    self.counters.extra["eof"] = True
                else:
                    with self._lock:
                        t, seq, img = self._latest
                        self._latest_read = True
                    return CameraFrame(t_ns=t, seq=seq, status=Status.OK, image=img)
            with self._lock:
                latest = self._latest
                self._latest_read = True
            if latest is None:
                self.counters.stale_reads += 1
                return CameraFrame(t_ns=-1, seq=-1, status=Status.ERROR if self.error else Status.LOST)
            t, seq, img = latest
            if self.error is not None and not self.active:
                self.counters.stale_reads += 1
                return CameraFrame(t_ns=t, seq=seq, status=Status.ERROR)
            if self._eof or not self.active:
                self.counters.stale_reads += 1
                return CameraFrame(t_ns=t, seq=seq, status=Status.LOST)
            if self.playback == "fast" and not self.live:
                return CameraFrame(t_ns=t, seq=seq, status=Status.OK, image=img)  # pragma: no cover
            age = self.clock.now_ns() - t
            if age > self.lost_after_s * 1e9:
                self.counters.stale_reads += 1
                return CameraFrame(t_ns=t, seq=seq, status=Status.LOST)
            status = Status.STALE if age > self.stale_after_s * 1e9 else Status.OK
            if status is not Status.OK:
                self.counters.stale_reads += 1
            return CameraFrame(t_ns=t, seq=seq, status=status, image=img)
        except Exception:  # noqa: BLE001 - read never raises
            self.counters.stale_reads += 1
            return CameraFrame(t_ns=-1, seq=-1, status=Status.ERROR)
