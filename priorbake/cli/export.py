"""`priorbake export`: write a cached prior in another trainer's layout."""

from __future__ import annotations

import click

from priorbake.cli.common import out, user_errors


@click.command()
@click.argument("cache_path", type=click.Path())
@click.option("--prior", "prior_name", required=True, help="The prior to export.")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["cmgs", "nerfstudio", "npy"]),
    required=True,
    help="cmgs: the authors' trainer (.pt beside images/); nerfstudio: depth .npy + "
    "transforms.json + dn-splatter normals; npy: plain arrays + cameras.json.",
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
def export(
    cache_path: str,
    prior_name: str,
    fmt: str,
    out_dir: str | None,
    overwrite: bool,
    scene_root: str | None,
    split: str | None,
) -> None:
    """Write a cached prior in the layout another trainer reads."""
    from priorbake.export.formats import export_cache

    with user_errors():
        result = export_cache(
            cache_path,
            prior_name,
            fmt,
            out_dir,
            overwrite=overwrite,
            scene_root=scene_root,
            split=split,
        )
    meta = result.metadata
    out.print(f"{fmt}: {len(result)} files for {meta.get('views')} views -> {meta.get('out_dir')}")
    out.print(
        f"depth from {meta.get('depth_source')} ({meta.get('depth_units')} units), confidence: "
        f"{meta.get('confidence')}"
    )
    for note in meta.get("notes", []):
        out.print(f"note: {note}")
