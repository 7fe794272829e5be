"""The ``priorbake`` console script: signals handled from the first instant.

Ctrl-C or SIGTERM while the command line is still being imported ends the
process with the same one line and exit code (130, 143) as one during a
bake, instead of a traceback.
"""

from __future__ import annotations

import os
import signal
import sys
import warnings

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
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print(f"Error: {TERMINATED if terminated else INTERRUPTED}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    # Nothing is written yet at import time. A plain sys.exit here can still end as
    # "killed by SIGINT" (-2): CPython re-raises an interrupt that lands while an
    # extension module's import unwinds, so leave without the interpreter's shutdown.
    os._exit(143 if terminated else 130)


def main() -> None:
    # An interrupt can stop zarr's async calls between creating a coroutine and awaiting
    # it; the interpreter then warns about it at exit, after our one Error line.
    warnings.filterwarnings("ignore", "coroutine .* was never awaited", RuntimeWarning)
    # priorbake consolidates on purpose (docs/cache-format.md); cache/store.py silences this
    # around its own calls, but a call that an interrupt leaves to finish at exit warns late.
    warnings.filterwarnings("ignore", "Consolidated metadata is currently not part", UserWarning)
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
    try:
        cli()
    except SystemExit as exc:
        if exc.code in (130, 143):
            # The one Error line is out and what was written is committed; a second
            # signal, or CPython's re-raise of the first while the interpreter shuts
            # down, must not turn this into "killed by SIGINT".
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(exc.code)
        _hold_signals_for_teardown()
        raise
    _hold_signals_for_teardown()


def _hold_signals_for_teardown() -> None:
    """The command is done (its work committed, its lines printed): SIGINT and SIGTERM
    are ignored for the interpreter's teardown, so that one landing there leaves the
    process with the command's own exit code. CPython puts the default action back for
    a signal with a Python handler as it shuts down (not for an ignored one), and its
    teardown (modules, onnxruntime's session, threads) took ~0.15 s after a bake: a
    SIGTERM in that window ended a finished bake as "killed by SIGTERM" without a line
    (8 of 30 signals sent near the end of a 6-view run). The disposition, not a signal
    mask, because a mask is per thread and any other thread would take the signal.
    SIGKILL still ends a teardown that hangs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
