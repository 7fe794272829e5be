"""A kill at the k-th file commit, for tests and the fault harness alike."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

from priorbake.cache.store import settle_io

__all__ = ["Killed", "killed_at"]


class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs, and no handler catches it."""


@contextlib.contextmanager
def killed_at(k: int | None) -> Iterator[list[int]]:
    """Raise :class:`Killed` at the k-th file commit (os.rename / os.replace), zarr's included;
    yields the running count of commits (``k=None`` only counts)."""
    real = {"rename": os.rename, "replace": os.replace}
    calls = [0]

    def wrap(name):
        def step(*args, **kwargs):
            calls[0] += 1
            if k is not None and calls[0] == k:
                raise Killed
            return real[name](*args, **kwargs)

        return step

    os.rename, os.replace = wrap("rename"), wrap("replace")
    try:
        yield calls
    finally:
        try:
            # A Killed in one of zarr's concurrent writes reaches the caller while
            # the others go on, where a real kill stops them all; waiting for them
            # leaves what a kill a moment later would have left.
            settle_io()
        finally:
            os.rename, os.replace = real["rename"], real["replace"]
