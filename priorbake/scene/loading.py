"""What the scene loaders (COLMAP, Blender, DTU IDR) share: file names, masks, the Scene they build.

Each loader reads its own camera format and hands its views here, so every
loader resolves paths, finds masks, orders views and refuses duplicates alike.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from priorbake.errors import InputError
from priorbake.scene.images import image_has_alpha
from priorbake.scene.types import Scene, View

__all__ = [
    "IMAGE_EXTENSIONS",
    "MASK_DIRS",
    "build_scene",
    "find_mask",
    "find_mask_dir",
    "image_view",
    "natural_key",
]

IMAGE_EXTENSIONS = (
    ".png",
    ".jpg",
    ".jpeg",
    ".JPG",
    ".JPEG",
    ".PNG",
    ".tif",
    ".tiff",
    ".bmp",
    ".webp",
    ".exr",
)
#: Folders beside the images that hold per-image masks, in the order they are looked for.
MASK_DIRS = ("mask", "masks")


def natural_key(name: str) -> tuple[tuple[int, int, str], ...]:
    """Sort key that compares digit runs as numbers (``r_2`` before ``r_10``)."""
    return tuple(
        (0, int(p), p) if p.isdigit() else (1, 0, p) for p in re.split(r"(\d+)", name) if p
    )


def find_mask_dir(root: Path) -> Path | None:
    """The scene's mask folder (``mask/`` or ``masks/``), or None."""
    for name in MASK_DIRS:
        if (root / name).is_dir():
            return root / name
    return None


def find_mask(mask_dir: Path | None, name: str) -> Path | None:
    """The mask file for an image name: same relative name, same stem with any image
    extension, or (DTU's two numberings, ``000000.png`` vs ``000.png``) the same number."""
    if mask_dir is None:
        return None
    rel = Path(name)
    candidates = [mask_dir / rel]
    candidates += [mask_dir / rel.with_suffix(ext) for ext in (".png", ".jpg", ".PNG", ".JPG")]
    candidates += [mask_dir / rel.parent / (rel.name + ".png")]
    if rel.stem.isdigit():
        number = int(rel.stem)
        for width in (3, 4, 5, 6, 0):
            stem = f"{number:0{width}d}" if width else str(number)
            candidates += [mask_dir / rel.parent / f"{stem}{ext}" for ext in (".png", ".jpg")]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    return None


def image_view(
    name: str,
    image_path: Path,
    size: tuple[int, int],
    K: np.ndarray,
    cam_from_world: np.ndarray,
    *,
    mask_dir: Path | None = None,
    **sparse: Any,
) -> View:
    """A :class:`View` of an image file: path resolved, mask found, alpha read from the file.

    Args:
        name: the image name relative to the scene's image folder.
        K: (3, 3) intrinsics; cam_from_world: (3, 4).
        mask_dir: the scene's mask folder, or None.
        sparse: ``points2d`` (P, 2) and ``points_depth`` (P,) when the scene has sparse points.
    """
    return View(
        name=name,
        image_path=image_path.resolve(),
        size=size,
        K=K,
        cam_from_world=cam_from_world,
        mask_path=find_mask(mask_dir, name),
        alpha_mask=image_has_alpha(image_path),
        **sparse,
    )


def build_scene(
    views: Sequence[View],
    *,
    scene_id: str,
    layout: str,
    root: Path,
    image_dir: Path,
    source: Path,
    entries: str = "views",
    **fields: Any,
) -> Scene:
    """The :class:`Scene` of a loader's views, in natural name order.

    Args:
        views: the views, in any order.
        root, image_dir: the scene and image folders (resolved here).
        source: the file the views come from, named when two views share an image.
        entries: what the file calls its views (``"frames"``), for that message.
        fields: the rest of :class:`Scene` (``points3d``, ``split``, ``extras``).
    """
    ordered = sorted(views, key=lambda v: natural_key(v.name))
    names = [v.name for v in ordered]
    if len(set(names)) != len(names):
        raise InputError(
            f"{source}: the same image appears in several {entries}; remove the duplicates"
        )
    return Scene(
        id=scene_id,
        layout=layout,
        root=root.resolve(),
        image_dir=image_dir.resolve(),
        views=ordered,
        **fields,
    )
