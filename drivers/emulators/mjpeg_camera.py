"""Loopback emulator of an IP camera: MJPEG over HTTP (``multipart/x-mixed-replace``), as Axis, Mobotix,
ESP32-CAM, mjpg-streamer and most webcams-on-a-network serve it, so OpenCV's ``VideoCapture`` (FFmpeg's
``mpjpeg`` demuxer) opens ``http://127.0.0.1:PORT/video.mjpg`` live.

Wire format of ``GET /video.mjpg`` (RFC 2046 multipart, one JPEG per part, the stream never ends)::

    HTTP/1.0 200 OK
    Content-Type: multipart/x-mixed-replace; boundary=pbvicframe
                                                                  (then, per frame)
    --pbvicframe\\r\\n
    Content-Type: image/jpeg\\r\\n
    Content-Length: N\\r\\n
    X-Frame-Seq: 17\\r\\n          (what the camera counted; cameras send such headers, FFmpeg ignores them)
    X-Timestamp-Ns: 123...\\r\\n    (exposure stamp on the server's monotonic clock)
    \\r\\n
    <N bytes of JPEG>\\r\\n

``GET /snapshot.jpg`` answers the newest frame as one ``image/jpeg``; anything else is 404.

Like a real camera each client gets the newest frame only: a client that reads slower than the camera
produces skips frames (counted in ``counters["skipped"]``), it never gets a backlog from the server.
Frames come either pushed (``publish(image, t_ns, seq)``, the simulated cell's camera worker) or from a
``source`` callable that the server calls at ``fps`` (``source() -> image``; a synthetic pattern, a file).
JPEG encoding is once per frame (``cv2.imencode``), shared by every client.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

__all__ = ["MjpegCamera", "main"]

BOUNDARY = "pbvicframe"


class MjpegCamera:
    """An MJPEG-over-HTTP camera on ``host`` (loopback only) and ``port`` (0: a free one).

    ``source``: optional callable giving the next image (H×W grey or H×W×3 BGR uint8), called every
    ``1/fps`` s by the server's own thread; without it, frames come from :meth:`publish`. ``quality``: JPEG
    quality 1..100. ``path``: the stream's path. ``send_buffer``: the socket's send buffer per client (bytes,
    0: the kernel's; 64 KB like a camera's: a client that stops reading holds up at most a frame or two here).
    ``url`` is what a client opens. ``start()`` / ``stop()``.
    """

    def __init__(self, source=None, *, fps: float = 26.0, host: str = "127.0.0.1", port: int = 0,
                 path: str = "/video.mjpg", quality: int = 90, send_buffer: int = 64 * 1024):
        from drivers.udp_cyclic import check_loopback

        check_loopback(host)
        if not (fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        if not (1 <= int(quality) <= 100):
            raise ValueError(f"quality must be in 1..100, got {quality}")
        if not path.startswith("/"):
            raise ValueError(f"path must start with '/', got {path!r}")
        self.source, self.fps, self.host, self.path, self.quality = source, float(fps), host, path, int(quality)
        self.send_buffer = int(send_buffer)
        self._port = int(port)
        self._cond = threading.Condition()
        self._latest: tuple[int, int, bytes] | None = None  # (seq, t_ns, jpeg)
        self._seq = 0
        self._closed = threading.Event()
        self._threads: list[threading.Thread] = []
        self.http: ThreadingHTTPServer | None = None
        self.counters = Counter(published=0, encode_failed=0, clients=0, clients_now=0, sent=0, skipped=0,
                                disconnects=0, snapshots=0, not_found=0, source_errors=0)
        # the FramePublisher surface the simulated cell's camera worker reports
        self.shm_active, self.shm_reason = False, "mjpeg"

    @property
    def stats(self) -> Counter:
        return self.counters

    @property
    def port(self) -> int:
        return self.http.server_address[1] if self.http is not None else self._port

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}{self.path}"

    # --- frames -----------------------------------------------------------------------------------------
    def publish(self, image: np.ndarray, t_ns: int, seq: int | None = None) -> bool:
        """Encode ``image`` as JPEG and make it the newest frame (wakes every client). ``False`` if it cannot
        be encoded (wrong dtype/shape)."""
        import cv2

        try:
            ok, buf = cv2.imencode(".jpg", np.asarray(image), [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        except cv2.error:
            ok = False
        if not ok:
            self.counters["encode_failed"] += 1
            return False
        with self._cond:
            self._seq = int(seq) if seq is not None else self._seq + 1
            self._latest = (self._seq, int(t_ns), buf.tobytes())
            self.counters["published"] += 1
            self._cond.notify_all()
        return True

    def _wait_newer(self, after_seq: int, timeout_s: float):
        """The newest frame with seq != ``after_seq`` (a restart may go back), or None at timeout/close."""
        with self._cond:
            self._cond.wait_for(lambda: self._closed.is_set() or (self._latest is not None
                                                                  and self._latest[0] != after_seq), timeout_s)
            if self._closed.is_set() or self._latest is None or self._latest[0] == after_seq:
                return None
            return self._latest

    def _run_source(self) -> None:
        period = 1.0 / self.fps
        t_next = time.monotonic()
        while not self._closed.is_set():
            t_ns = time.monotonic_ns()
            try:
                img = self.source()
            except Exception:  # noqa: BLE001 - a failing source is counted; the stream stays up
                self.counters["source_errors"] += 1
                img = None
            if img is not None:
                self.publish(img, t_ns)
            t_next += period
            wait = t_next - time.monotonic()
            if wait < -period:  # fell behind (a stalled machine): go on from now, no burst
                t_next = time.monotonic()
            self._closed.wait(max(0.0, wait))

    # --- lifecycle ---------------------------------------------------------------------------------------
    def start(self) -> "MjpegCamera":
        cam = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def log_message(self, *args) -> None:  # quiet: counted instead
                pass

            def do_GET(self) -> None:
                route = self.path.split("?", 1)[0]
                if route == cam.path:
                    cam._stream(self)
                elif route == "/snapshot.jpg":
                    cam._snapshot(self)
                else:
                    cam.counters["not_found"] += 1
                    self.send_error(404, "no such stream")

        self.http = ThreadingHTTPServer((self.host, self._port), Handler)
        self.http.daemon_threads = True
        self._threads = [threading.Thread(target=self.http.serve_forever, kwargs={"poll_interval": 0.05},
                                          name="mjpeg-http", daemon=True)]
        if self.source is not None:
            self._threads.append(threading.Thread(target=self._run_source, name="mjpeg-source", daemon=True))
        for t in self._threads:
            t.start()
        return self

    def _stream(self, h: BaseHTTPRequestHandler) -> None:
        if self.send_buffer:  # a camera's small buffers: a slow client waits for the newest frame, not a backlog
            h.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer)
        h.send_response(200)
        h.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        h.send_header("Cache-Control", "no-cache, no-store")
        h.send_header("Connection", "close")
        h.end_headers()
        self.counters["clients"] += 1
        self.counters["clients_now"] += 1
        last = None
        try:
            while not self._closed.is_set():
                frame = self._wait_newer(last, 0.5)
                if frame is None:
                    continue
                seq, t_ns, jpeg = frame
                if last is not None and seq > last + 1:
                    self.counters["skipped"] += seq - last - 1
                last = seq
                h.wfile.write(
                    f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n"
                    f"X-Frame-Seq: {seq}\r\nX-Timestamp-Ns: {t_ns}\r\n\r\n".encode("ascii") + jpeg + b"\r\n")
                h.wfile.flush()
                self.counters["sent"] += 1
        except (BrokenPipeError, ConnectionResetError, OSError):
            self.counters["disconnects"] += 1
        finally:
            self.counters["clients_now"] -= 1

    def _snapshot(self, h: BaseHTTPRequestHandler) -> None:
        latest = self._latest
        if latest is None:
            h.send_error(503, "no frame yet")
            return
        self.counters["snapshots"] += 1
        h.send_response(200)
        h.send_header("Content-Type", "image/jpeg")
        h.send_header("Content-Length", str(len(latest[2])))
        h.end_headers()
        h.wfile.write(latest[2])

    def stop(self) -> None:
        self._closed.set()
        with self._cond:
            self._cond.notify_all()
        if self.http is not None:
            self.http.shutdown()
            self.http.server_close()
        for t in self._threads:
            t.join(timeout=2.0)

    close = stop  # the FramePublisher surface

    def __enter__(self):
        return self.start() if self.http is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


def moving_pattern(width: int = 640, height: int = 480):
    """A synthetic source: a grey ramp with a bright square that moves one step per frame (each frame
    differs, so a viewer sees freezes)."""
    base = np.tile(np.linspace(40, 120, width, dtype=np.uint8), (height, 1))
    k = [0]

    def source() -> np.ndarray:
        img = base.copy()
        x = (k[0] * 8) % (width - 40)
        img[height // 2 - 20:height // 2 + 20, x:x + 40] = 255
        k[0] += 1
        return img

    return source


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.emulators.mjpeg_camera", description=__doc__.split("\n")[0])
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--fps", type=float, default=26.0)
    ap.add_argument("--size", default="640x480", help="WxH of the synthetic pattern")
    ap.add_argument("--seconds", type=float, default=10.0)
    a = ap.parse_args(argv)
    w, _, h = a.size.partition("x")
    with MjpegCamera(moving_pattern(int(w), int(h)), fps=a.fps, port=a.port) as cam:
        print(json.dumps({"url": cam.url, "port": cam.port}), flush=True)
        time.sleep(a.seconds)
    print(json.dumps(dict(cam.counters)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
