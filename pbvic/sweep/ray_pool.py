"""The Ray backend of ``pbvic sweep``: every run as a task on an existing Ray cluster (``--ray auto|HOST:PORT``).

This module imports without Ray (the CLI catches :class:`RayUnavailable` either way); Ray is imported by
:func:`run_on_ray` only. A driver that connects starts no cluster and no dashboard, and usage statistics are
off: nothing leaves the machine but the traffic to the cluster named.
"""

from __future__ import annotations

import logging
import os
import socket
import time

__all__ = ["RayUnavailable", "run_on_ray"]

#: the hint every "nothing answers" message ends with
_START_HINT = "start one with 'ray start --head'"

# The HTTP/2 client preface and an empty SETTINGS frame: a gRPC server (Ray's GCS) answers them with its own
# SETTINGS frame at once, before any RPC or authentication; a port that accepts and stays silent does not.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
_H2_SETTINGS = 0x04


class RayUnavailable(RuntimeError):
    """No Ray cluster to run on: ``ray`` is not installed, nothing answers at the address, or it refused us."""


def run_on_ray(address: str, fn, jobs: list[dict], on_result, connect_timeout_s: float = 10.0) -> None:
    """Run ``fn(job)`` for every job as a Ray task (one CPU each) on the cluster at ``address`` (``auto`` or
    ``HOST:PORT`` of its GCS) and call ``on_result(result)`` in this process as each task finishes.

    A task that fails in Ray (its worker died twice, an exception ``fn`` let out) is reported as
    ``{"index": job["index"], "error": "<type>: <message>"}``; it never raises out of here. Raises
    :class:`RayUnavailable` within ``connect_timeout_s`` (+ about a second) if nothing answers at ``address``.
    An exception from ``on_result`` propagates; the driver disconnects in every case.
    """
    # before Ray is imported: its driver reads these at import or at connection
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    try:
        import ray
    except ImportError:
        raise RayUnavailable("--ray needs the 'ray' package: pip install 'pbvic[ray]'") from None
    # Ray 2.61 starts clusters with token authentication (a driver without the token is refused); older have none
    auth_error = getattr(ray.exceptions, "AuthenticationError", ())

    gcs = _resolve(address)
    _probe(address, gcs, connect_timeout_s)
    try:
        # the resolved address, never "auto" or None: ray.init must not start a cluster of its own; the workers'
        # output stays in the cluster's logs (the sweep's progress bar owns this terminal)
        ray.init(address=gcs, log_to_driver=False, logging_level=logging.WARNING)
    except auth_error as exc:
        raise RayUnavailable(f"--ray {address}: the cluster refused this driver: {exc}") from None
    except (ConnectionError, RuntimeError) as exc:
        raise RayUnavailable(f"--ray {address}: could not connect to the Ray cluster at {gcs}: {exc}") from None
    try:
        # a worker that dies is tried once more, as the local pool does; an exception is not (fn returns them)
        task = ray.remote(num_cpus=1, max_retries=1, retry_exceptions=False)(fn)
        index_of = {task.remote(job): job["index"] for job in jobs}
        pending = list(index_of)
        while pending:
            [ref], pending = ray.wait(pending, num_returns=1)  # completion order: results stream back
            try:
                result = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - a task's failure is its run's result, not the sweep's end
                result = {"index": index_of[ref], "error": _describe(exc)}
            on_result(result)
    finally:
        ray.shutdown()  # disconnects this driver; the cluster stays up


def _resolve(address: str) -> str:
    """``HOST:PORT`` of the GCS that ``ray.init(address=...)`` would connect to: for ``auto``, RAY_ADDRESS,
    the cluster last started on this machine or its one running GCS; for a loopback host, Ray's node address."""
    try:
        from ray._private.services import canonicalize_bootstrap_address
    except ImportError:  # a private helper of Ray 2.x: without it, take the address as given
        canonicalize_bootstrap_address = None
    if address == "auto":
        try:
            gcs = (canonicalize_bootstrap_address("auto") if canonicalize_bootstrap_address
                   else os.environ.get("RAY_ADDRESS") or _read_current_cluster())
        except ConnectionError:  # Ray's own "could not find any running Ray instance"
            gcs = None
        if not gcs:
            raise RayUnavailable(f"--ray auto: no running Ray cluster found on this machine ({_START_HINT}, "
                                 f"or give its HOST:PORT)")
        return gcs
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayUnavailable(f"--ray {address}: expected 'auto' or HOST:PORT of a Ray cluster's GCS")
    if canonicalize_bootstrap_address is None:
        return address
    try:
        return canonicalize_bootstrap_address(address)
    except ValueError as exc:
        raise RayUnavailable(f"--ray {address}: {exc}") from None


def _read_current_cluster() -> str | None:
    """The address ``ray start`` records for ``auto`` (/tmp/ray/ray_current_cluster), if any."""
    try:
        with open("/tmp/ray/ray_current_cluster", encoding="utf-8") as f:
            return f.read().strip() or None
    except OSError:
        return None


def _probe(address: str, gcs: str, timeout_s: float) -> None:
    """Raise :class:`RayUnavailable` unless a gRPC server answers at ``gcs`` within ``timeout_s``.

    ``ray.init`` on an address where nothing listens, or where a port accepts and stays silent, blocks for
    minutes (Ray 2.61: over 5 min); a TCP connection and the HTTP/2 greeting show in milliseconds whether a
    GCS is there."""
    host, _, port = gcs.rpartition(":")
    host = host.strip("[]")  # an IPv6 address as Ray writes it
    shown = address if gcs == address else f"{address} ({gcs})"

    def dead(why: str = "") -> RayUnavailable:
        return RayUnavailable(f"--ray {shown}: no Ray cluster answers there within {timeout_s:g} s "
                              f"({why + '; ' if why else ''}{_START_HINT})")

    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as s:
            if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
                return  # a TLS cluster answers only a TLS handshake: the connection is all we check
            s.sendall(_H2_PREFACE)
            head = b""
            while len(head) < 9:  # a frame's header: length (3), type, flags, stream id (4)
                s.settimeout(max(0.01, deadline - time.monotonic()))
                chunk = s.recv(9 - len(head))
                if not chunk:
                    raise RayUnavailable(f"--ray {shown}: something listens there but closed the connection: "
                                         f"not a Ray cluster's GCS?")
                head += chunk
    except TimeoutError:  # socket.timeout too
        raise dead() from None
    except OSError as exc:  # refused, unreachable, a name that does not resolve
        raise dead(str(exc.strerror or exc).lower()) from None
    if head[3] != _H2_SETTINGS:
        raise RayUnavailable(f"--ray {shown}: something listens there but does not speak gRPC: "
                             f"not a Ray cluster's GCS?")


def _describe(exc: BaseException) -> str:
    """``<type>: <message>`` of a task's failure: for an exception raised inside the task, the original one
    (a RayTaskError's text is the whole remote traceback)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    return f"{type(exc).__name__}: {exc}"
