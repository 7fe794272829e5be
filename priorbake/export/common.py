"""What every export format shares: the export's context, the write plan, map helpers.

An export is planned before anything is written: a list of (path, make_writer)
pairs whose maps are read when their file is written. :func:`run_plan` checks
every target first and refuses an existing one unless ``overwrite``, writes each
file beside its target under a hidden name, and renames them into place only
once all are written: an export that fails or is interrupted leaves the folder
as it was, so rerunning the same command is never refused by its own files.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from priorbake.checks import check_dtype, check_shape
from priorbake.errors import InputError

if TYPE_CHECKING:
    from priorbake.cache.reader import Cache, Prior, PriorView

__all__ = [
    "BLENDER_LAYOUTS",
    "ExportContext",
    "ExportResult",
    "Plan",
    "STAGING_DIR",
    "Views",
    "encode_normals_png",
    "fill_nearest",
    "opengl_from_cam_from_world",
    "relpath",
    "require_scene_depth",
    "run_plan",
    "save_json",
    "save_npy",
    "save_text",
    "unique_stems",
    "write_bytes",
]

BLENDER_LAYOUTS = ("blender", "nerf_synthetic", "shiny_blender")

#: The hidden folder an export writes into before it renames its files into place.
STAGING_DIR = ".priorbake-export"

# (path, make_writer): make_writer() returns the function that writes the file (at a
# staging path: a writer that refers to its final place, such as a relative link, is
# given that place itself).
Plan = list[tuple[Path, Callable[[], Callable[[Path], None]]]]


class ExportResult(list):
    """The paths written (a ``list[Path]``), with ``metadata`` about the export.

    metadata keys: format, prior (the group exported), model, out_dir,
    depth_source ("depth" | None), confidence ("model" | "derived" | None),
    views (exported), skipped (names of views not done), notes (one line per fact).
    """

    def __init__(self, paths: Iterable[Path], metadata: dict):
        super().__init__(paths)
        self.metadata = metadata


@dataclass
class ExportContext:
    """One export's inputs, resolved: the cache, the prior group, where to write.

    Attributes:
        cache: the open :class:`priorbake.cache.reader.Cache`.
        prior: the prior group exported (may be ``<name>+consistency``).
        requested: the prior name the user asked for.
        out_dir: the output folder.
        scene_root: the scene folder (the cache's record of it, or ``--scene-root``).
        blender: whether the scene is a Blender split.
        split: the Blender split (``train`` for other layouts).
        done: indices of the views done in the prior.
        notes: one line per fact, shown by the CLI.
        stale: see the field.
    """

    cache: Cache
    prior: Prior
    requested: str
    out_dir: Path
    scene_root: Path
    blender: bool
    split: str
    done: list[int]
    options: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: Files of the layout that this export does not write and would leave beside its
    #: own, from an earlier export (e.g. another prior's confidences).
    stale: list[Path] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        return self.cache.names


class Views:
    """One view's maps at a time (the plan is made up front, the maps read when written)."""

    def __init__(self, prior: Prior) -> None:
        self.prior = prior
        self.index: int | None = None
        self.view: PriorView | None = None

    def __call__(self, index: int) -> PriorView:
        if self.view is None or self.index != index:
            self.view = self.prior[index]
            self.index = index
        return self.view


def require_scene_depth(ctx: ExportContext, fmt: str) -> None:
    """Refuse to write a prior's depth as depth unless it is in scene units in every view.

    A raw model map (disparity, relative or metric depth of unknown scale) is
    not depth in the scene's units; trainers would take it for that.
    """
    prior = ctx.prior
    attrs = prior.attrs.get("depth") or {}
    name = ctx.requested
    raw_hint = f"or export the raw map by name with `priorbake export {ctx.cache.path} --prior {name} --format npy` (depth_model/)"
    if "depth" not in prior.arrays and "depth_model" not in prior.arrays:
        raise InputError(f"prior '{name}' has no depth; the {fmt} export needs depth")
    if attrs.get("units") != "scene" or "depth" not in prior.arrays:
        kind = attrs.get("kind", "unknown")
        raise InputError(
            f"prior '{name}' is not in scene units (its depth is the model's raw {kind} map); "
            f"bake it on a scene with sparse points or cameras so it is aligned, {raw_hint}"
        )
    if attrs.get("aligned") == "partial":
        unaligned = [ctx.names[i] for i in ctx.done if np.isnan(prior[i].alignment[0])]
        if unaligned:
            raise InputError(
                f"prior '{name}': {len(unaligned)} views are not in scene units (e.g. {unaligned[0]!r}); "
                f"bake those views with sparse points, {raw_hint}"
            )


def unique_stems(
    names: list[str], indices: Iterable[int], stem_of: Callable[[str], str]
) -> dict[int, str]:
    """``{view index: file stem}``, refusing two views whose files would collide."""
    stems = {int(i): stem_of(names[i]) for i in indices}
    seen: dict[str, int] = {}
    for i, stem in stems.items():
        if stem in seen:
            raise InputError(
                f"views {names[seen[stem]]!r} and {names[i]!r} share the file stem {stem!r}, so their "
                f"exported files would collide; export the splits or folders separately"
            )
        seen[stem] = i
    return stems


def relpath(path: Path, start: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path(start).resolve())).as_posix()


def opengl_from_cam_from_world(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenGL axes (x right, y up, z backward) from an OpenCV ``[R|t]``.

    The inverse of the Blender conversion in docs/conventions.md (flip y and z columns, invert).

    Args:
        cam_from_world: (3, 4) float.
    Returns:
        (4, 4) float64.
    """
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    check_shape("cam_from_world", cam_from_world, "3 4")
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    c2w[:3, 1:3] *= -1.0
    return c2w


def fill_nearest(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Each invalid pixel takes the value of its nearest valid pixel (L2 distance).

    Args:
        values: (H, W) or (H, W, C) float.
        valid: (H, W) bool; at least one True.
    Returns:
        A float32 copy of ``values`` with every pixel finite.
    """
    values = np.asarray(values)
    dims = check_shape("values", values, "H W | H W C")
    check_dtype("values", values, "floating")
    valid = np.asarray(valid, dtype=bool)
    check_shape("valid", valid, "H W", dims)
    out = np.array(values, dtype=np.float32, copy=True)
    if valid.all():
        return out
    if not valid.any():
        raise InputError("fill_nearest: the map has no valid pixel to fill from")
    # distanceTransform measures to the nearest zero pixel; the labels name it.
    _, labels = cv2.distanceTransformWithLabels(
        (~valid).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    rows, cols = np.nonzero(valid)
    # Labels number the zero pixels in row-major scan order starting at 1.
    src = labels - 1
    out[~valid] = out[rows[src[~valid]], cols[src[~valid]]]
    return out


def encode_normals_png(normal: np.ndarray) -> np.ndarray:
    """(H, W, 3) OpenCV-frame unit normals -> (H, W, 3) uint8 BGR for ``cv2.imwrite``.

    RGB = round(255 (n_gl + 1) / 2) with n_gl = n * (1, -1, -1), the OpenGL camera
    frame that dn-splatter decodes (``(2 rgb / 255 - 1) diag(1, -1, -1)``). Every
    pixel must be finite: fill unknown normals before encoding.
    """
    n = np.asarray(normal, dtype=np.float32)
    check_shape("normal", n, "H W 3")
    if not np.isfinite(n).all():
        raise InputError("encode_normals_png: the normal map has NaN pixels; fill them first")
    n = n * np.array([1.0, -1.0, -1.0], np.float32)
    rgb = np.clip(np.rint((n + 1.0) * 127.5), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(rgb[..., ::-1])


def write_bytes(path: Path, data: bytes | memoryview) -> None:
    """Write a file whole with plain file writes, so that a full disk is an OSError with
    its errno (numpy's and torch's own writers report it without one)."""
    with open(path, "wb") as f:
        f.write(data)


def save_npy(array: np.ndarray) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        buffer = io.BytesIO()
        np.save(buffer, np.ascontiguousarray(array, dtype=np.float32))
        write_bytes(path, buffer.getbuffer())

    return write


def save_text(text: str) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        write_bytes(path, text.encode("utf-8"))

    return write


def save_json(doc: dict) -> Callable[[Path], None]:
    return save_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")


def run_plan(plan: Plan, overwrite: bool, stale: Iterable[Path] = ()) -> list[Path]:
    """Check every target, write them all aside, then rename them into place.

    ``stale``: files an earlier export left that this one would not replace; they
    are removed with ``overwrite`` and refused without it.
    """
    paths = [p for p, _ in plan]
    if len(set(paths)) != len(paths):
        raise InputError("export: two views map to the same file; check the view names")
    stale = [p for p in stale if p.exists() or p.is_symlink()]
    if not overwrite:
        for path in [*paths, *stale]:
            if path.exists() or path.is_symlink():
                raise InputError(
                    f"{path}: already exists; pass --overwrite to replace it, or another --out"
                )
    # One hidden folder beside the targets (the same file system, so the renames are
    # atomic), and not in the layout's folders, whose listings trainers read.
    staging = Path(os.path.commonpath([p.parent for p in paths])) / STAGING_DIR
    if staging.exists():
        shutil.rmtree(staging)  # what an export killed part way left
    made = [d for d in (staging.parent, *staging.parent.parents) if not d.exists()]
    finished = False
    try:
        for path, make in plan:
            hidden = staging / path.relative_to(staging.parent)
            hidden.parent.mkdir(parents=True, exist_ok=True)
            try:
                make()(hidden)
            except OSError as exc:
                if exc.filename is not None:
                    raise
                raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
            os.replace(staging / path.relative_to(staging.parent), path)
        for path in stale:
            path.unlink()
        finished = True
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if not finished:  # the folders this export made, if it left nothing in them
            for folder in made:
                with contextlib.suppress(OSError):
                    folder.rmdir()
    return [path for path, _ in plan]
