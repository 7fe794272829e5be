"""Real `priorbake` processes for fault tests: started at one instant, killed at a chosen one.

:func:`cli_process` starts ``python -m priorbake``-equivalent processes that
import everything first and then wait for a wall-clock instant before they
parse their arguments, so that two of them really race for a store (import
times on a loaded machine differ by far more than the race window).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from tests.support.paths import REPO

__all__ = ["AT_INSTANT", "cli_process", "instant"]

#: Imports priorbake's CLI (and what a bake imports), sleeps until argv[1]
#: (time.time()), then runs the CLI on the remaining arguments.
AT_INSTANT = """
import sys, time
import priorbake.bake.pipeline, priorbake.models.registry, priorbake.scene
from priorbake.cli import main
at = float(sys.argv[1])
time.sleep(max(0.0, at - time.time()))
main(sys.argv[2:], prog_name="priorbake")
"""


def instant(delay: float = 3.0) -> float:
    """A wall-clock instant ``delay`` seconds from now, for :func:`cli_process`."""
    return time.time() + delay


def cli_process(args, cwd: Path, at: float | None = None, **kwargs) -> subprocess.Popen:
    """``priorbake ARGS`` in a real process (run from ``cwd``), started at ``at`` if given."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for var in ("PRIORBAKE_DATA", "PRIORBAKE_CACHE", "PRIORBAKE_MODELS"):
        env.pop(var, None)
    command = [sys.executable, "-c", AT_INSTANT, str(at if at is not None else 0.0)]
    return subprocess.Popen(
        [*command, *[str(a) for a in args]],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        **kwargs,
    )
