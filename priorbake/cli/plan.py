"""`priorbake plan`: the work units of a bake, without running a model."""

from __future__ import annotations

import click

from priorbake.cli.common import user_errors
from priorbake.cli.scaleout import print_units, scene_options


@click.command()
@click.option("--model", "model_name", required=True, help="The model, as for `priorbake run`.")
@scene_options
@click.option(
    "--data-root",
    envvar="PRIORBAKE_DATA",
    type=click.Path(file_okay=False),
    help="Folder of datasets [env PRIORBAKE_DATA; default ./data].",
)
@click.option(
    "--cache-dir", envvar="PRIORBAKE_CACHE", default="cache", show_default=True, help="Cache root."
)
@click.option(
    "--weights",
    type=click.Path(dir_okay=False),
    help="VGGT: the export, read for its frame count only (no session is opened).",
)
@click.option("--spec", type=click.Path(dir_okay=False), help="TOML spec of a single-view model.")
@click.option("--split", default="train", show_default=True, help="Blender scenes' split.")
@click.option("--name", "prior_name", help="Prior group name [default: the model name].")
@click.option("--max-frames", type=click.IntRange(min=1), help="VGGT: frames per pass.")
@click.option("--context", type=click.IntRange(min=0), help="VGGT: context views per pass.")
@click.option("--neighbours", type=click.IntRange(min=1), help="planesweep: neighbours per view.")
@click.option("--shard", help="Only shard K/N of the units.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object per unit, one a line.")
def plan(
    model_name,
    scene,
    scenes_file,
    data_root,
    cache_dir,
    weights,
    spec,
    split,
    prior_name,
    max_frames,
    context,
    neighbours,
    shard,
    as_json,
):
    """Print the work units of a bake (scene, prior, passes; views to run and to write)."""
    from priorbake.cli.run import _check_options
    from priorbake.distributed.plan import BakeRequest, plan_bake
    from priorbake.distributed.units import parse_shard, select_shard

    with user_errors():
        options = {"max_frames": max_frames, "context": context, "neighbours": neighbours}
        _check_options(model_name, spec, options)
        request = BakeRequest.from_options(
            model_name,
            list(scene),
            scenes_file,
            cache_dir=cache_dir,
            data_root=data_root,
            weights=weights,
            spec=spec,
            split=split,
            prior=prior_name,
            options=options,
        )
        units = select_shard(plan_bake(request), parse_shard(shard) if shard else None)
        print_units(units, as_json=as_json)
