"""What every command shares: the consoles, error mapping, progress columns."""

from __future__ import annotations

import errno
import shutil
from collections.abc import Iterator
from contextlib import contextmanager

import click
from rich.console import Console
from rich.progress import Task, TextColumn
from rich.text import Text

from priorbake.entry import INTERRUPTED, TERMINATED
from priorbake.errors import InputError, PriorbakeError, RunFailed, Terminated

__all__ = [
    "BAKE_FAILURE",
    "DEVICES",
    "EXPORT_FAILURE",
    "Interrupted",
    "RateColumn",
    "UserError",
    "console",
    "interrupted",
    "os_error_line",
    "out",
    "user_errors",
]

console = Console(stderr=True, highlight=False)
# Wide enough for the eval table; a terminal wider than this gets its own width.
out = Console(
    highlight=False, soft_wrap=True, width=max(160, shutil.get_terminal_size((160, 24)).columns)
)


class UserError(click.ClickException):
    """Bad input: one line, exit code 2."""

    exit_code = 2


class Interrupted(click.ClickException):
    """Ctrl-C: what was written is kept; exit code 130 as for SIGINT (143 for SIGTERM)."""

    exit_code = 130

    def __init__(self, message: str, exit_code: int = 130):
        super().__init__(message)
        self.exit_code = exit_code  # type: ignore[misc]  # per instance: 130 or 143


def interrupted(exc: KeyboardInterrupt) -> Interrupted:
    """The one line and exit code for Ctrl-C (130) or SIGTERM (143), at any moment."""
    if isinstance(exc, Terminated):
        return Interrupted(TERMINATED, 143)
    return Interrupted(INTERRUPTED, 130)


_OS_HINTS = {
    errno.EROFS: "the file system is read-only: pass a writable {option}",
    errno.ENOSPC: "the disk is full: free space, then rerun the same command{resume}",
    errno.EDQUOT: "the disk quota is exceeded: free space, then rerun the same command{resume}",
    errno.EACCES: "permission denied: check the folder's permissions or pass another {option}",
    errno.EPERM: "permission denied: check the folder's permissions or pass another {option}",
    errno.EFBIG: "the file grew past the size this process may write (ulimit -f)",
}

#: What a bake's failure leaves: its finished views (a rerun resumes from them).
BAKE_FAILURE = {
    "option": "--cache-dir",
    "resume": " to resume",
    "kept": "the views already written are kept",
}
#: What an export's failure leaves: nothing changed (it renames its files in last).
EXPORT_FAILURE = {"option": "--out", "resume": "", "kept": "nothing in the folder was changed"}


def os_error_line(exc: OSError, failure: dict | None = None) -> str:
    """``<path>: <what>; <what to do> (<what is kept>)`` for an OSError.

    ``failure``: the command's option for where it writes and what a failure keeps
    (:data:`BAKE_FAILURE`, the default, or :data:`EXPORT_FAILURE`).
    """
    words = failure or BAKE_FAILURE
    path = exc.filename if exc.filename is not None else "(unknown file)"
    what = exc.strerror or exc.__class__.__name__
    hint = _OS_HINTS.get(exc.errno or 0, "check the path, then rerun the same command{resume}")
    return f"{path}: {what}; {hint.format(**words)} ({words['kept']})"


@contextmanager
def user_errors(failure: dict | None = None) -> Iterator[None]:
    """Turn the library's errors into one ``Error: ...`` line and its exit code.

    ``failure``: as for :func:`os_error_line`.
    """
    try:
        yield
    except InputError as exc:
        raise UserError(str(exc)) from None
    except RunFailed as exc:
        raise click.ClickException(str(exc)) from None
    except PriorbakeError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(os_error_line(exc, failure)) from None
    except Exception as exc:
        from priorbake.cache.remote import storage_error

        # An object store that stops answering part way through (the bucket was
        # reached when the store was opened).
        error = storage_error(exc)
        if error is None:
            raise
        raise UserError(str(error)) from None


DEVICES = ["auto", "cpu", "cuda", "tensorrt", "coreml", "dml"]


def _views_per_second(task) -> str:
    speed = task.finished_speed or task.speed
    return f"{speed:.2f} views/s" if speed else "- views/s"


class RateColumn(TextColumn):
    """Views per second of a rich progress task."""

    def __init__(self) -> None:
        super().__init__("")

    def render(self, task: Task) -> Text:
        return Text(_views_per_second(task))
