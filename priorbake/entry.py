"""The ``priorbake`` console script: signals handled from the first instant.

Ctrl-C or SIGTERM while the command line is still being imported ends the
process with the same one line and exit code (130, 143) as one during a
bake, instead of a traceback.
"""

from __future__ import annotations

import signal
import sys

from priorbake.errors import Terminated

__all__ = ["handle_sigterm", "import_pycolmap", "interrupt_cause", "main"]

INTERRUPTED = "interrupted; the views written so far are kept: rerun the same command to resume"
TERMINATED = (
    "terminated (SIGTERM); the views written so far are kept: rerun the same command to resume"
)


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def handle_sigterm() -> None:
    """SIGTERM raises :class:`Terminated` in the main thread (after any library that
    installs its own handler, such as pycolmap's stack-trace dump, was imported)."""
    signal.signal(signal.SIGTERM, _raise_terminated)


def import_pycolmap() -> None:
    """Import pycolmap, which installs glog's SIGTERM handler (a stack-trace dump, no
    exit code of ours) as it loads, with SIGTERM and SIGINT held back until ours is back
    in place (an interrupt inside an extension's initialisation becomes an ImportError)."""
    held = {signal.SIGTERM, signal.SIGINT}
    signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        import pycolmap  # noqa: F401

        handle_sigterm()
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, held)


def interrupt_cause(exc: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM behind an exception (an extension module whose
    initialisation is interrupted raises ImportError from it), or None."""
    seen = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


def interrupt_exit(exc: KeyboardInterrupt) -> None:
    terminated = isinstance(exc, Terminated)
    print(f"Error: {TERMINATED if terminated else INTERRUPTED}", file=sys.stderr)
    sys.exit(143 if terminated else 130)


def main() -> None:
    handle_sigterm()
    try:
        from priorbake.cli import main as cli
    except KeyboardInterrupt as exc:
        interrupt_exit(exc)
    except ImportError as exc:
        cause = interrupt_cause(exc)
        if cause is None:
            raise
        interrupt_exit(cause)
    cli()
