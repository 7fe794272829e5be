"""The local executor: units one after another in this process, then the finishing step."""

from __future__ import annotations

from collections.abc import Callable

from priorbake.distributed.plan import BakeRequest
from priorbake.distributed.units import WorkUnit
from priorbake.distributed.worker import UnitResult, UnitRunner, finish

__all__ = ["finish_done", "run_local", "store_progress"]


def run_local(
    request: BakeRequest,
    units: list[WorkUnit],
    *,
    on_unit: Callable[[UnitResult], None] | None = None,
    progress: Callable[[int], None] | None = None,
    model=None,
) -> list[UnitResult]:
    """Run ``units`` here with one model session; returns their results in order."""
    runner = UnitRunner(request, model=model)
    results = []
    try:
        for unit in units:
            result = runner.run(unit, progress=progress)
            results.append(result)
            if on_unit is not None:
                on_unit(result)
    finally:
        if model is None:
            runner.close()
    return results


def finish_done(units: list[WorkUnit], *, always: bool = False) -> dict[tuple[str, str], dict]:
    """The finishing step of each (store, prior) the units wrote into.

    ``always``: finish every one (the driver of a whole bake, after its last
    unit); otherwise only those whose every view is done, so that the shard
    that happens to end last finishes the store (finishing twice is harmless).
    """
    from priorbake.cache.store import open_group, read_flags

    finished = {}
    for location, prior in sorted({(u.store, u.prior) for u in units}):
        if not always:
            group = open_group(location, "r", consolidated=False)
            if not bool(read_flags(group["priors"][prior]["done"]).all()):
                continue
        finished[(location, prior)] = finish(location, prior)
    return finished


def store_progress(units: list[WorkUnit]) -> dict[tuple[str, str], dict]:
    """``{"done", "total", "status"}`` of each (store, prior) of ``units``, read, not finished.

    ``status``: ``complete`` when every view is done, ``partial`` when some are,
    ``not started`` when the store or the prior group does not exist yet.
    """
    from priorbake.cache.remote import join, read_text
    from priorbake.cache.store import open_group, read_flags

    progress = {}
    for location, prior in sorted({(u.store, u.prior) for u in units}):
        total = len(next(u.names for u in units if u.store == location))
        info = {"done": 0, "total": total, "status": "not started"}
        if read_text(join(location, "zarr.json")) is not None:
            priors = open_group(location, "r", consolidated=False).get("priors")
            if priors is not None and prior in priors:
                done = read_flags(priors[prior]["done"])
                info["done"] = int(done.sum())
                info["status"] = "complete" if bool(done.all()) else "partial"
        progress[(location, prior)] = info
    return progress
