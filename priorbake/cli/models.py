"""`priorbake models`: which models priorbake knows, and whether their weights are in place."""

from __future__ import annotations

import click
from rich.table import Table

from priorbake.cli.common import out


@click.command()
@click.option(
    "--models-dir",
    envvar="PRIORBAKE_MODELS",
    type=click.Path(file_okay=False),
    help="Where weights are looked for [env PRIORBAKE_MODELS; default ./models].",
)
@click.option(
    "--guide",
    is_flag=True,
    help="Print the model guide: where each model comes from, its I/O contract, spec files.",
)
def models(models_dir: str | None, guide: bool) -> None:
    """List the models priorbake knows, whether their weights are in place, and the active runtime."""
    from priorbake.models.onnx import runtime_summary
    from priorbake.models.registry import MODELS, default_weights
    from priorbake.resources import model_guide

    if guide:
        click.echo(model_guide())
        return

    table = Table("model", "kind", "weights", "status")
    for info in MODELS.values():
        if not info.needs_weights:
            table.add_row(info.name, info.kind, "-", "ready (no weights)")
            continue
        path = default_weights(info.name, models_dir)
        table.add_row(
            info.name,
            info.kind,
            str(path),
            "found" if path.is_file() else "missing (see `priorbake models --guide`)",
        )
    out.print(table)
    out.print(runtime_summary())
