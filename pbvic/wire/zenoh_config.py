"""Loopback-safe Zenoh session configs for pbvic's processes and tools.

:func:`zenoh_config` builds a ``zenoh.Config`` from explicit endpoints only: multicast scouting and gossip
are off, so a session finds nothing that was not named, and endpoints that are not loopback are refused
unless the deployment asks for them (``allow_remote``). Optional user/password authentication
(``transport/auth/usrpwd``, RUNTIME.md §1) prepares the shipped access-control configs.

``connect_timeout_s`` makes opening the session fail (``zenoh.ZError``) when a connect endpoint does not
answer in that time: zenoh's own ``connect/timeout_ms`` with ``connect/exit_on_failure`` (measured with
zenoh 1.10.2: with it, peer and client sessions need *every* connect endpoint; without it a peer opens at
once and keeps retrying in the background, and a client waits ~10 s on a silent listener).

:func:`credentials_from_env` reads the identity a supervisor hands its children (``PBVIC_ZENOH_USER`` and
``PBVIC_ZENOH_PASSWORD_FILE``, the file holding the password on its first line).

:func:`message_size_limit` is the ``extra`` entry that bounds what a session accepts: zenoh's
``transport/link/rx/max_message_size`` is the defragmentation buffer (default 1 GiB), and a larger message is
dropped by zenoh before any Python code sees it. A message up to one batch (64 KiB) is never fragmented and
always passes; pbvic's largest own message is ``ControlRows`` (16 KiB); a session that carries or routes
camera images needs one frame.

(``drivers/zenoh_frames.py`` re-exports this; pbvic never imports drivers.)
"""

from __future__ import annotations

import json
import math
import os
import socket
from collections.abc import Sequence

from pbvic.netaddr import is_loopback_endpoint

__all__ = ["MODES", "zenoh_config", "tls_entries", "is_loopback", "check_endpoint", "free_tcp_port", "credentials_from_env",
           "USER_ENV", "PASSWORD_FILE_ENV", "message_size_limit"]

USER_ENV = "PBVIC_ZENOH_USER"
PASSWORD_FILE_ENV = "PBVIC_ZENOH_PASSWORD_FILE"


def credentials_from_env(environ=None) -> dict:
    """``{"user": …, "password": …}`` from the environment (both None if ``PBVIC_ZENOH_USER`` is unset);
    ValueError if the password file is unreadable or empty."""
    env = os.environ if environ is None else environ
    user = env.get(USER_ENV)
    if not user:
        return {"user": None, "password": None}
    path = env.get(PASSWORD_FILE_ENV, "")
    try:
        with open(path, encoding="utf-8") as f:
            password = f.readline().strip()
    except OSError as exc:
        raise ValueError(f"{PASSWORD_FILE_ENV}={path!r}: cannot read the password of user {user!r}: "
                         f"{exc.strerror}") from None
    if not password:
        raise ValueError(f"{PASSWORD_FILE_ENV}={path!r}: empty password for user {user!r}")
    return {"user": user, "password": password}


MODES = ("peer", "client", "router")


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it looks like ``<proto>/<address>`` (e.g. ``tcp/127.0.0.1:7447``), else ValueError."""
    if not isinstance(endpoint, str) or "/" not in endpoint or endpoint.startswith("/") or endpoint.endswith("/"):
        raise ValueError(f"bad zenoh endpoint {endpoint!r}; expected e.g. tcp/127.0.0.1:7447")
    return endpoint


def is_loopback(endpoint: str) -> bool:
    """Whether ``endpoint`` stays on this host (loopback address, unix socket, shared memory)."""
    return is_loopback_endpoint(check_endpoint(endpoint))


def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 right now (tests, benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    mode: str = "peer",
    connect_timeout_s: float | None = None,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: str | None = None,
    multicast_scouting: bool = False,
    gossip: bool = False,
    shared_memory: bool | None = None,
    allow_remote: bool = False,
    extra: dict | None = None,
):
    """A ``zenoh.Config`` with explicit endpoints (at least one of ``listen``/``connect``).

    mode: ``peer``, ``client`` or ``router``; a client needs a ``connect`` endpoint.
    connect_timeout_s: open fails if a connect endpoint does not answer within this time (see module doc);
      ``None`` keeps zenoh's default (a peer retries in the background for ever).
    user, password: credentials this session presents (both or neither); dictionary_file: the
      ``user:password`` file a listening session checks (RUNTIME.md §1).
    shared_memory: force ``transport/shared_memory/enabled``; ``None`` keeps zenoh's default.
    allow_remote: allow endpoints that are not loopback (a deployment's explicit choice).
    extra: further ``{json_path: value}`` entries (e.g. ``{"access_control": {...}}``).
    """
    import zenoh

    listen, connect = list(listen), list(connect)
    if mode not in MODES:
        raise ValueError(f"zenoh mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if not listen and not connect:
        raise ValueError("zenoh: give explicit listen and/or connect endpoints (no discovery by default)")
    if mode == "client" and not connect:
        raise ValueError("zenoh mode client: needs a connect endpoint (a client only reaches what it connects to)")
    for ep in listen + connect:
        check_endpoint(ep)
        if not allow_remote and not is_loopback(ep):
            raise ValueError(f"zenoh endpoint {ep!r} is not loopback; allow remote endpoints explicitly to open it")
    if (user is None) != (password is None):
        raise ValueError("zenoh usrpwd: give both user and password, or neither")
    if user is not None and (not user or not password or ":" in user):
        raise ValueError("zenoh usrpwd: user and password must be non-empty and the user must not contain ':'")
    if connect_timeout_s is not None and not (math.isfinite(connect_timeout_s) and connect_timeout_s > 0):
        raise ValueError(f"zenoh connect_timeout_s: expected a positive number of seconds, got {connect_timeout_s!r}")

    entries: dict = {
        "mode": mode,
        "listen/endpoints": listen,
        "connect/endpoints": connect,
        "scouting/multicast/enabled": bool(multicast_scouting),
        "scouting/gossip/enabled": bool(gossip),
    }
    if connect and connect_timeout_s is not None:
        entries["connect/timeout_ms"] = max(1, int(round(connect_timeout_s * 1000)))
        entries["connect/exit_on_failure"] = True
    if shared_memory is not None:
        entries["transport/shared_memory/enabled"] = bool(shared_memory)
    if user is not None:
        entries["transport/auth/usrpwd/user"] = user
        entries["transport/auth/usrpwd/password"] = password
    if dictionary_file is not None:
        entries["transport/auth/usrpwd/dictionary_file"] = str(dictionary_file)
    entries.update(extra or {})
    cfg = zenoh.Config()
    for k, v in entries.items():
        cfg.insert_json5(k, json.dumps(v))
    return cfg


def tls_entries(root_ca: str | None = None, certificate: str | None = None, private_key: str | None = None,
                client_auth: bool = False) -> dict:
    """The ``transport/link/tls`` entries of a session with ``tls/`` endpoints, for :func:`zenoh_config`'s
    ``extra`` (zenoh 1.10.2 keys, checked on loopback: tests/test_tls.py).

    root_ca: the CA a connector checks the server's certificate against (and, with ``client_auth``, a
      listener the clients'); certificate, private_key: what this session presents, as a listener (the server
      certificate) and, with ``client_auth``, as a connector too; client_auth: mutual TLS.
    """
    if (certificate is None) != (private_key is None):
        raise ValueError("zenoh tls: give both the certificate and its private key, or neither")
    if client_auth and (root_ca is None or certificate is None):
        raise ValueError("zenoh tls client_auth: needs the root CA and this session's certificate and key")
    base = "transport/link/tls/"
    out: dict = {}
    if root_ca is not None:
        out[base + "root_ca_certificate"] = str(root_ca)
    if certificate is not None:
        out[base + "listen_certificate"] = str(certificate)
        out[base + "listen_private_key"] = str(private_key)
        if client_auth:
            out[base + "connect_certificate"] = str(certificate)
            out[base + "connect_private_key"] = str(private_key)
    if client_auth:
        out[base + "enable_mtls"] = True
    return out


def message_size_limit(frame_pixels: int = 0) -> dict:
    """``{"transport/link/rx/max_message_size": bytes}`` (for ``zenoh_config(extra=…)``) for a session that
    carries camera frames of at most ``frame_pixels`` (width × height; 0: no images): one frame of 4 bytes a
    pixel (the most the frame codec sends in practice, BGRA or float32 grey) and its 40-byte header, rounded
    up to a KiB; at least one batch (64 KiB), below which zenoh does not fragment and the limit has no say."""
    need = 40 + 4 * int(frame_pixels)
    return {"transport/link/rx/max_message_size": max(65536, -(-need // 1024) * 1024)}
