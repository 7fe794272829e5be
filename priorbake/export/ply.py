"""``--format ply``: a fused, coloured point cloud of a prior's confident pixels.

Every done view's pixels with depth in scene units (and, when the prior has
confidence, confidence >= ``min_confidence``) are back-projected to world
coordinates, coloured from the view's image and given the prior's normal
(world frame) where it has one. An optional voxel size averages the points
that fall in one voxel. The file is binary little-endian PLY 1.0 with
``x y z nx ny nz`` float32 and ``red green blue`` uchar, which trimesh, Open3D,
MeshLab and nerfstudio's ``_load_3D_points`` read.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from priorbake.checks import check_shape
from priorbake.errors import InputError
from priorbake.export.common import ExportContext, Plan, Views, require_scene_depth
from priorbake.geometry.cameras import backproject

if TYPE_CHECKING:
    from priorbake.cache.reader import PriorView

__all__ = [
    "DEFAULT_MIN_CONFIDENCE",
    "fuse_points",
    "plan_ply",
    "prior_points",
    "view_image",
    "voxel_average",
    "write_ply",
]

DEFAULT_MIN_CONFIDENCE = 0.5
_PLY_FIELDS = (
    ("x", "<f4"),
    ("y", "<f4"),
    ("z", "<f4"),
    ("nx", "<f4"),
    ("ny", "<f4"),
    ("nz", "<f4"),
    ("red", "u1"),
    ("green", "u1"),
    ("blue", "u1"),
)
_PLY_DTYPE = np.dtype(list(_PLY_FIELDS))


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray) -> None:
    """Write a binary little-endian PLY point cloud.

    Args:
        xyz: (P, 3) float points. rgb: (P, 3) uint8. normals: (P, 3) float (0 where unknown).
    """
    xyz = np.asarray(xyz)
    dims = check_shape("xyz", xyz, "P 3")
    check_shape("rgb", np.asarray(rgb), "P 3", dims)
    check_shape("normals", np.asarray(normals), "P 3", dims)
    vertices = np.empty(len(xyz), dtype=_PLY_DTYPE)
    for k, axis in enumerate("xyz"):
        vertices[axis] = xyz[:, k]
        vertices["n" + axis] = np.asarray(normals)[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = np.asarray(rgb)[:, k]
    header = "\n".join(
        [
            "ply",
            "format binary_little_endian 1.0",
            "comment written by priorbake",
            f"element vertex {len(xyz)}",
            *(
                f"property {'float' if _PLY_DTYPE[n].kind == 'f' else 'uchar'} {n}"
                for n, _ in _PLY_FIELDS
            ),
            "end_header",
        ]
    )
    with open(path, "wb") as f:
        f.write((header + "\n").encode("ascii"))
        f.write(vertices.tobytes())


def view_image(ctx: ExportContext, index: int, size: tuple[int, int]) -> np.ndarray | None:
    """The view's image as (H, W, 3) uint8 RGB at ``size``, or None when the file is gone."""
    from priorbake.scene.images import decode_image

    path = ctx.cache.image_path(index, ctx.scene_root)
    if not path.is_file():
        return None
    image = decode_image(path)
    if image.dtype != np.uint8:
        image = (
            (image.astype(np.float64) / np.iinfo(image.dtype).max * 255).round().astype(np.uint8)
        )
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = image[..., :3]
    if (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image)


def prior_points(
    view: PriorView, image: np.ndarray | None, min_confidence: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One view's confident pixels as world points.

    Args:
        view: a :class:`~priorbake.cache.reader.PriorView` with scene-unit depth.
        image: (H, W, 3) uint8 RGB at the map's size, or None (grey points).
        min_confidence: pixels with confidence below it are left out (when the
            prior has confidence).
    Returns:
        xyz (P, 3) float64 world points, rgb (P, 3) uint8, normals (P, 3) float32
        unit world-frame normals (0 where the prior has none).
    """
    depth = view.depth
    keep = np.isfinite(depth) & (depth > 0)
    if view.confidence is not None:
        keep &= np.nan_to_num(view.confidence, nan=0.0) >= min_confidence
    R, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
    cam = backproject(np.where(keep, depth, np.nan).astype(np.float32), view.K)[keep]
    xyz = (cam - t) @ R  # R^T (X_c - t), row-wise
    rgb = image[keep] if image is not None else np.full((len(xyz), 3), 128, np.uint8)
    normals = np.zeros((len(xyz), 3), np.float32)
    if view.normal is not None:
        n = view.normal[keep].astype(np.float64)
        ok = np.isfinite(n).all(axis=1)
        normals[ok] = (n[ok] @ R).astype(np.float32)
    return xyz, rgb, normals


def voxel_average(
    xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray, voxel_size: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average the points, colours and normals that fall in one voxel of ``voxel_size``."""
    if not voxel_size > 0:
        raise InputError(f"--voxel-size: expected a positive size, got {voxel_size}")
    if len(xyz) == 0:
        return xyz, rgb, normals
    keys = np.floor(xyz / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)

    def mean(a):
        out = np.zeros((len(counts), a.shape[1]), np.float64)
        np.add.at(out, inverse, a.astype(np.float64))
        return out / counts[:, None]

    n = mean(normals)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 1e-6, n / np.maximum(norm, 1e-12), 0.0)
    return mean(xyz), np.clip(np.rint(mean(rgb)), 0, 255).astype(np.uint8), n.astype(np.float32)


def fuse_points(
    ctx: ExportContext, min_confidence: float, voxel_size: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All done views' confident points: (xyz, rgb, normals) as :func:`prior_points` gives them."""
    views = Views(ctx.prior)
    parts = []
    missing = 0
    for i in ctx.done:
        view = views(i)
        width, height = view.size
        image = view_image(ctx, i, (width, height))
        missing += image is None
        parts.append(prior_points(view, image, min_confidence))
    if missing:
        ctx.notes.append(f"{missing} views' images were not found: their points are grey")
    xyz = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 3))
    rgb = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 3), np.uint8)
    normals = np.concatenate([p[2] for p in parts]) if parts else np.zeros((0, 3), np.float32)
    if voxel_size is not None:
        xyz, rgb, normals = voxel_average(xyz, rgb, normals, voxel_size)
    return xyz, rgb, normals


def plan_ply(ctx: ExportContext) -> Plan:
    require_scene_depth(ctx, "ply")
    min_confidence = ctx.options.get("min_confidence")
    if min_confidence is None:
        min_confidence = DEFAULT_MIN_CONFIDENCE
    voxel_size = ctx.options.get("voxel_size")
    if voxel_size is not None and not voxel_size > 0:
        raise InputError(f"--voxel-size: expected a positive size, got {voxel_size}")
    name = ctx.prior.name.replace("/", "_")

    def make():
        def write(path: Path) -> None:
            xyz, rgb, normals = fuse_points(ctx, min_confidence, voxel_size)
            if len(xyz) == 0:
                raise InputError(
                    f"prior '{ctx.requested}': no pixel has confidence >= {min_confidence}; lower --min-confidence"
                )
            ctx.options["points"] = len(xyz)
            write_ply(path, xyz, rgb, normals)

        return write

    return [(ctx.out_dir / f"{name}.ply", make)]
