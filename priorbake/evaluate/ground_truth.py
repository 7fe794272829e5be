"""Ground truth beside a scene's images: where it is looked for and how it is read.

Two layouts: the synthetic demo's ``depth_gt/<stem>.npy`` and
``normal_gt/<stem>.npy`` beside ``images/``; Shiny Blender's
``<split>/r_N_normal.png`` (world-space normals) beside the image. Everything is
returned in priorbake's conventions: z-depth and OpenCV camera-frame normals,
float32, NaN where there is none.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from priorbake.errors import InputError
from priorbake.geometry.normals import orient_normals

__all__ = [
    "ground_truth_paths",
    "read_ground_truth",
]


def ground_truth_paths(scene_root: Path, view_name: str) -> dict[str, list[Path]]:
    """Where ground truth for a view is looked for, per kind, in order.

    Demo / synthetic layout: ``depth_gt/<stem>.npy`` and ``normal_gt/<stem>.npy``
    beside ``images/``. Shiny Blender: ``<split>/<stem>_normal.png`` beside the image.
    """
    root = Path(scene_root)
    rel = Path(view_name)
    stem = rel.with_suffix("")
    return {
        "depth": [root / "depth_gt" / f"{stem.as_posix()}.npy"],
        "normal": [
            root / "normal_gt" / f"{stem.as_posix()}.npy",
            root / f"{stem.as_posix()}_normal.png",
        ],
    }


def _read_npy(path: Path, rank: int) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read ground truth ({exc}); regenerate it") from None
    if (
        a.ndim != rank
        or (rank == 3 and a.shape[-1] != 3)
        or not np.issubdtype(a.dtype, np.floating)
    ):
        want = "(H, W)" if rank == 2 else "(H, W, 3)"
        raise InputError(
            f"{path}: expected a float {want} array, got {a.dtype} {a.shape}; regenerate it"
        )
    return a.astype(np.float32)


def _read_normal_png(path: Path, cam_from_world: np.ndarray | None) -> np.ndarray:
    """Shiny Blender normals: RGB = (n + 1) / 2 in world axes; converted to the OpenCV camera frame."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3 or img.shape[2] < 3:
        raise InputError(f"{path}: cannot read a colour normal image; check the file")
    if cam_from_world is None:
        raise InputError(
            f"{path}: world-space normals need the view's camera to be converted; pass "
            "cam_from_world"
        )
    scale = float(np.iinfo(img.dtype.name).max) if np.issubdtype(img.dtype, np.integer) else 1.0
    rgb = img[..., 2::-1].astype(np.float64) / scale
    n_world = rgb * 2.0 - 1.0
    length = np.linalg.norm(n_world, axis=-1)
    valid = np.abs(length - 1.0) < 0.25
    if img.shape[2] == 4:
        valid &= img[..., 3] > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        n_world = n_world / length[..., None]
    R = np.asarray(cam_from_world, dtype=np.float64)[:, :3]
    n_cam = n_world @ R.T
    n_cam[~valid] = np.nan
    return n_cam.astype(np.float32)


def read_ground_truth(
    scene_root: Path,
    view_name: str,
    cam_from_world: np.ndarray | None = None,
    K: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Ground-truth depth and normals of one view, or None for what the scene lacks.

    Args:
        scene_root: the scene folder.
        view_name: the image name relative to the scene's image folder.
        cam_from_world: (3, 4) the view's camera; needed for world-space normals (Shiny Blender).
        K: (3, 3) intrinsics; when given, normals are flipped to face the camera.
    Returns:
        depth (H, W) float32 z-depth (NaN where none) or None; normal (H, W, 3)
        float32 OpenCV camera frame (NaN where none) or None.
    """
    paths = ground_truth_paths(scene_root, view_name)
    depth = next((_read_npy(p, 2) for p in paths["depth"] if p.is_file()), None)
    normal = None
    for p in paths["normal"]:
        if p.is_file():
            normal = _read_npy(p, 3) if p.suffix == ".npy" else _read_normal_png(p, cam_from_world)
            break
    if normal is not None and K is not None:
        normal = orient_normals(normal, K)
    if depth is not None and normal is not None and depth.shape != normal.shape[:2]:
        raise InputError(
            f"{paths['depth'][0]}: ground-truth depth is {depth.shape[1]}x{depth.shape[0]} but "
            "the normals are "
            f"{normal.shape[1]}x{normal.shape[0]}; regenerate the ground truth"
        )
    return depth, normal
