"""``pbvic certs make DIR --host NAME… [--client NAME…]``: a cell's certificate authority and the
certificates of its hosts, for Zenoh's TLS transport (``[zenoh] tls_*``, pbvic/config/deployment.py).

It runs ``openssl`` (Debian's package openssl; no Python dependency), the same steps an administrator can
type (README, "Running as a service")::

    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out ca.key         # chmod 600
    openssl req -x509 -new -key ca.key -subj "/CN=pbvic cell CA" -days 3650 -out ca.pem \\
        -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out robot.key      # chmod 600
    openssl req -new -key robot.key -subj /CN=robot | openssl x509 -req -CA ca.pem -CAkey ca.key \\
        -days 825 -extfile ext.cnf -out robot.pem   # ext.cnf: subjectAltName=DNS:robot (IP:… for an address)

In ``DIR`` (created mode 0700): ``ca.pem`` (every host's ``tls_root_ca``), ``ca.key`` (keep it off the
robot), and ``NAME.pem``/``NAME.key`` per host (a server's ``tls_certificate``/``tls_private_key``) and per
client (with ``tls_client_auth``). Keys are written as new files, mode 0600. An existing CA in ``DIR`` is
used again (to add a host later); an existing host's files are never overwritten.
"""

from __future__ import annotations

import ipaddress
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["CertError", "make_certs"]

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9.-]{0,252}")
_KEY = ["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256"]


class CertError(RuntimeError):
    """The certificates cannot be made as asked; the message says why."""


def _openssl(*args: str, stdin: bytes | None = None) -> bytes:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertError("openssl not found (Debian: apt-get install openssl)")
    r = subprocess.run([exe, *args], input=stdin, capture_output=True, timeout=60)
    if r.returncode != 0:
        raise CertError(f"openssl {args[0]} failed: {r.stderr.decode(errors='replace').strip()}")
    return r.stdout


def _new_file(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _san(name: str) -> str:
    try:
        return f"IP:{ipaddress.ip_address(name)}"
    except ValueError:
        return f"DNS:{name}"


def make_certs(out_dir: str | Path, hosts: list[str], clients: list[str] = (), days: int = 825) -> list[str]:
    """Make (or reuse) the CA in ``out_dir`` and a certificate per host and client; what was done, a line each."""
    out = Path(out_dir)
    names = list(hosts) + list(clients)
    if not hosts:
        raise CertError("--host: give at least one host name or address (the robot PC's, as clients connect to it)")
    for n in names:
        if not _NAME.fullmatch(n):
            raise CertError(f"{n!r}: expected a host name or an IP address")
    if len(set(names)) != len(names):
        raise CertError("a name is given twice")
    for n in names:
        for ext in ("pem", "key"):
            if (out / f"{n}.{ext}").exists():
                raise CertError(f"{out / f'{n}.{ext}'} exists: remove it to make a new one (never overwritten)")
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    done = []
    ca_pem, ca_key = out / "ca.pem", out / "ca.key"
    if ca_pem.exists() != ca_key.exists():
        raise CertError(f"{out}: ca.pem and ca.key go together (one is missing)")
    if not ca_pem.exists():
        _new_file(ca_key, _openssl(*_KEY), 0o600)
        _new_file(ca_pem, _openssl("req", "-x509", "-new", "-key", str(ca_key), "-subj", "/CN=pbvic cell CA",
                                   "-days", "3650", "-addext", "basicConstraints=critical,CA:TRUE",
                                   "-addext", "keyUsage=critical,keyCertSign,cRLSign"), 0o644)
        done.append(f"wrote    {ca_pem} (the cell CA: every session's tls_root_ca) and {ca_key} (keep it offline)")
    else:
        done.append(f"kept     {ca_pem} (the existing cell CA signs the new certificates)")
    for n in names:
        key = out / f"{n}.key"
        _new_file(key, _openssl(*_KEY), 0o600)
        csr = _openssl("req", "-new", "-key", str(key), "-subj", f"/CN={n}")
        sans = [_san(n)] + (["DNS:localhost", "IP:127.0.0.1"] if n in hosts else [])
        ext = (f"subjectAltName={','.join(sans)}\nbasicConstraints=critical,CA:FALSE\n"
               "keyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
        with tempfile.NamedTemporaryFile("w", suffix=".cnf") as f:
            f.write(ext)
            f.flush()
            pem = _openssl("x509", "-req", "-CA", str(ca_pem), "-CAkey", str(ca_key), "-CAcreateserial",
                           "-CAserial", str(out / "ca.srl"), "-days", str(days), "-extfile", f.name, stdin=csr)
        _new_file(out / f"{n}.pem", pem, 0o644)
        role = "server: tls_certificate/tls_private_key" if n in hosts else "client (tls_client_auth)"
        done.append(f"wrote    {out / f'{n}.pem'} and {key} ({role})")
    return done
