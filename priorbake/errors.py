"""Errors that priorbake raises for the user to act on.

The CLI turns :class:`InputError` into one ``Error: ...`` line and exit code 2;
:class:`RunFailed` means the run went through but some views failed (exit 1).
Library users catch :class:`PriorbakeError`.
"""

from __future__ import annotations

__all__ = [
    "CacheLockedError",
    "InputError",
    "PriorbakeError",
    "RunFailed",
    "ShapeError",
    "Terminated",
    "VersionError",
]


class PriorbakeError(Exception):
    """Base class of every error priorbake raises on purpose."""


class InputError(PriorbakeError, ValueError):
    """Bad input from the user: a file, an option or a model that cannot be used.

    The message is one line that names the file or option and says what to do.
    """


class ShapeError(InputError):
    """An array has the wrong shape or dtype; the message gives expected and actual."""


class VersionError(InputError):
    """A stored format version this priorbake cannot read."""


class CacheLockedError(InputError):
    """Another live process holds the cache's lock."""


class RunFailed(PriorbakeError):
    """Some views failed; the others were written. ``failed`` lists their names."""

    def __init__(self, message: str, failed: list[str]):
        super().__init__(message)
        self.failed = list(failed)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread by the CLI's handler: handled like Ctrl-C
    (what was written is kept), exit code 143."""
