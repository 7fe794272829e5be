"""One writer per store: a kernel lock (``fcntl.flock``) on ``<store>/priorbake.lock``.

The kernel holds the lock for the life of the open file and drops it when the
process dies, however it dies, so there is no stale lock to guess about. The
pid and host written into the file are information for the message that a
second writer prints; they decide nothing.

The file is unlinked by its holder on release, while still locked. A process
that opened the file just before the unlink may then lock an inode that no
longer has a name: after locking, the holder checks that the path still names
the inode it locked, and starts over if not.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import time
from pathlib import Path

from priorbake.cache.remote import Location
from priorbake.errors import CacheLockedError, InputError

__all__ = ["LOCK_NAME", "StoreLock", "lock_holder"]

LOCK_NAME = "priorbake.lock"

# errno values by which a filesystem says it has no working flock.
_UNSUPPORTED = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS, errno.EINVAL}


def lock_holder(store: Location) -> str | None:
    """``pid N on HOST`` from a store's lock file, or None when there is none to read."""
    try:
        info = json.loads((Path(store) / LOCK_NAME).read_text())
        return f"pid {int(info['pid'])} on {info['host']}"
    except (OSError, ValueError, KeyError, TypeError):
        return None


class StoreLock:
    """An exclusive ``flock`` on ``<store>/priorbake.lock``, held until :meth:`release`.

    Raises :class:`CacheLockedError` when another process holds it, and
    :class:`InputError` when the filesystem cannot lock files.
    """

    def __init__(self, store: Path, name: str = LOCK_NAME):
        # ``name``: another lock file in the store (work units lock one each).
        self.path = Path(store) / name
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> StoreLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                holder = lock_holder(self.path.parent) or "pid unknown"
                raise CacheLockedError(
                    f"{self.path.parent}: locked by a running priorbake ({holder}); wait for it "
                    f"to finish or stop it"
                ) from None
            except OSError as exc:
                os.close(fd)
                if exc.errno in _UNSUPPORTED:
                    raise InputError(
                        f"{self.path.parent}: the filesystem does not support file locks "
                        f"(flock: {exc.strerror}); put --cache-dir on a local disk"
                    ) from None
                raise
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # locked a file its holder unlinked on release: take the new one
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
