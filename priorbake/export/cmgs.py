"""CMGS (Zero-4869/ConfidenceMattersGS, PGSR-derived): depth and confidence ``.pt`` files.

Where CMGS looks (``scene/cameras.py``, ``Camera.__init__``): in the folder
above the image's folder, ``depth_vggt/<name>_depth.pt`` and
``conf_vggt/<name>_conf.pt`` for COLMAP scenes (``<name>`` is the image's base
name up to its first dot, as ``scene/dataset_readers.py`` cuts it), and
``vggt/<split>/depth/<stem>_depth.pt`` and ``vggt/<split>/conf/<stem>_conf.pt``
for Blender splits. The folder names are CMGS's and do not change with the prior.

What it does with them (``process_image``): ``torchvision.transforms.Resize`` to
the training resolution *before* it adds a channel axis, so both maps are saved
(1, H, W) float32; confidence is then min-max normalised per view (a constant
map would become NaN, so one is refused) and zeroed outside the image's alpha
mask, as the depth is. Its depth fit (``train.py``, ``align_depth``) is an
unweighted least-squares scale and shift over every pixel of that mask, so a
pixel without depth is written as the nearest valid depth (which a scale and
shift maps as it maps its neighbour) with confidence 0, never as 0.

CMGS needs a confidence file for every view. A prior without confidence
exports its consistency confidence (the ``<prior>+consistency`` group that
``priorbake confidence`` writes), or is refused.
"""

from __future__ import annotations

import io
from functools import partial
from pathlib import Path

import numpy as np

from priorbake.errors import InputError
from priorbake.export.common import (
    ExportContext,
    Plan,
    Views,
    fill_nearest,
    require_scene_depth,
    unique_stems,
    write_bytes,
)

__all__ = ["TORCH_MISSING", "cmgs_maps", "cmgs_stem", "plan_cmgs"]

TORCH_MISSING = (
    "the cmgs export needs torch: pip install 'priorbake[torch]' (or torch==2.13.0 here)"
)


def cmgs_stem(name: str, blender: bool) -> str:
    """The ``image_name`` CMGS gives a view.

    COLMAP: ``os.path.basename(path).split(".")[0]`` (the first dot ends it);
    Blender: ``Path(file_path + ".png").stem``.
    """
    base = Path(name).name
    return Path(base).stem if blender else base.split(".")[0]


def cmgs_maps(depth: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One view's CMGS maps from a scene-unit depth and its confidence.

    Args:
        depth: (H, W) float, NaN where invalid; at least one finite pixel.
        confidence: (H, W) float in [0, 1], NaN where unknown.
    Returns:
        depth (1, H, W) float32 with holes filled by the nearest valid depth;
        confidence (1, H, W) float32, 0 where the depth was filled or unknown.
    """
    depth = np.asarray(depth, dtype=np.float32)
    confidence = np.asarray(confidence, dtype=np.float32)
    if depth.ndim != 2 or confidence.shape != depth.shape:
        raise InputError(
            f"cmgs_maps: expected depth (H, W) and confidence of the same shape, "
            f"got {depth.shape} and {confidence.shape}"
        )
    valid = np.isfinite(depth) & (depth > 0)
    filled = fill_nearest(np.where(valid, depth, 0.0), valid)
    conf = np.where(valid & np.isfinite(confidence), confidence, 0.0).astype(np.float32)
    return filled[None], conf[None]


def _confidence_source(ctx: ExportContext):
    """The prior group whose depth and confidence CMGS gets."""
    from priorbake.derive.consistency import derived_prior_name

    prior = ctx.prior
    if "confidence" in prior.arrays:
        return prior
    derived = derived_prior_name(ctx.requested)
    if derived in ctx.cache.priors:
        ctx.notes.append(
            f"prior '{ctx.requested}' has no confidence of its own: exported '{derived}' (multi-view consistency)"
        )
        return ctx.cache.prior(derived)
    raise InputError(
        f"prior '{ctx.requested}' has no confidence and CMGS needs one for every view; derive one with "
        f"`priorbake confidence {ctx.cache.path} --prior {ctx.requested}`, then export again"
    )


def plan_cmgs(ctx: ExportContext) -> Plan:
    try:
        import torch
    except ImportError:
        raise InputError(TORCH_MISSING) from None
    ctx.prior = _confidence_source(ctx)
    require_scene_depth(ctx, "cmgs")
    done = [i for i in ctx.done if bool(ctx.prior.done[i])]
    missing = [ctx.names[i] for i in range(len(ctx.names)) if i not in set(done)]
    if missing:
        raise InputError(
            f"prior '{ctx.prior.name}' has {len(missing)} views not done (e.g. {missing[0]!r}) and CMGS loads "
            f"a depth and a confidence file for every view; finish the bake (rerun `priorbake run`), then export"
        )
    ctx.done = done
    stems = unique_stems(ctx.names, done, lambda n: cmgs_stem(n, ctx.blender))
    if ctx.out_dir.resolve() != ctx.scene_root.resolve():
        ctx.notes.append(
            f"CMGS looks for these folders in the scene folder ({ctx.scene_root}); move them there"
        )
    if ctx.blender:
        base = ctx.out_dir / "vggt" / ctx.split
        depth_dir, conf_dir = base / "depth", base / "conf"
        _note_other_splits(ctx)
    else:
        depth_dir, conf_dir = ctx.out_dir / "depth_vggt", ctx.out_dir / "conf_vggt"
    views = Views(ctx.prior)
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def maps(i: int):
        if i not in cache:
            cache.clear()
            view = views(i)
            if not np.isfinite(view.depth).any():
                raise InputError(
                    f"view {ctx.names[i]!r} of prior '{ctx.requested}' has no valid depth; CMGS needs depth "
                    f"for every view: rebake it or drop the view from the scene"
                )
            depth, conf = cmgs_maps(view.depth, view.confidence)
            if not conf.max() > conf.min():
                raise InputError(
                    f"view {ctx.names[i]!r}: its confidence is constant ({float(conf.max()):g}), which CMGS's "
                    f"min-max normalisation turns into NaN; derive a consistency confidence with "
                    f"`priorbake confidence {ctx.cache.path} --prior {ctx.requested}`"
                )
            cache[i] = (depth, conf)
        return cache[i]

    def save(i: int, which: int):
        def write(path: Path) -> None:
            array = np.ascontiguousarray(maps(i)[which], dtype=np.float32)
            # A fresh tensor, so torch.save stores this map and nothing else; saved to
            # memory first, since torch's own file writer reports a full disk without errno.
            buffer = io.BytesIO()
            torch.save(torch.from_numpy(array).clone(), buffer)
            write_bytes(path, buffer.getbuffer())

        return write

    plan: Plan = []
    for i, stem in stems.items():
        plan.append((depth_dir / f"{stem}_depth.pt", partial(save, i, 0)))
        plan.append((conf_dir / f"{stem}_conf.pt", partial(save, i, 1)))
    return plan


def _note_other_splits(ctx: ExportContext) -> None:
    """CMGS's Blender reader loads the test split's cameras too, each needing its files."""
    for split in ("train", "test"):
        if split == ctx.split or not (ctx.scene_root / f"transforms_{split}.json").is_file():
            continue
        if not (ctx.out_dir / "vggt" / split / "depth").is_dir():
            ctx.notes.append(
                f"CMGS also loads the {split} split's cameras (transforms_{split}.json) and needs vggt/{split}/: "
                f"bake that split (`priorbake run ... --split {split}`) and export its cache too"
            )
