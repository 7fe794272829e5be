"""A kill at the k-th file commit, for tests and the fault harness alike."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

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
        os.rename, os.replace = real["rename"], real["replace"]
