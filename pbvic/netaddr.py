"""What an address means, parsed, never guessed from its text: the one loopback test of the stack.

A host is loopback when it is an IP literal of this machine's loopback (``127.0.0.0/8``, ``::1``, an
IPv4-mapped ``::ffff:127.x.y.z``; IPv6 may be bracketed, ``[::1]``) or the name ``localhost``. Nothing is
resolved: ``127.example.com`` or ``127.0.0.1.evil`` are names another host's DNS answers, so not loopback.
"""

from __future__ import annotations

import ipaddress

__all__ = ["ip_literal", "is_loopback_host", "is_wildcard_host", "endpoint_host", "is_loopback_endpoint",
           "LOCAL_PROTOCOLS"]

#: Zenoh protocols that never leave the host (no address to judge)
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "shm", "vsock")


def ip_literal(host) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """``host`` as an IP address (IPv6 with or without brackets), or None when it is not a literal."""
    if not isinstance(host, str):
        return None
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        return None


def is_loopback_host(host) -> bool:
    """Whether ``host`` (an address literal or ``localhost``) names this machine's loopback."""
    if isinstance(host, str) and host.lower() == "localhost":
        return True
    ip = ip_literal(host)
    if ip is None:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


def is_wildcard_host(host) -> bool:
    """Whether binding ``host`` listens on every interface: empty, ``0.0.0.0`` or ``::``."""
    if host == "":
        return True
    ip = ip_literal(host)
    return ip is not None and ip.is_unspecified


def endpoint_host(endpoint: str) -> str:
    """The host of a ``<protocol>/<host>:<port>[?metadata][#config]`` endpoint (IPv6 keeps its brackets)."""
    address = endpoint.partition("/")[2]
    for sep in ("#", "?"):
        address = address.split(sep, 1)[0]
    return address.rsplit(":", 1)[0] if ":" in address else address


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a Zenoh endpoint stays on this host (a local protocol, or a loopback host)."""
    proto = endpoint.partition("/")[0]
    return proto in LOCAL_PROTOCOLS or is_loopback_host(endpoint_host(endpoint))
