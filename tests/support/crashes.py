"""A kill at the k-th file commit, for tests and the fault harness alike."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from collections.abc import Iterator

__all__ = ["Killed", "killed_at", "settle_zarr"]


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
            settle_zarr()
        finally:
            os.rename, os.replace = real["rename"], real["replace"]


def settle_zarr(timeout: float = 60.0) -> None:
    """Wait for the work zarr's event loop still has in flight.

    zarr writes an array's chunks concurrently: a :class:`Killed` raised in one
    of them reaches the caller while the others go on in zarr's IO thread,
    where a real kill stops them all. Waiting for them leaves what a kill a
    moment later would have left, instead of writes that land while the test
    (or the rerun it starts) reads or removes the store: a rerun's removal of
    the staging folder once failed so, with "Directory not empty".
    """
    sync = sys.modules.get("zarr.core.sync")
    loop = None if sync is None else sync.loop[0]
    if loop is None or loop.is_closed() or not loop.is_running():
        return

    async def drain() -> None:
        me = asyncio.current_task()
        pending = [t for t in asyncio.all_tasks() if t is not me]
        if pending:
            await asyncio.wait(pending, timeout=timeout)

    asyncio.run_coroutine_threadsafe(drain(), loop).result(timeout + 5)
