"""`priorbake eval`: measure priors against ground truth."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click
from rich.markup import escape
from rich.table import Table

from priorbake.cli.common import out, user_errors

if TYPE_CHECKING:
    from priorbake.evaluate.evaluation import EvalReport


@click.command(name="eval")
@click.argument("cache_path", type=click.Path())
@click.option(
    "--prior",
    "priors",
    multiple=True,
    required=True,
    help="Prior to evaluate (repeat to compare side by side).",
)
@click.option(
    "--scene-root",
    type=click.Path(file_okay=False),
    help="Scene with ground truth [default: the baked scene].",
)
@click.option(
    "--per-view/--scene-only", default=True, show_default=True, help="Show a row per view."
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option(
    "--plot", type=click.Path(dir_okay=False), help="Write the sparsification curves as a PNG."
)
def eval_(
    cache_path: str,
    priors: tuple[str, ...],
    scene_root: str | None,
    per_view: bool,
    as_json: bool,
    plot: str | None,
) -> None:
    """Measure priors against the scene's ground-truth depth and normals."""
    from priorbake.evaluate.evaluation import evaluate_cache
    from priorbake.report.plots import check_png_path, plot_sparsification

    with user_errors():
        if plot:
            check_png_path(plot, "--plot")  # before the evaluation, not after it
        report = evaluate_cache(cache_path, list(priors), scene_root)
        if plot:
            plot_sparsification(report, plot)
    if as_json:
        out.print_json(report.dumps())
        return
    print_eval(report, per_view)
    if plot:
        out.print(f"sparsification plot: {plot}")


def print_eval(report: EvalReport, per_view: bool) -> None:
    from priorbake.evaluate.evaluation import TABLE_COLUMNS

    table = Table(*[title for _, title, _ in TABLE_COLUMNS], title=f"eval {report.cache_path}")
    for row in report.table_rows(per_view=per_view):
        table.add_row(*[escape(c) for c in row])
    out.print(table)
    out.print(
        "depth: AbsRel, RMSE (scene units), d<1.25; normals: angular error in degrees over the "
        "foreground; "
        "@C: pixels with C > 0.5; AUSE against the oracle ordering (rnd: a random ordering)"
    )
    for note in report.notes:
        out.print(f"note: {escape(note)}")
