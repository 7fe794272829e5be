"""The SLURM executor (extra ``slurm``): a job array of shards, through submitit.

Array task K of N runs shard K/N of the bake's units (what
``priorbake run --shard K/N`` runs by hand). A task that SLURM preempts or
times out is requeued by submitit's checkpointing and starts its shard
again: units already done are skipped (their views are done and their
record written), the unit that was cut off runs again whole. The task that
ends last finishes each store whose views are all done.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from priorbake.cache.remote import is_remote
from priorbake.distributed.plan import BakeRequest
from priorbake.errors import InputError

__all__ = ["ShardTask", "SlurmOptions", "submit_shards"]

#: A traceback's exception line: ``module.SomeError: message``.
_RAISED = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt|Exit)\b.*: ")


@dataclass(frozen=True)
class SlurmOptions:
    """``--slurm-partition``, ``--slurm-gpus``, ``--slurm-time`` (minutes), ``--shards``."""

    partition: str | None = None
    gpus: int = 1
    minutes: int = 240
    shards: int = 8
    folder: str | None = None


def _import_submitit():
    try:
        import submitit
    except ImportError:
        raise InputError(
            "--executor slurm needs submitit, which is not installed: pip install 'priorbake[slurm]'"
        ) from None
    return submitit


class ShardTask:
    """One array task: shard ``k`` of ``n``; submitit requeues it with the same arguments."""

    def __init__(self, request: BakeRequest, n: int):
        self.request = request
        self.n = n

    def __call__(self, k: int) -> dict:
        from priorbake.distributed.local import finish_done, run_local
        from priorbake.distributed.plan import plan_bake
        from priorbake.distributed.units import select_shard

        units = plan_bake(self.request)
        mine = select_shard(units, (k, self.n))
        results = run_local(self.request, mine)
        finished = finish_done(mine)
        return {
            "shard": f"{k}/{self.n}",
            "units": len(results),
            "written": sum(r.written for r in results),
            "skipped": sum(r.skipped for r in results),
            "failed": {f"{r.unit} {v}": why for r in results for v, why in r.failed.items()},
            "finished": [f"{loc} {prior}" for loc, prior in finished],
        }

    def checkpoint(self, k: int):
        """On preemption or timeout: run the same shard again (it resumes from the store)."""
        submitit = _import_submitit()
        return submitit.helpers.DelayedSubmission(self, k)


def _executor(folder: Path, options: SlurmOptions):
    submitit = _import_submitit()
    if shutil.which("sbatch") is None:
        raise InputError(
            "--executor slurm: no SLURM here (sbatch is not on PATH); submit from a login node, "
            "or run `priorbake run --shard K/N` in your own job script"
        )
    executor = submitit.AutoExecutor(folder=str(folder), cluster="slurm")
    params = {
        "timeout_min": options.minutes,
        "gpus_per_node": options.gpus,
        "slurm_array_parallelism": options.shards,
        "name": "priorbake",
    }
    if options.partition:
        params["slurm_partition"] = options.partition
    executor.update_parameters(**params)
    return executor


def _task_reason(exc: BaseException) -> str:
    """The exception line of a failed task's trace (submitit ends its message with the
    log paths), or the message's last line."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    raised = [line for line in lines if _RAISED.match(line)]
    if raised:
        return raised[-1]
    return lines[-1] if lines else type(exc).__name__


def submit_shards(
    request: BakeRequest,
    options: SlurmOptions,
    *,
    wait: bool = True,
    on_line: Callable[[str], None] | None = None,
    executor=None,
) -> tuple[list[str], list]:
    """Submit ``options.shards`` array tasks; wait for them (or not) and say what they did.

    Args:
        executor: a submitit executor (tests pass a ``LocalExecutor``); default
            a SLURM one with the options' partition, GPUs and time.
        on_line: called with each report line as it is known (before a failure is raised).
    Returns:
        Report lines (one per task, the stores finished) and the submitit jobs.
    """
    folder = Path(
        options.folder
        or ("slurm" if is_remote(request.cache_dir) else Path(request.cache_dir) / ".slurm")
    )
    if executor is None:
        executor = _executor(folder, options)
    task = ShardTask(request, options.shards)
    jobs = executor.map_array(task, list(range(1, options.shards + 1)))
    lines: list[str] = []

    def say(line: str) -> None:
        lines.append(line)
        if on_line is not None:
            on_line(line)

    say(f"submitted {len(jobs)} array tasks ({jobs[0].job_id.split('_')[0]}), logs in {folder}")
    if not wait:
        say(
            "not waiting: check with `priorbake status <store> --prior NAME` (the last task "
            "finishes each store; `--finish` does it by hand)"
        )
        return lines, jobs
    failed = 0
    for job in jobs:
        try:
            report = job.result()
        except Exception as exc:  # a task that failed for good: its log says why
            failed += 1
            say(f"task {job.job_id}: failed ({_task_reason(exc)}); log {job.paths.stderr}")
            continue
        say(
            f"shard {report['shard']}: {report['units']} units, {report['written']} views "
            f"written, {report['skipped']} already done, {len(report['failed'])} failed"
        )
        for store in report["finished"]:
            say(f"  finished {store}")
        for view, why in report["failed"].items():
            say(f"  failed {view}: {why}")
    if failed:
        raise InputError(
            f"{failed} of {len(jobs)} array tasks failed (listed above; their logs are under "
            f"{folder}): fix the cause, then rerun the same command to run what is left"
        )
    return lines, jobs
