"""`priorbake status`: whether a prior is complete (for Makefiles)."""

from __future__ import annotations

import sys

import click

from priorbake.cli.common import out, user_errors


@click.command()
@click.argument("cache_path", type=click.Path())
@click.option("--prior", "prior_name", required=True, help="The prior group to check.")
@click.option(
    "--finish",
    is_flag=True,
    help="First run the finishing step of a bake over work units (summary attributes, metadata).",
)
def status(cache_path, prior_name, finish):
    """Exit 0 when PRIOR is complete in CACHE_PATH, 1 when it is partial or absent (for Makefiles)."""
    from priorbake.cache.reader import open_cache

    with user_errors():
        if finish:
            from priorbake.cache.shared import finish_prior

            finish_prior(cache_path, prior_name)
        cache = open_cache(cache_path)
        if prior_name not in cache.priors:
            out.print(f"{prior_name}: absent")
            sys.exit(1)
        prior = cache.prior(prior_name)
        done = int(prior.done.sum())
        out.print(f"{prior_name}: {done}/{len(prior)} views done, {prior.attrs['status']}")
        sys.exit(0 if done == len(prior) else 1)
