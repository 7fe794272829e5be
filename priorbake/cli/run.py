"""`priorbake run`: bake one model's priors for one scene."""

from __future__ import annotations

from contextlib import ExitStack

import click
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from priorbake.cli.common import DEVICES, RateColumn, console, interrupted, out, user_errors
from priorbake.cli.scaleout import run_units, scaleout_options, scene_options, wants_units
from priorbake.errors import InputError, RunFailed


@click.command()
@click.option(
    "--model",
    "model_name",
    required=True,
    help="vggt, depth-anything-v2, depth-anything-v2-metric, stablenormal, planesweep, or any name with --spec.",
)
@scene_options
@click.option(
    "--data-root",
    envvar="PRIORBAKE_DATA",
    type=click.Path(file_okay=False),
    help="Folder of datasets [env PRIORBAKE_DATA; default ./data].",
)
@click.option(
    "--cache-dir",
    envvar="PRIORBAKE_CACHE",
    default="cache",
    show_default=True,
    type=click.Path(file_okay=False),
    help="Cache root [env PRIORBAKE_CACHE].",
)
@click.option(
    "--weights",
    type=click.Path(dir_okay=False),
    help="ONNX file [default models/<model>.onnx; env PRIORBAKE_MODELS sets the folder].",
)
@click.option(
    "--spec",
    type=click.Path(dir_okay=False),
    help="TOML spec of a single-view model (see `priorbake models --guide`).",
)
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
@click.option(
    "--scale",
    type=float,
    default=1.0,
    show_default=True,
    help="Store maps at this fraction of the image size (K scaled to match).",
)
@click.option(
    "--split", default="train", show_default=True, help="Blender scenes: transforms_<split>.json."
)
@click.option(
    "--name", "prior_name", help="Prior group name in the cache [default: the model name]."
)
@click.option(
    "--max-frames",
    type=click.IntRange(min=1),
    help="VGGT: frames in one forward pass [default 32].",
)
@click.option(
    "--context",
    type=click.IntRange(min=0),
    help="VGGT: extra neighbouring views per window, run but not written.",
)
@click.option(
    "--alignment",
    type=click.Choice(["pass", "view"]),
    help="VGGT: one depth scale per forward pass (pass, the default) or an affine fit per view.",
)
@click.option("--num-planes", type=click.IntRange(min=2), help="planesweep: depth planes.")
@click.option(
    "--neighbours", type=click.IntRange(min=1), help="planesweep: neighbour views per view."
)
@click.option(
    "--resolution",
    type=click.IntRange(min=16),
    help="planesweep: long side of the matching resolution.",
)
@click.option(
    "--confidence",
    "confidence_mode",
    type=click.Choice(["model", "consistency"]),
    default="model",
    show_default=True,
    help="consistency: also derive a multi-view consistency confidence (monocular priors).",
)
@click.option(
    "--undistort",
    is_flag=True,
    help="Undistort a distorted COLMAP scene first (into <scene>/priorbake_undistorted).",
)
@click.option(
    "--force",
    is_flag=True,
    help="Replace a cache or prior made from other images, weights or options.",
)
@click.option(
    "--dry-run", is_flag=True, help="Print the scene and the forward-pass plan; write nothing."
)
@scaleout_options
def run(
    model_name,
    scene,
    scenes_file,
    data_root,
    cache_dir,
    weights,
    spec,
    device,
    scale,
    split,
    prior_name,
    max_frames,
    context,
    alignment,
    num_planes,
    neighbours,
    resolution,
    confidence_mode,
    undistort,
    force,
    dry_run,
    **scaleout,
):
    """Bake one model's priors for one scene, or a dataset over work units, into the cache."""
    from priorbake.entry import import_pycolmap

    import_pycolmap()  # before anything imports it with glog's SIGTERM handler
    from priorbake.bake.pipeline import bake
    from priorbake.cache.layout import store_path
    from priorbake.models.registry import load_model
    from priorbake.scene import expand_scenes, load_scene

    with user_errors(), ExitStack() as models:
        scenes = expand_scenes(scene, scenes_file, data_root)
        options = {
            "max_frames": max_frames,
            "context": context,
            "alignment": alignment,
            "num_planes": num_planes,
            "neighbours": neighbours,
            "resolution": resolution,
        }
        _check_options(model_name, spec, options)
        if wants_units(scenes, cache_dir, scaleout["shard"], scaleout["executor"]):
            from priorbake.distributed.plan import BakeRequest

            request = BakeRequest.from_options(
                model_name,
                scenes,
                None,
                cache_dir=cache_dir,
                data_root=data_root,
                weights=weights,
                spec=spec,
                device=device,
                scale=scale,
                split=split,
                prior=prior_name,
                undistort=undistort,
                options=options,
            )
            return run_units(
                request,
                {"--force": force},
                {**scaleout, "confidence": confidence_mode},
                dry_run=dry_run,
            )
        loaded = load_scene(scenes[0], data_root, split=split, undistort=undistort)
        model = models.enter_context(
            load_model(
                model_name,
                weights=weights,
                device=device,
                spec=spec,
                options=options,
                hash_ahead=not dry_run,  # the bake records the weights' sha256
            )
        )
        fallback = getattr(getattr(model, "session", None), "fallback_message", None)
        for note in [*loaded.extras.get("warnings", []), *([fallback] if fallback else [])]:
            console.print(f"[yellow]note:[/] {escape(note)}")
        path = store_path(cache_dir, loaded.id, loaded.split)
        if dry_run:
            _print_plan(loaded, model, path)
            return
        console.print(f"{loaded.id}: {len(loaded.views)} views ({loaded.layout}) -> {path}")
        with Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            RateColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        ) as progress:
            task = progress.add_task(model.name, total=None)

            def on_start(to_write, skipped):
                if skipped:
                    console.print(f"resuming: {skipped} views already done")
                progress.update(task, total=to_write)

            try:
                summary = bake(
                    loaded,
                    model,
                    path,
                    force=force,
                    scale=scale,
                    name=prior_name,
                    progress=lambda n: progress.advance(task, n),
                    on_start=on_start,
                )
            except KeyboardInterrupt as exc:
                progress.stop()
                raise interrupted(exc) from None
        if confidence_mode == "consistency" and summary.status == "complete":
            from priorbake.derive.consistency import compute_consistency

            derived = compute_consistency(path, summary.prior, force=force)
            summary.notes.append(
                f"consistency confidence in prior '{derived.target}' ({derived.written} views written)"
            )
        print_summary(summary)
        if summary.failed:
            raise RunFailed(
                f"{len(summary.failed)} of {summary.total} views failed (listed above; the others are "
                f"written): fix the cause and rerun to retry them",
                list(summary.failed),
            )


def _check_options(model_name: str, spec, options: dict) -> None:
    owners = {
        "max_frames": "vggt",
        "context": "vggt",
        "alignment": "vggt",
        "num_planes": "planesweep",
        "neighbours": "planesweep",
        "resolution": "planesweep",
    }
    for key, value in options.items():
        if value is not None and (spec is not None or owners[key] != model_name):
            flag = "--" + key.replace("_", "-")
            raise InputError(f"{flag} applies to --model {owners[key]}, not {model_name}; drop it")


def _print_plan(scene, model, path) -> None:
    batches = model.plan(scene)
    out.print(
        f"scene {scene.id} ({scene.layout}): {len(scene.views)} views, sparse points: {scene.has_sparse}"
    )
    out.print(f"model {model.name}: {len(batches)} forward passes -> {path}")
    names = [v.name for v in scene.views]
    for k, batch in enumerate(batches):
        context = [names[i] for i in batch.run if i not in batch.write]
        line = f"  pass {k + 1}: writes {len(batch.write)} [{', '.join(names[i] for i in batch.write)}]"
        if context:
            line += f" + context {len(context)} [{', '.join(context)}]"
        out.print(line)


def print_summary(summary) -> None:
    table = Table(title=f"{summary.prior} -> {summary.cache_path}", show_header=False, box=None)
    table.add_row(
        "views",
        f"{summary.written} written, {summary.skipped} already done, {len(summary.failed)} failed, {summary.total} in scene",
    )
    table.add_row(
        "time",
        f"{summary.seconds:.1f} s ({summary.views_per_second:.2f} views/s), {summary.seconds_in_model:.2f} s in the model",
    )
    if summary.methods:
        table.add_row(
            "alignment", ", ".join(f"{k}: {v}" for k, v in sorted(summary.methods.items()))
        )
    unaligned = [(n, why) for n, why in getattr(summary, "unaligned", {}).items() if why]
    for name, why in unaligned[:3]:
        table.add_row("not aligned", escape(f"{name}: {why}"))
    if len(unaligned) > 3:
        table.add_row(
            "not aligned",
            f"... and {len(unaligned) - 3} more views (inspect --json lists every reason)",
        )
    table.add_row("status", summary.status)
    for name, reason in summary.failed.items():
        table.add_row("failed", escape(f"{name}: {reason}"))
    for note in summary.notes:
        table.add_row("note", escape(note))
    out.print(table)
