"""DTU scenes with IDR-style cameras: ``cameras.npz``, ``image[s]/`` and ``mask[s]/``.

``cameras.npz`` holds ``world_mat_i`` (the DTU projection P = K [R|t], 3x4 or
4x4) and optionally ``scale_mat_i``, the similarity that maps the unit sphere
onto the object. As in IDR and NeuS the scene is used in the normalised
frame, P @ scale_mat, which is also the frame of the COLMAP models that 2DGS
and PGSR ship; ``scene.extras["scale_mat"]`` keeps the map back to DTU's
millimetres.

IDR's K (from ``cv2.decomposeProjectionMatrix``) has pixel centres at integer
coordinates; priorbake's K has them at +0.5, so ``cx_colmap = cx + 0.5``
(and likewise cy).
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import cv2
import numpy as np

from priorbake.checks import check_shape
from priorbake.errors import InputError
from priorbake.geometry.cameras import pixel_offset
from priorbake.scene.images import read_image_size
from priorbake.scene.loading import (
    IMAGE_EXTENSIONS,
    build_scene,
    find_mask_dir,
    image_view,
    natural_key,
)
from priorbake.scene.types import Scene

__all__ = ["CAMERAS_FILE", "decompose_projection", "find_idr_cameras", "load_dtu_idr"]

CAMERAS_FILE = "cameras.npz"
_CAMERA_FILES = ("cameras.npz", "cameras_sphere.npz", "cameras_large.npz")
_IMAGE_DIRS = ("images", "image")


def find_idr_cameras(root: str | Path) -> Path | None:
    for name in _CAMERA_FILES:
        if (Path(root) / name).is_file():
            return Path(root) / name
    return None


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a projection matrix into K (COLMAP pixels) and cam_from_world.

    The overall sign and scale of P are free; they are fixed so that K[2, 2]
    = 1 with a positive diagonal and R is a rotation (det +1).

    Args:
        P: (3, 4) or (4, 4) float projection with integer pixel centres (OpenCV/IDR).
    Returns:
        K (3, 3) float64 with pixel centres at +0.5, cam_from_world (3, 4) float64.
    """
    P = np.asarray(P, dtype=np.float64)
    check_shape("P", P, "3 4 | 4 4")
    P = P[:3, :4]
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R, centre_h = cv2.decomposeProjectionMatrix(P)[:3]
    # RQ leaves signs free: move them from K's diagonal into R (D @ D = I).
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    K = K / K[2, 2]
    centre = (centre_h[:3] / centre_h[3]).reshape(3)
    t = -R @ centre
    return pixel_offset(0.5) @ K, np.concatenate([R, t[:, None]], axis=1)


def _image_dir(root: Path) -> Path:
    for name in _IMAGE_DIRS:
        if (root / name).is_dir():
            return root / name
    raise InputError(
        f"{root}: no image folder (looked for images/ and image/); put the scene's images there"
    )


def load_dtu_idr(root: str | Path, *, scene_id: str, layout: str = "dtu-idr") -> Scene:
    """Load a DTU scene from its IDR ``cameras.npz``.

    View i is the i-th image in name order (digit runs numerically), matching
    ``world_mat_i``. Masks come from ``mask/`` (``000.png`` or the image's
    own name), or from the image's alpha channel.

    Args:
        root: the scan folder.
        scene_id: ``dataset/name``.
    Returns:
        Scene without sparse points; ``extras["scale_mat"]`` (V, 4, 4) when given.
    """
    root = Path(root)
    source = find_idr_cameras(root)
    if source is None:
        raise InputError(
            f"{root / CAMERAS_FILE}: camera file not found; put the IDR cameras.npz there"
        )
    try:
        with np.load(source, allow_pickle=False) as npz:
            arrays = {key: np.asarray(npz[key]) for key in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(
            f"{source}: not a readable .npz file ({exc}); re-download or regenerate it"
        ) from None
    indices = sorted(
        int(m.group(1)) for key in arrays if (m := re.fullmatch(r"world_mat_(\d+)", key))
    )
    if not indices:
        raise InputError(
            f"{source}: no world_mat_<i> arrays in the file; use an IDR-style cameras.npz"
        )
    image_dir = _image_dir(root)
    images = sorted(
        (p for p in image_dir.iterdir() if p.is_file() and p.suffix in IMAGE_EXTENSIONS),
        key=lambda p: natural_key(p.name),
    )
    if len(images) != len(indices):
        raise InputError(
            f"{source}: {len(indices)} cameras but {len(images)} images in {image_dir}; "
            "the scan's images and cameras.npz must match"
        )
    mask_dir = find_mask_dir(root)
    views, scale_mats = [], []
    for index, image_path in zip(indices, images, strict=True):
        world_mat = arrays[f"world_mat_{index}"]
        if world_mat.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(world_mat)):
            raise InputError(
                f"{source}: world_mat_{index} is not a finite 3x4 or 4x4 matrix; fix the file"
            )
        scale_mat = arrays.get(f"scale_mat_{index}", np.eye(4))
        if scale_mat.shape != (4, 4) or not np.all(np.isfinite(scale_mat)):
            raise InputError(
                f"{source}: scale_mat_{index} is not a finite 4x4 matrix; fix the file"
            )
        P = np.eye(4)
        P[: world_mat.shape[0], :] = world_mat
        K, cam_from_world = decompose_projection(P @ scale_mat)
        scale_mats.append(scale_mat.astype(np.float64))
        views.append(
            image_view(
                image_path.name,
                image_path,
                read_image_size(image_path),
                K,
                cam_from_world,
                mask_dir=mask_dir,
            )
        )
    return build_scene(
        views,
        scene_id=scene_id,
        layout=layout,
        root=root,
        image_dir=image_dir,
        source=source,
        extras={"cameras": str(source), "scale_mat": np.stack(scale_mats)},
    )
