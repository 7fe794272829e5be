"""Cache cameras in the conventions of 3DGS-derived trainers (PGSR and its descendants).

3DGS stores, per camera, ``R`` = the transpose of the cam_from_world rotation
(its COLMAP reader does ``R = qvec2rotmat(qvec).T``), ``T`` = the translation
t of cam_from_world, and the fields of view ``FoVx``, ``FoVy`` from the
focal lengths at the original image size. Its ``-r`` option picks the
training resolution: 1, 2, 4, 8 divide the image size (rounded); -1 shrinks
images wider than 1600 pixels to width 1600; any other positive value is the
target width.
"""

from __future__ import annotations

import math
from pathlib import PurePosixPath
from typing import Any

import numpy as np

from priorbake.checks import as_K, as_size, check_shape
from priorbake.errors import InputError
from priorbake.geometry.resample import scale_intrinsics

__all__ = ["focal2fov", "fov2focal", "pgsr_camera", "pgsr_cameras", "training_size"]

_AUTO_MAX_WIDTH = 1600


def focal2fov(focal: float, pixels: float) -> float:
    """Field of view in radians of a focal length over ``pixels`` (3DGS's ``focal2fov``)."""
    return 2.0 * math.atan(pixels / (2.0 * focal))


def fov2focal(fov: float, pixels: float) -> float:
    """Focal length in pixels of a field of view in radians over ``pixels`` (3DGS's ``fov2focal``)."""
    return pixels / (2.0 * math.tan(fov / 2.0))


def training_size(size: tuple[int, int], resolution_scale: float = 1) -> tuple[int, int]:
    """The (w, h) a 3DGS trainer trains at for an image of ``size`` under ``-r resolution_scale``.

    Args:
        size: (w, h) of the stored image/maps.
        resolution_scale: the trainer's ``-r`` value: 1, 2, 4, 8 (divide), -1 (auto:
            width at most 1600), or another positive number (the target width).
    Returns:
        (w, h) ints.
    """
    w, h = as_size("size", size)
    r = resolution_scale
    if r in (1, 2, 4, 8):
        return round(w / r), round(h / r)
    if r == -1:
        down = w / _AUTO_MAX_WIDTH if w > _AUTO_MAX_WIDTH else 1.0
    elif r > 0:
        down = w / float(r)
    else:
        raise InputError(
            f"resolution_scale: expected 1, 2, 4, 8, -1 or a target width > 0 (3DGS's -r), got {r}"
        )
    return int(w / down), int(h / down)


def pgsr_camera(
    K: np.ndarray,
    cam_from_world: np.ndarray,
    size: tuple[int, int],
    resolution_scale: float = 1,
    *,
    name: str = "",
) -> dict[str, Any]:
    """One cache camera as a 3DGS/PGSR camera record.

    3DGS builds its projection from FoV alone, so it assumes the principal
    point at the image centre; ``K`` (scaled to the training size) is
    included for code that uses the real intrinsics, e.g. ``normals_from_depth``.

    Args:
        K: (3, 3) intrinsics at ``size``.
        cam_from_world: (3, 4) [R|t], OpenCV axes.
        size: (w, h) that K describes.
        resolution_scale: the trainer's ``-r`` (see :func:`training_size`).
        name: the image name (relative path); ``image_name`` is its stem.
    Returns:
        dict with R (3, 3) = R^T, T (3,) = t, FoVx, FoVy (radians), width, height
        (training size), image_name, and K (3, 3) at the training size.
    """
    K = as_K(K)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    check_shape("cam_from_world", cam_from_world, "3 4")
    w, h = (int(v) for v in size)
    width, height = training_size((w, h), resolution_scale)
    return {
        "R": cam_from_world[:, :3].T.copy(),
        "T": cam_from_world[:, 3].copy(),
        "FoVx": focal2fov(K[0, 0], w),
        "FoVy": focal2fov(K[1, 1], h),
        "width": width,
        "height": height,
        "image_name": PurePosixPath(name).stem,
        "K": scale_intrinsics(K, (w, h), (width, height)),
    }


def pgsr_cameras(
    cache: Any, resolution_scale: float = 1, *, scene_root: Any = None
) -> list[dict[str, Any]]:
    """Every camera of an open cache (``priorbake.open_cache``) as :func:`pgsr_camera` records.

    The trainer's ``-r`` divides the *image* size, so a cache baked at ``--scale``
    is taken at its images' sizes (``cache.image_sizes(scene_root)``), with K
    scaled to them: the maps are then resized to each record's width and height.
    Uses ``cache.names``, ``cache.sizes`` (N, 2), ``cache.K`` (N, 3, 3) and
    ``cache.cam_from_world`` (N, 3, 4).
    """
    sizes = np.asarray(cache.sizes)
    images = np.asarray(cache.image_sizes(scene_root)) if hasattr(cache, "image_sizes") else sizes
    Ks = np.asarray(cache.K)
    poses = np.asarray(cache.cam_from_world)
    records = []
    for i, name in enumerate(cache.names):
        stored = (int(sizes[i][0]), int(sizes[i][1]))
        image = (int(images[i][0]), int(images[i][1]))
        K = Ks[i] if stored == image else scale_intrinsics(Ks[i], stored, image)
        records.append(pgsr_camera(K, poses[i], image, resolution_scale, name=name))
    return records
