"""`priorbake status`: whether a prior is complete (for Makefiles)."""

from __future__ import annotations

import sys

import click

from priorbake.cli.common import out, user_errors


@click.command()
@click.argument("cache_path", type=click.Path(), required=False)
@click.option("--prior", "prior_name", help="The prior group to check (required with CACHE_PATH).")
@click.option(
    "--finish",
    is_flag=True,
    help="First run the finishing step of a bake over work units (summary attributes, metadata).",
)
@click.option(
    "--cache-dir",
    help="Instead of one store: a table over every <dataset>/<scene>.zarr under this folder or URL.",
)
def status(cache_path, prior_name, finish, cache_dir):
    """Exit 0 when PRIOR is complete in CACHE_PATH, 1 when it is partial or absent (for Makefiles).

    With --cache-dir: a table of every store's priors; exit 0 when all are complete.
    """
    from priorbake.cache.reader import open_cache

    with user_errors():
        if cache_dir is not None:
            from priorbake.cli.scaleout import print_store_table

            sys.exit(print_store_table(cache_dir, prior_name, finish=finish))
        if cache_path is None or prior_name is None:
            raise click.UsageError("pass CACHE_PATH and --prior NAME, or --cache-dir DIR")
        if finish:
            from priorbake.distributed.worker import finish as finish_store

            finish_store(cache_path, prior_name)
        cache = open_cache(cache_path)
        if prior_name not in cache.priors:
            out.print(f"{prior_name}: absent")
            sys.exit(1)
        prior = cache.prior(prior_name)
        done = int(prior.done.sum())
        state = prior.attrs["status"]
        out.print(f"{prior_name}: {done}/{len(prior)} views done, {state}")
        if done == len(prior) and state != "complete":
            # A bake over units whose last unit ended before the finishing step ran.
            out.print(
                f"  every view is done but the bake was not finished: `priorbake status "
                f"{cache_path} --prior {prior_name} --finish`"
            )
        sys.exit(0 if done == len(prior) and state == "complete" else 1)
