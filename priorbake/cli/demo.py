"""`priorbake demo`: the whole job on a generated scene."""

from __future__ import annotations

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from priorbake.cli.common import DEVICES, RateColumn, console, out, user_errors
from priorbake.cli.evaluation import print_eval
from priorbake.cli.inspection import print_report
from priorbake.cli.run import print_summary
from priorbake.errors import InputError


@click.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default="demo-out",
    show_default=True,
    help="Where the scene, cache and images go.",
)
@click.option(
    "--model", "model_name", default="planesweep", show_default=True, help="Any model `run` takes."
)
@click.option(
    "--weights", type=click.Path(dir_okay=False), help="Weights for a model that needs them."
)
@click.option(
    "--views",
    type=click.IntRange(16, 32),
    default=24,
    show_default=True,
    help="Cameras around the objects.",
)
@click.option("--size", default="320x240", show_default=True, help="Image size WxH.")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
def demo(
    out_dir: str, model_name: str, weights: str | None, views: int, size: str, device: str
) -> None:
    """Generate a synthetic scene, bake priors, then inspect and evaluate them."""
    import time

    from priorbake.demo import run_demo

    with user_errors():
        try:
            width, height = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise InputError(f"--size {size!r}: expected WIDTHxHEIGHT, e.g. 320x240") from None
        with Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            RateColumn(),
            TimeRemainingColumn(),
            console=console,
        ) as progress:
            task = progress.add_task(model_name, total=None)
            result = run_demo(
                out_dir,
                model_name=model_name,
                weights=weights,
                views=views,
                size=(width, height),
                device=device,
                on_scene=lambda root, s: console.print(
                    f"scene: {views} views {width}x{height} with ground truth -> {root} ({s:.1f} s)"
                ),
                progress=lambda n: progress.advance(task, n),
                on_start=lambda todo, done: progress.update(task, total=todo),
            )
        print_summary(result.summary)
        print_report(result.inspection)
        print_eval(result.evaluation, per_view=False)
    summary, report = result.summary, result.evaluation
    curves = result.plot or "none (the prior has no confidence to sparsify by)"
    out.print(
        f"preview: {result.preview}\nsparsification curves: {curves}\neval: {result.eval_json}"
    )
    if summary.prior == "planesweep":
        out.print("targets (planesweep, demo scene):")
        for check in report.target_checks(summary.prior):
            value = "-" if check["value"] is None else f"{check['value']:.4g}"
            verdict = (
                "met"
                if check["ok"]
                else ("missed" if check["by"] is None else f"missed by {check['by']:.4g}")
            )
            out.print(f"  {check['name']} {check['op']} {check['bound']}: {value} ({verdict})")
    out.print(f"demo finished in {time.perf_counter() - result.started:.1f} s")
