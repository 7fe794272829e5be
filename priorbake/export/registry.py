"""The export formats by name, and :func:`export_cache`, which runs one.

Each format module plans its files from an :class:`ExportContext`; the plan is
checked (no existing target unless ``overwrite``) before anything is written.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from priorbake.errors import InputError
from priorbake.export.cmgs import plan_cmgs
from priorbake.export.common import (
    BLENDER_LAYOUTS,
    ExportContext,
    ExportResult,
    Plan,
    run_plan,
)
from priorbake.export.nerfstudio import plan_nerfstudio
from priorbake.export.npy import plan_npy
from priorbake.export.ply import plan_ply

__all__ = ["FORMATS", "OPTION_FORMATS", "ExportFormat", "export_cache"]

#: The formats each format-specific option applies to.
OPTION_FORMATS = {"--min-confidence": ("nerfstudio", "ply"), "--voxel-size": ("nerfstudio", "ply")}


@dataclass(frozen=True)
class ExportFormat:
    """One export format: its planner and where it writes by default."""

    name: str
    summary: str
    plan: Callable[[ExportContext], Plan]
    default_out: Callable[[Path, str], Path]


FORMATS: dict[str, ExportFormat] = {
    f.name: f
    for f in (
        ExportFormat(
            "cmgs",
            "CMGS: (1, H, W) .pt depth and confidence beside images/ (or vggt/<split>/)",
            plan_cmgs,
            lambda root, prior: root,
        ),
        ExportFormat(
            "nerfstudio",
            "nerfstudio and dn-splatter: transforms.json, depths in mm, normals, sparse_pc.ply",
            plan_nerfstudio,
            lambda root, prior: root,
        ),
        ExportFormat(
            "npy",
            "every map under its own name + cameras.json",
            plan_npy,
            lambda root, prior: root / "priorbake_npy" / prior,
        ),
        ExportFormat(
            "ply",
            "a fused, coloured point cloud of the confident pixels",
            plan_ply,
            lambda root, prior: root / "priorbake_ply",
        ),
    )
}


def export_cache(
    cache_path: str | Path,
    prior: str,
    fmt: str,
    out_dir: str | Path | None = None,
    *,
    overwrite: bool = False,
    scene_root: str | Path | None = None,
    split: str | None = None,
    min_confidence: float | None = None,
    voxel_size: float | None = None,
    partial: bool = False,
) -> ExportResult:
    """Export a cached prior to another trainer's layout (see each format's module).

    Args:
        cache_path: the cache's ``.zarr`` folder.
        prior: the prior group to export (e.g. ``vggt`` or ``depth_anything+consistency``).
        fmt: a name in :data:`FORMATS`.
        out_dir: where to write; default the format's place in the scene folder.
        overwrite: replace existing files; without it an existing target is refused
            before anything is written.
        scene_root: the scene folder, when it moved since the bake (default: the
            cache's record of it).
        split: the Blender split (default: the cache's).
        min_confidence: nerfstudio: depth below it is written as 0 (default 0);
            ply: pixels below it are left out (default 0.5).
        voxel_size: ply (and a sparse_pc.ply made from the prior): average the
            points in voxels of this size, in scene units.
        partial: export the done views of a prior that has views not done (without
            it such a prior is refused: a trainer would silently train without them;
            CMGS, which needs every view, refuses it either way).
    Raises:
        InputError: an option that does not apply to ``fmt``, a ``split`` other than
            the cache's, ``min_confidence`` for a prior without confidence.
    Returns:
        :class:`ExportResult`: the paths written, and ``metadata``.
    """
    import priorbake

    spec = FORMATS.get(fmt)
    if spec is None:
        raise InputError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if min_confidence is not None and not 0.0 <= min_confidence <= 1.0:
        raise InputError(f"--min-confidence: expected a value in [0, 1], got {min_confidence}")
    for option, value in (("--min-confidence", min_confidence), ("--voxel-size", voxel_size)):
        if value is not None and fmt not in OPTION_FORMATS[option]:
            raise InputError(
                f"{option} applies to --format {' or '.join(OPTION_FORMATS[option])}, not {fmt}; drop it"
            )
    cache = priorbake.open_cache(cache_path)
    source = cache.prior(prior)
    scene = cache.scene
    layout = scene.get("layout", "colmap")
    stored_split = scene.get("split") or "train"
    if split is not None and layout not in BLENDER_LAYOUTS:
        raise InputError(
            f"--split applies to Blender scenes, and {cache.path} is {layout}; drop it"
        )
    if split is not None and split != stored_split:
        # A split's views share names with the other's (r_0 in both): exporting one
        # split's maps under the other's name would pair them with the wrong cameras.
        raise InputError(
            f"--split {split}: {cache.path} holds the {stored_split} split; export the cache "
            f"that `priorbake run ... --split {split}` writes, or drop --split"
        )
    if min_confidence is not None and fmt != "cmgs" and "confidence" not in source.arrays:
        raise InputError(
            f"--min-confidence: prior '{prior}' has no confidence; drop it, or run "
            f"`priorbake confidence {cache.path} --prior {prior}` and export '{prior}+consistency'"
        )
    root = Path(scene_root) if scene_root is not None else Path(scene["source"])
    if out_dir is None:
        if not root.is_dir():
            raise InputError(
                f"{root}: scene folder not found (the cache records it); pass --out or --scene-root"
            )
        out_dir = spec.default_out(root, prior)
    done = [int(i) for i in np.flatnonzero(np.asarray(source.done, dtype=bool))]
    if not done:
        raise InputError(
            f"{cache.path}: prior '{prior}' has no finished views to export; run `priorbake run` first"
        )
    not_done = [cache.names[i] for i in range(len(cache)) if i not in set(done)]
    # CMGS refuses these itself (it may export a +consistency group's views instead).
    if not_done and not partial and fmt != "cmgs":
        raise InputError(
            f"prior '{prior}' has {len(not_done)} of {len(cache)} views not done "
            f"(e.g. {not_done[0]!r}), which a trainer would then train without; finish the "
            f"bake (rerun `priorbake run`), or pass --partial to export the {len(done)} done views"
        )
    ctx = ExportContext(
        cache=cache,
        prior=source,
        requested=prior,
        out_dir=Path(out_dir),
        scene_root=root,
        blender=scene.get("layout", "colmap") in BLENDER_LAYOUTS,
        split=split or scene.get("split") or "train",
        done=done,
        options={"min_confidence": min_confidence, "voxel_size": voxel_size},
    )
    plan = spec.plan(ctx)
    written = run_plan(plan, overwrite, stale=ctx.stale)
    if not_done and partial:
        ctx.notes.append(
            f"--partial: {len(not_done)} of {len(cache)} views are not done and were left out "
            f"(e.g. {not_done[0]!r})"
        )
    confidence = None
    if "confidence" in ctx.prior.arrays:
        derived = (ctx.prior.attrs.get("confidence") or {}).get("derived")
        confidence = "derived" if derived else "model"
    metadata = {
        "format": fmt,
        "prior": ctx.prior.name,
        "model": ctx.prior.attrs.get("model"),
        "out_dir": str(ctx.out_dir),
        "depth_source": "depth" if "depth" in ctx.prior.arrays else None,
        "confidence": confidence,
        "views": len(ctx.done),
        "skipped": [cache.names[i] for i in range(len(cache)) if i not in set(ctx.done)],
        "notes": ctx.notes,
    }
    if "points" in ctx.options:
        metadata["points"] = ctx.options["points"]
    return ExportResult(written, metadata)
