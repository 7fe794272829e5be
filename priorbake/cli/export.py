"""`priorbake export`: write a cached prior in another trainer's layout."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import click

from priorbake.cli.common import EXPORT_FAILURE, Interrupted, interrupted, out, user_errors

FORMAT_NAMES = ["cmgs", "nerfstudio", "npy", "ply"]


@contextmanager
def _stopped() -> Iterator[None]:
    """Ctrl-C or SIGTERM: an export renames its files in last, so nothing was changed."""
    try:
        yield
    except KeyboardInterrupt as exc:
        code = interrupted(exc).exit_code
        what = "terminated (SIGTERM)" if code == 143 else "interrupted"
        raise Interrupted(
            f"{what}; nothing in the folder was changed: rerun the same command", code
        ) from None


@click.command()
@click.argument("cache_path", type=click.Path())
@click.option("--prior", "prior_name", required=True, help="The prior to export.")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMAT_NAMES),
    required=True,
    help="cmgs: CMGS's .pt depth and confidence; nerfstudio: transforms.json, depth in mm, "
    "dn-splatter normals, sparse_pc.ply; npy: every map by name + cameras.json; "
    "ply: a coloured point cloud of the confident pixels.",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    help="Output folder [default: the layout's place in the scene folder].",
)
@click.option("--overwrite", is_flag=True, help="Replace files that exist.")
@click.option(
    "--scene-root",
    type=click.Path(file_okay=False),
    help="The scene folder, if it moved since the bake.",
)
@click.option("--split", help="Blender scenes: the split [default: the baked one].")
@click.option(
    "--min-confidence",
    type=click.FloatRange(0.0, 1.0),
    help="nerfstudio: depth below it is written as 0 [default: 0]; ply: pixels below it are "
    "left out [default: 0.5].",
)
@click.option(
    "--voxel-size",
    type=click.FloatRange(min=0.0, min_open=True),
    help="ply: average the points in voxels of this size (scene units).",
)
@click.option(
    "--partial",
    is_flag=True,
    help="Export the done views of a prior that has views not done (cmgs needs every view).",
)
def export(
    cache_path: str,
    prior_name: str,
    fmt: str,
    out_dir: str | None,
    overwrite: bool,
    scene_root: str | None,
    split: str | None,
    min_confidence: float | None,
    voxel_size: float | None,
    partial: bool,
) -> None:
    """Write a cached prior in the layout another trainer reads."""
    from priorbake.export.registry import export_cache

    with user_errors(EXPORT_FAILURE), _stopped():
        result = export_cache(
            cache_path,
            prior_name,
            fmt,
            out_dir,
            overwrite=overwrite,
            scene_root=scene_root,
            split=split,
            min_confidence=min_confidence,
            voxel_size=voxel_size,
            partial=partial,
        )
    meta = result.metadata
    what = f"{meta['points']} points" if "points" in meta else f"{meta['views']} views"
    out.print(f"{fmt}: {len(result)} files for {what} of '{meta['prior']}' -> {meta['out_dir']}")
    for note in meta["notes"]:
        out.print(f"note: {note}")
