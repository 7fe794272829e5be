"""The Ray executor (extra ``ray``): one actor per worker, each with its own model session.

The driver hands a unit to each actor once it has started (opened its model),
and the next unit to whichever actor ends one, and collects the results as they
come (the progress bar is the driver's): an actor the cluster cannot place holds
no unit, so a bake with more workers than the cluster fits still ends. An actor that dies
(a lost node, a killed process, an out-of-memory kill) is restarted by Ray
and the unit it was running is retried (``max_restarts`` /
``max_task_retries``); the retry runs the unit again whole, which writes the
same bytes, so the store ends as if nothing had happened.

Workers read the scenes from ``--data-root`` and write the stores under
``--cache-dir``: both must be reachable from every node (a shared file
system, or object storage for the cache).
"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

from priorbake.distributed.plan import BakeRequest
from priorbake.distributed.units import WorkUnit
from priorbake.distributed.worker import UnitResult, UnitRunner
from priorbake.errors import InputError

__all__ = ["RayOptions", "run_ray"]

#: How often Ray restarts a dead actor and retries the unit it was running.
RESTARTS = 3
#: How long the driver waits for the first actor to start (an autoscaling cluster may
#: add a node for it) before it says the cluster cannot place one.
START_WAIT_S = 300.0


@dataclass(frozen=True)
class RayOptions:
    """``--ray-address``, ``--workers``, ``--gpus-per-worker``, ``--cpus-per-worker``."""

    address: str | None = None
    workers: int = 2
    gpus_per_worker: float = 0.0
    cpus_per_worker: float = 1.0


class _UnitActor:
    """A Ray actor: opens the model on creation (so once per worker) and runs units."""

    def __init__(self, request: BakeRequest):
        self.runner = UnitRunner(request)
        self.runner.model  # noqa: B018 - open the session now, not on the first unit

    def ready(self) -> bool:
        return True

    def run(self, unit: WorkUnit) -> UnitResult:
        result = self.runner.run(unit)
        result.worker = f"{socket.gethostname()}:{os.getpid()}"
        return result


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError(
            "--executor ray needs Ray, which is not installed: pip install 'priorbake[ray]'"
        ) from None
    return ray


def _unreachable(address: str) -> str | None:
    """Why ``host:port`` (or ``ray://host:port``) takes no connection, or None.

    Ray itself waits minutes for a cluster that is not there; a plain TCP
    connect says it in seconds.
    """
    hostport = address.split("://", 1)[-1].rstrip("/")
    if address == "auto" or ":" not in hostport:
        return None
    host, _, port = hostport.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except (OSError, ValueError) as exc:
        return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return None


def _connect(ray, options: RayOptions) -> bool:
    """Join the cluster, or start a local Ray; True when this run started it."""
    why = _unreachable(options.address) if options.address else None
    if why is not None:
        raise InputError(
            f"--ray-address {options.address}: cannot reach a Ray cluster there ({why}); "
            f"start one with `ray start --head` or check the address"
        )
    if ray.is_initialized():
        return False
    if options.address:
        try:
            ray.init(address=options.address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(
                f"--ray-address {options.address}: cannot reach a Ray cluster there ({first}); "
                f"start one with `ray start --head` or check the address"
            ) from None
        return False
    cpus = max(1, math.ceil(options.workers * max(options.cpus_per_worker, 1.0)))
    # "local": a Ray of this run's own, even where `ray start` runs another here
    # (joining that one would refuse num_cpus).
    ray.init(address="local", num_cpus=cpus, log_to_driver=False, include_dashboard=False)
    gpus = float(ray.cluster_resources().get("GPU", 0.0))
    if options.gpus_per_worker > gpus:
        ray.shutdown()
        raise InputError(
            f"--gpus-per-worker {options.gpus_per_worker:g}: this machine's Ray has {gpus:g} GPUs; "
            f"pass --gpus-per-worker 0, or join a cluster with GPUs (--ray-address)"
        )
    return True


def _creation_error(exc: BaseException) -> BaseException:
    """An actor that died opening its model: priorbake's own one-line error where it
    was one (Ray reports it inside its traceback text), else Ray's."""
    lines = [line for line in str(exc).splitlines() if "InputError: " in line]
    if lines:
        return InputError(lines[-1].split("InputError: ", 1)[1].strip())
    return exc


def _no_start(options: RayOptions, resources: dict) -> InputError:
    have = ", ".join(f"{k} {v:g}" for k, v in sorted(resources.items()) if k in ("CPU", "GPU"))
    return InputError(
        f"no Ray worker started in {START_WAIT_S:.0f} s: the cluster cannot place an actor of "
        f"--cpus-per-worker {options.cpus_per_worker:g} --gpus-per-worker "
        f"{options.gpus_per_worker:g} (it has {have or 'no CPU or GPU'}); lower them or add nodes"
    )


def run_ray(
    request: BakeRequest,
    units: list[WorkUnit],
    options: RayOptions,
    *,
    on_unit: Callable[[UnitResult], None] | None = None,
) -> list[UnitResult]:
    """Run ``units`` on Ray actors; returns their results in the units' order.

    Raises:
        InputError: Ray is not installed, or ``options.address`` cannot be reached.
    """
    ray = _import_ray()
    started_here = _connect(ray, options)
    actors = []
    try:
        actor_class = ray.remote(
            num_cpus=options.cpus_per_worker,
            num_gpus=options.gpus_per_worker,
            max_restarts=RESTARTS,
            max_task_retries=RESTARTS,
        )(_UnitActor)
        actors = [actor_class.remote(request) for _ in range(min(options.workers, len(units)))]
        queue = list(enumerate(units))
        pending: dict = {}
        starting = {actor.ready.remote(): actor for actor in actors}
        results: dict[int, UnitResult] = {}

        def submit(actor) -> None:
            if queue:
                position, unit = queue.pop(0)
                pending[actor.run.remote(unit)] = (position, actor)

        deadline = time.monotonic() + START_WAIT_S
        while pending or (queue and starting):
            # With a unit running, wait for it; with none, only as long as an actor may take to start.
            timeout = None if pending else max(0.0, deadline - time.monotonic())
            ready, _ = ray.wait([*pending, *starting], num_returns=1, timeout=timeout)
            if not ready:
                raise _no_start(options, ray.cluster_resources())
            if ready[0] in starting:
                actor = starting.pop(ready[0])
                try:
                    ray.get(ready[0])
                except ray.exceptions.RayActorError as exc:
                    raise _creation_error(exc) from None
                submit(actor)
                continue
            position, actor = pending.pop(ready[0])
            try:
                result = ray.get(ready[0])
            except ray.exceptions.RayTaskError as exc:
                cause = exc.cause if isinstance(getattr(exc, "cause", None), Exception) else exc
                raise cause from None
            except ray.exceptions.RayActorError as exc:
                raise _creation_error(exc) from None
            results[position] = result
            if on_unit is not None:
                on_unit(result)
            submit(actor)
        if queue:
            raise RuntimeError(f"{len(queue)} units left with no Ray actor to run them")
        return [results[k] for k in range(len(units))]
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)
        if started_here:
            ray.shutdown()
