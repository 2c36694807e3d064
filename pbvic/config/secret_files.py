"""Files that hold secrets (passwords, user dictionaries, TLS private keys): refused when group or others may
read them, as ssh refuses a private key; and the supervisor's runtime secrets, written only as new files
(``O_EXCL | O_NOFOLLOW``) in a directory that is the service's own (owned by this user, writable by no one
else), so no other account can plant a link or read what is written.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["check_private_file", "check_own_dir", "write_private"]


def check_private_file(path: str | Path) -> None:
    """ValueError naming ``path`` and the fix if group or others may read or write it, or if it belongs to
    another user than this one or root (who could then change its mode)."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise ValueError(f"{path}: readable by group or others (mode {mode:04o}); a file holding secrets must be "
                         f"private: chmod 600 {path}")
    if st.st_uid not in (os.geteuid(), 0):
        raise ValueError(f"{path}: owned by uid {st.st_uid}, not by this user (uid {os.geteuid()}) or root: "
                         f"chown it to the user that reads it")


def check_own_dir(path: str | Path) -> None:
    """ValueError unless ``path`` is a real directory (not a symbolic link) owned by this user and writable
    by neither group nor others."""
    path = Path(path)
    try:
        st = path.lstat()
    except OSError as exc:
        raise ValueError(f"{path}: {exc.strerror}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise ValueError(f"{path}: not a directory (a symbolic link or a file): the runtime secrets need the "
                         "service's own directory")
    if st.st_uid != os.geteuid():
        raise ValueError(f"{path}: owned by uid {st.st_uid}, not by this user (uid {os.geteuid()}): not the "
                         "service's own directory")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise ValueError(f"{path}: writable by group or others (mode {mode:04o}): chmod go-w {path}")


def write_private(path: str | Path, text: str) -> Path:
    """Write ``text`` to a new file ``path`` (mode 0600) in a directory checked by :func:`check_own_dir`; a
    leftover of an earlier run there is removed first (only this user can have put it there). Never follows a
    symbolic link and never writes into an existing file (OSError)."""
    path = Path(path)
    check_own_dir(path.parent)
    try:
        os.unlink(path)  # a stale file or link of a crashed run: removed, never opened
    except FileNotFoundError:
        pass
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    return path
