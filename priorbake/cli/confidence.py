"""`priorbake confidence`: derive a multi-view consistency confidence."""

from __future__ import annotations

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from priorbake.cli.common import console, out, user_errors


@click.command()
@click.argument("cache_path", type=click.Path())
@click.option(
    "--prior", "prior_name", required=True, help="The prior to score (any prior, VGGT included)."
)
@click.option(
    "--neighbours",
    type=click.IntRange(min=1),
    default=4,
    show_default=True,
    help="Nearest posed views each view is checked against.",
)
@click.option(
    "--tau",
    type=click.FloatRange(min=0, min_open=True),
    default=0.01,
    show_default=True,
    help="Relative depth error at which agreement falls to 1/e.",
)
@click.option("--use-normals", is_flag=True, help="Also score the agreement of normals.")
@click.option(
    "--depth-prior",
    help="Take depth from this prior (for normals-only priors such as stablenormal).",
)
@click.option("--target", help="Prior group to write [default: <prior>+consistency].")
@click.option(
    "--force", is_flag=True, help="Recompute views already done, or with other parameters."
)
def confidence(
    cache_path: str,
    prior_name: str,
    neighbours: int,
    tau: float,
    use_normals: bool,
    depth_prior: str | None,
    target: str | None,
    force: bool,
) -> None:
    """Derive a multi-view consistency confidence for a cached prior."""
    from priorbake.derive.consistency import compute_consistency

    with user_errors():
        with Progress(
            TextColumn("[bold]consistency"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            console=console,
        ) as progress:
            task = progress.add_task("consistency", total=None)
            summary = compute_consistency(
                cache_path,
                prior_name,
                neighbours=neighbours,
                tau=tau,
                use_normals=use_normals,
                depth_prior=depth_prior,
                target=target,
                force=force,
                progress=lambda done, total: progress.update(task, completed=done, total=total),
            )
    out.print(
        f"{summary.source} -> {summary.target}: {summary.written} views written, "
        f"{summary.skipped} already done"
    )
    for name in summary.missing:
        out.print(f"[yellow]skipped[/] {name}: not done in '{summary.source}'")
