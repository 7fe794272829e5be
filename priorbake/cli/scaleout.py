"""`priorbake run` over work units: several scenes, shards, and the local, Ray and SLURM executors.

`cli/run.py` keeps the serial bake of one scene; a run that names several
scenes, a shard, an executor other than local, or a remote cache comes here.
"""

from __future__ import annotations

import click
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from priorbake.cli.common import Interrupted, RateColumn, console, out

__all__ = [
    "print_store_table",
    "print_units",
    "run_units",
    "scaleout_options",
    "scene_options",
    "wants_units",
]

EXECUTORS = ["local", "ray", "slurm"]


def scene_options(f):
    """``--scene`` (repeatable, globs) and ``--scenes FILE``."""
    f = click.option(
        "--scenes",
        "scenes_file",
        type=click.Path(dir_okay=False),
        help="File of scenes, one a line (# comments), added to --scene.",
    )(f)
    return click.option(
        "--scene",
        "scene",
        multiple=True,
        help="dataset/name under --data-root, a scene folder, or a glob ('dtu/*'); repeatable.",
    )(f)


def scaleout_options(f):
    """The options of a bake over work units (shards and executors)."""
    options = [
        click.option(
            "--shard", help="Run shard K/N of the bake's units (what one array task runs)."
        ),
        click.option(
            "--executor",
            type=click.Choice(EXECUTORS),
            default="local",
            show_default=True,
            help="Where units run: this process, a Ray cluster, or a SLURM job array.",
        ),
        click.option(
            "--ray-address",
            help="Ray cluster to join ('auto', 'ray://host:10001') [default: a local Ray for the run].",
        ),
        click.option(
            "--workers",
            type=click.IntRange(min=1),
            default=2,
            show_default=True,
            help="Ray: actors, each with its own model session.",
        ),
        click.option(
            "--gpus-per-worker", type=click.FloatRange(min=0), default=0.0, show_default=True
        ),
        click.option(
            "--cpus-per-worker", type=click.FloatRange(min=0), default=1.0, show_default=True
        ),
        click.option("--slurm-partition", help="SLURM: the partition to submit to."),
        click.option("--slurm-gpus", type=click.IntRange(min=0), default=1, show_default=True),
        click.option(
            "--slurm-time",
            type=click.IntRange(min=1),
            default=240,
            show_default=True,
            help="SLURM: minutes per array task.",
        ),
        click.option(
            "--shards",
            type=click.IntRange(min=1),
            default=8,
            show_default=True,
            help="SLURM: array tasks (each runs --shard K/N).",
        ),
        click.option(
            "--slurm-folder",
            type=click.Path(file_okay=False),
            help="SLURM: logs and submission files [default: <cache-dir>/.slurm, or ./slurm for a remote cache].",
        ),
        click.option("--no-wait", is_flag=True, help="SLURM: submit and return."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def wants_units(scenes: list[str], cache_dir: str, shard, executor: str) -> bool:
    from priorbake.cache.remote import is_remote

    return len(scenes) > 1 or shard is not None or executor != "local" or is_remote(cache_dir)


def print_units(units, *, as_json: bool) -> None:
    from priorbake.distributed.units import unit_record

    if as_json:
        import json

        for unit in units:
            out.print(json.dumps(unit_record(unit)), markup=False, highlight=False)
        return
    stores = sorted({u.store for u in units})
    views = sum(len(u.write) for u in units)
    out.print(f"{len(units)} units over {len(stores)} stores, {views} views to write")
    for unit in units:
        context = len(unit.run) - len(unit.write)
        out.print(
            escape(
                f"  {unit.key}: {len(unit.passes)} passes, writes {len(unit.write)}"
                + (f" + context {context}" if context else "")
                + f" -> {unit.store}"
            )
        )


def run_units(request, scenes_args: dict, opts: dict, *, dry_run: bool) -> None:
    """Plan the bake, pick the shard, run it on the chosen executor, report."""
    from priorbake.distributed.plan import plan_bake
    from priorbake.distributed.units import parse_shard, select_shard
    from priorbake.errors import InputError, RunFailed, Terminated
    from priorbake.models.registry import check_weights

    for flag, bad in scenes_args.items():
        if bad:
            raise InputError(
                f"{flag} applies to a serial bake of one scene; drop it for a bake over work units"
            )
    if opts["shard"] is not None and opts["executor"] == "slurm":
        raise InputError(
            "--shard applies to the local and Ray executors: --executor slurm runs every shard "
            "as an array task (--shards N); drop --shard"
        )
    # "" too: an empty shard variable in a job script must not run the whole bake.
    shard = parse_shard(opts["shard"]) if opts["shard"] is not None else None
    consistency = opts.get("confidence") == "consistency"
    if consistency:
        from priorbake.cache.remote import is_remote

        if is_remote(request.cache_dir):
            raise InputError(
                "--confidence consistency: the consistency confidence is derived into a local "
                "--cache-dir only; bake into a local folder, or drop the option"
            )
        if opts["executor"] == "slurm" and opts["no_wait"]:
            raise InputError(
                "--confidence consistency waits for the bake to end: drop --no-wait, or run "
                "`priorbake confidence` on each store once its shards have ended"
            )
    # Here, once, rather than as each worker's failure (a Ray actor's or an array task's).
    check_weights(request.model, request.weights, request.spec)
    units = plan_bake(request)
    mine = select_shard(units, shard)
    if dry_run:
        print_units(mine, as_json=False)
        return
    executor = opts["executor"]
    console.print(
        f"{len(request.scenes)} scenes, {len(units)} units"
        + (f", shard {opts['shard']}: {len(mine)} units" if shard else "")
        + f" on {executor}"
    )
    if executor == "slurm":
        from priorbake.distributed.slurm import SlurmOptions, submit_shards

        submit_shards(
            request,
            SlurmOptions(
                partition=opts["slurm_partition"],
                gpus=opts["slurm_gpus"],
                minutes=opts["slurm_time"],
                shards=opts["shards"],
                folder=opts["slurm_folder"],
            ),
            wait=not opts["no_wait"],
            on_line=lambda line: out.print(escape(line)),
        )
        if consistency:
            from priorbake.distributed.local import store_progress

            progress_now = store_progress(units)
            _derive_consistency(
                [t for t, info in progress_now.items() if info["status"] == "complete"]
            )
        return
    total = sum(len(u.write) for u in mine)
    results = []
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        console=console,
    ) as progress:
        task = progress.add_task(request.model, total=total)

        def on_unit(result) -> None:
            progress.advance(task, result.written + result.skipped)
            results.append(result)

        try:
            _execute(request, mine, opts, on_unit)
        except KeyboardInterrupt as exc:
            progress.stop()
            terminated = isinstance(exc, Terminated)
            raise Interrupted(
                f"{'terminated (SIGTERM)' if terminated else 'interrupted'}; the units written "
                f"so far are kept: rerun the same command to resume",
                143 if terminated else 130,
            ) from None
    from priorbake.distributed.local import finish_done

    finished = finish_done(mine, always=shard is None)
    written = sum(r.written for r in results)
    skipped = sum(r.skipped for r in results)
    failed = {f"{r.unit} {v}": why for r in results for v, why in r.failed.items()}
    out.print(
        f"{len(results)} units: {written} views written, {skipped} already done, {len(failed)} failed"
    )
    for (location, prior), info in finished.items():
        out.print(
            escape(f"  {location} {prior}: {info['done']}/{info['total']} done, {info['status']}")
        )
    if shard is not None and not mine:
        from priorbake.distributed.local import store_progress

        out.print("  this shard had no units (the bake has fewer units than shards)")
        for (location, prior), info in store_progress(units).items():
            out.print(
                escape(
                    f"  {location} {prior}: {info['done']}/{info['total']} done, {info['status']}"
                )
            )
    elif shard is not None and not finished:
        out.print("  other shards still to run: the last shard to end finishes each store")
    if consistency:
        _derive_consistency([t for t, info in finished.items() if info["status"] == "complete"])
    for view, why in failed.items():
        out.print(escape(f"  failed {view}: {why}"))
    if failed:
        raise RunFailed(
            f"{len(failed)} views failed (listed above; the others are written): fix the cause "
            f"and rerun to retry them",
            list(failed),
        )


def _derive_consistency(targets: list[tuple[str, str]]) -> None:
    """The consistency confidence of each complete (store, prior), here on the driver: it
    reads every view's depth, so it runs once the store's last unit has ended."""
    from priorbake.derive.consistency import compute_consistency

    for location, prior in targets:
        derived = compute_consistency(location, prior)
        out.print(
            escape(
                f"  {location} {prior}: consistency confidence in prior '{derived.target}' "
                f"({derived.written} views written)"
            )
        )


def print_store_table(cache_dir: str, prior: str | None, *, finish: bool = False) -> int:
    """A table of every store under ``cache_dir`` (and its priors); 0 when all are complete."""
    from pathlib import Path

    from rich.table import Table

    from priorbake.cache.reader import open_cache
    from priorbake.cache.remote import is_remote, list_stores
    from priorbake.distributed.worker import finish as finish_store
    from priorbake.errors import InputError

    if not is_remote(cache_dir) and not Path(cache_dir).is_dir():
        raise InputError(
            f"--cache-dir {cache_dir}: no such folder; pass the folder `priorbake run` baked into"
        )
    stores = list_stores(cache_dir)
    table = Table(title=f"{len(stores)} stores under {cache_dir}", box=None)
    for column in ("store", "prior", "done", "status"):
        table.add_column(column)
    complete = bool(stores)
    for location in stores:
        cache = open_cache(location)
        names = [prior] if prior else cache.priors
        for name in names or ["-"]:
            if name == "-" or name not in cache.priors:
                table.add_row(escape(str(location)), name, "-", "absent")
                complete = False
                continue
            if finish:
                finish_store(location, name)
                cache = open_cache(location)
            group = cache.prior(name)
            done = int(group.done.sum())
            complete &= done == len(group) and group.attrs["status"] == "complete"
            table.add_row(
                escape(str(location)), name, f"{done}/{len(group)}", group.attrs["status"]
            )
    out.print(table)
    return 0 if complete else 1


def _execute(request, units, opts: dict, on_unit) -> None:
    """Run the units on the local or the Ray executor (SLURM submits instead)."""
    if opts["executor"] == "ray":
        from priorbake.distributed.ray_executor import RayOptions, run_ray

        run_ray(
            request,
            units,
            RayOptions(
                address=opts["ray_address"],
                workers=opts["workers"],
                gpus_per_worker=opts["gpus_per_worker"],
                cpus_per_worker=opts["cpus_per_worker"],
            ),
            on_unit=on_unit,
        )
    else:
        from priorbake.distributed.local import run_local

        run_local(request, units, on_unit=on_unit)
