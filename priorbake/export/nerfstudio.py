"""nerfstudio (splatfacto, depth-nerfacto) and dn-splatter, with their default settings.

Written into ``out_dir`` (default: the scene folder):

``transforms.json``
    For Blender scenes a copy of ``transforms_<split>.json`` (its frames'
    ``file_path`` relative to ``out_dir`` with the extension spelled out, and
    fl_x/fl_y/cx/cy/w/h from the cache); for other scenes one built from the
    cache's cameras (``transform_matrix`` = camera-to-world in OpenGL axes,
    ``applied_transform`` identity, so nerfstudio does not assume COLMAP's axes).
    ``ply_file_path`` names ``sparse_pc.ply``.
``depths/<stem>.npy``
    float32 z-depth in *millimetres of scene units* (scene depth x 1000):
    nerfstudio's ``depth_unit_scale_factor`` defaults to 1e-3 and
    ``get_depth_image_from_path`` multiplies ``.npy`` depth by it (times the
    dataparser's pose scale). 0 where there is no depth or its confidence is
    below ``min_confidence``; nerfstudio's and dn-splatter's depth losses skip
    depth 0, so that is the confidence they read.
``confidences/<stem>.npy``
    float32 confidence in [0, 1] (0 where there is no depth), for trainers
    that weight by it; nerfstudio and dn-splatter do not read it.
``normals_from_pretrain/<stem>.png``
    dn-splatter's ``normal-nerfstudio`` dataparser reads this folder (glob
    ``*.png``, natural sort) with ``normal_format="opengl"``, the encoding its
    own omnidata pass writes: RGB = round(255 (n + 1) / 2), n in the OpenGL
    camera frame. Its normal loss has no mask, so every pixel holds a unit
    normal: where the prior has none, the nearest pixel's that has one.
    ``normal_masks/<stem>.png`` says which (255 = the prior's, 0 = filled).
``sparse_pc.ply``
    The scene's sparse points (COLMAP model) or, without them, the prior's
    confident points (see :mod:`priorbake.export.ply`); splatfacto's and
    dn-splatter's default ``load_3D_points`` start from it.

dn-splatter pairs the *naturally* sorted normal files with the
*lexicographically* sorted images by position, so file stems must sort the
same both ways: where the image names do not (``r_2`` vs ``r_10``), the export
links the images as ``images_ordered/<stem with zero-padded numbers>`` and
names every file after those stems.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from priorbake.errors import InputError
from priorbake.export.common import (
    ExportContext,
    Plan,
    Views,
    encode_normals_png,
    fill_nearest,
    opengl_from_cam_from_world,
    relpath,
    require_scene_depth,
    save_json,
    save_npy,
    write_bytes,
)
from priorbake.export.ply import fuse_points, write_ply
from priorbake.geometry.resample import scale_intrinsics
from priorbake.scene.images import read_image_size

__all__ = [
    "DEPTH_UNIT_SCALE",
    "NORMALS_DIR",
    "PLY_NAME",
    "ordered_stems",
    "plan_nerfstudio",
]

DEPTH_UNIT_SCALE = 1e-3  # nerfstudio's default depth_unit_scale_factor
NORMALS_DIR = "normals_from_pretrain"
PLY_NAME = "sparse_pc.ply"
ORDERED_DIR = "images_ordered"
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".JPG", ".PNG", ".JPEG")
_DIGITS = re.compile(r"(\d+)")


def _natural_key(text: str) -> tuple:
    # natsort's default: digit runs compare as numbers, the rest as text.
    return tuple(int(p) if p.isdigit() else p for p in _DIGITS.split(text))


def ordered_stems(image_paths: list[Path]) -> list[str] | None:
    """File stems for the frames when their own stems sort alike lexicographically and naturally.

    Args:
        image_paths: each frame's image as nerfstudio resolves it.
    Returns:
        The image stems when unique and the frames' order by path (nerfstudio's
        ``np.argsort``) equals their stems' natural order; otherwise None.
    """
    stems = [p.stem for p in image_paths]
    if len(set(stems)) != len(stems):
        return None
    by_path = [stems[k] for k in sorted(range(len(stems)), key=lambda k: image_paths[k].parts)]
    return stems if by_path == sorted(stems, key=_natural_key) else None


def _padded(stems: list[str]) -> list[str]:
    """Stems with every digit run zero-padded to the longest one, so both orders agree."""
    width = max((len(d) for s in stems for d in _DIGITS.findall(s)), default=0)
    padded = [_DIGITS.sub(lambda m: m.group(1).zfill(width), s) for s in stems]
    if len(set(padded)) == len(padded) and sorted(padded) == sorted(padded, key=_natural_key):
        return padded
    order = sorted(range(len(stems)), key=lambda k: _natural_key(stems[k]))
    rank = {k: r for r, k in enumerate(order)}
    return [f"frame_{rank[k]:05d}" for k in range(len(stems))]


def _intrinsics_fields(K: np.ndarray, size) -> dict:
    return {
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "w": int(size[0]),
        "h": int(size[1]),
    }


def _image_path(ctx: ExportContext, name: str) -> Path:
    return ctx.cache.image_path(name, ctx.scene_root)


def _blender_frames(ctx: ExportContext, done: list[int]):
    source = ctx.scene_root / f"transforms_{ctx.split}.json"
    if not source.is_file():
        raise InputError(
            f"{source}: not found; pass --scene-root (the Blender scene folder) or --split"
        )
    try:
        meta = json.loads(source.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{source}: not valid JSON ({exc}); fix or regenerate the file") from None
    by_name = {ctx.names[i]: i for i in done}
    frames = []
    for frame in meta.get("frames", []):
        candidate = ctx.scene_root / str(frame.get("file_path", ""))
        options = [candidate] + [
            candidate.parent / (candidate.name + ext) for ext in _IMAGE_EXTENSIONS
        ]
        image = next((p for p in options if p.is_file()), None)
        if image is None:
            continue
        i = by_name.get(relpath(image, ctx.scene_root))
        if i is not None:
            frames.append((dict(frame), image, i))
    if not frames:
        raise InputError(
            f"{source}: none of its frames are views of the cache; pass the right --scene-root or --split"
        )
    meta = {k: v for k, v in meta.items() if k != "frames"}
    return meta, frames


def _colmap_points(ctx: ExportContext):
    """The scene's sparse points and colours, or None when it has no COLMAP model."""
    from priorbake.scene.colmap import find_sparse_model, read_model

    folder = find_sparse_model(ctx.scene_root)
    if folder is None:
        return None
    rec = read_model(folder)
    if rec.num_points3D() == 0:
        return None
    points = [rec.points3D[int(pid)] for pid in sorted(rec.point3D_ids())]
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)
    return xyz, rgb, np.zeros_like(xyz, dtype=np.float32)


def plan_nerfstudio(ctx: ExportContext) -> Plan:
    require_scene_depth(ctx, "nerfstudio")
    prior = ctx.prior
    min_confidence = float(ctx.options.get("min_confidence") or 0.0)
    out_dir = ctx.out_dir
    if ctx.blender:
        meta, frames = _blender_frames(ctx, ctx.done)
    else:
        meta = {"camera_model": "PINHOLE"}
        frames = []
        for i in ctx.done:
            c2w = opengl_from_cam_from_world(ctx.cache.cam_from_world[i])
            frames.append(({"transform_matrix": c2w.tolist()}, _image_path(ctx, ctx.names[i]), i))
    meta.setdefault("applied_transform", np.eye(4)[:3].tolist())
    images = [image for _, image, _ in frames]
    missing = [p for p in images if not p.is_file()]
    if missing:
        raise InputError(f"{missing[0]}: image not found; pass --scene-root (the scene folder)")
    stems = ordered_stems(images)
    links: list[tuple[Path, Path]] = []
    if stems is None:
        stems = _padded([p.stem for p in images])
        links = [
            (out_dir / ORDERED_DIR / f"{stem}{image.suffix}", image)
            for stem, image in zip(stems, images, strict=True)
        ]
        ctx.notes.append(
            f"image names sort differently as text and as numbers (dn-splatter pairs normals by position): "
            f"linked them as {ORDERED_DIR}/ with zero-padded names"
        )
    # The images may be larger than the stored maps (a bake at --scale): cameras and
    # maps go out at the image's size, which dn-splatter's normal loss needs.
    image_sizes = [read_image_size(p) for p in images]
    intrinsics = [
        _intrinsics_fields(
            scale_intrinsics(ctx.cache.K[i], tuple(ctx.cache.sizes[i]), size)
            if tuple(int(s) for s in ctx.cache.sizes[i]) != tuple(size)
            else ctx.cache.K[i],
            size,
        )
        for (_, _, i), size in zip(frames, image_sizes, strict=True)
    ]
    shared = {json.dumps(f) for f in intrinsics}
    if len(shared) == 1:
        meta.update(intrinsics[0])
    views = _ViewsAt(prior, {i: size for (_, _, i), size in zip(frames, image_sizes, strict=True)})
    plan: Plan = []
    has_normal = "normal" in prior.arrays
    if has_normal:
        _refuse_stray_normals(out_dir, stems)
    meta["ply_file_path"] = PLY_NAME
    meta["frames"] = []
    for k, (frame, image, i) in enumerate(frames):
        stem = stems[k]
        if links:
            image = links[k][0]
        frame["file_path"] = relpath(image, out_dir) if not links else f"{ORDERED_DIR}/{image.name}"
        if len(shared) != 1:
            frame.update(intrinsics[k])
        frame["depth_file_path"] = f"depths/{stem}.npy"
        plan.append(
            (
                out_dir / "depths" / f"{stem}.npy",
                partial(_on_view, _depth_writer, views, i, min_confidence),
            )
        )
        if "confidence" in prior.arrays:
            plan.append(
                (
                    out_dir / "confidences" / f"{stem}.npy",
                    partial(_on_view, _confidence_writer, views, i),
                )
            )
        else:  # another prior's confidence must not stay beside this one's depth
            ctx.stale.append(out_dir / "confidences" / f"{stem}.npy")
        if has_normal:
            plan.append(
                (
                    out_dir / NORMALS_DIR / f"{stem}.png",
                    partial(_on_view, _normal_writer, views, i, 0),
                )
            )
            plan.append(
                (
                    out_dir / "normal_masks" / f"{stem}.png",
                    partial(_on_view, _normal_writer, views, i, 1),
                )
            )
        meta["frames"].append(frame)
    for link, target in links:
        plan.append((link, partial(_link_writer, target, link)))
    plan.append((out_dir / PLY_NAME, lambda: _ply_writer(ctx)))
    plan.append((out_dir / "transforms.json", lambda: save_json(meta)))
    return plan


class _ViewsAt(Views):
    """Views at their image's size (the maps resampled when the bake was scaled)."""

    def __init__(self, prior, sizes: dict[int, tuple[int, int]]):
        super().__init__(prior)
        self.sizes = sizes

    def __call__(self, index: int):
        view = super().__call__(index)
        size = tuple(int(s) for s in self.sizes[index])
        if tuple(view.size) != size:
            self.view = view = view.resized(*size)
        return view


def _refuse_stray_normals(out_dir: Path, stems: list[str]) -> None:
    folder = out_dir / NORMALS_DIR
    if not folder.is_dir():
        return
    ours = {f"{s}.png" for s in stems}
    stray = sorted(p.name for p in folder.glob("*.png") if p.name not in ours)
    if stray:
        raise InputError(
            f"{folder}: holds {len(stray)} other PNGs (e.g. {stray[0]}) that dn-splatter would pair with the "
            f"images by position; remove them or export to another --out"
        )


def _scene_depth(view, min_confidence: float) -> np.ndarray:
    depth = np.array(view.depth, dtype=np.float32, copy=True)
    keep = np.isfinite(depth) & (depth > 0)
    if view.confidence is not None and min_confidence > 0:
        keep &= np.nan_to_num(view.confidence, nan=0.0) >= min_confidence
    return np.where(keep, depth / DEPTH_UNIT_SCALE, 0.0).astype(np.float32)


def _on_view(
    writer: Callable[..., Callable[[Path], None]], views: Views, index: int, *args: Any
) -> Callable[[Path], None]:
    """``writer(views(index), *args)``: the view is read when its file is written."""
    return writer(views(index), *args)


def _depth_writer(view, min_confidence: float):
    return save_npy(_scene_depth(view, min_confidence))


def _confidence_writer(view):
    valid = np.isfinite(view.depth) & (view.depth > 0)
    return save_npy(np.where(valid, np.nan_to_num(view.confidence, nan=0.0), 0.0))


def _normal_writer(view, which: int):
    def write(path: Path) -> None:
        normal = view.normal
        valid = np.isfinite(normal).all(axis=-1)
        if which == 1:
            image = np.where(valid, 255, 0).astype(np.uint8)
        elif valid.any():
            filled = fill_nearest(np.where(valid[..., None], normal, 0.0), valid)
            filled /= np.linalg.norm(filled, axis=-1, keepdims=True)
            image = encode_normals_png(filled)
        else:  # no normal anywhere in the view: the camera-facing one (the mask says so)
            facing = np.zeros(normal.shape, np.float32)
            facing[..., 2] = -1.0
            image = encode_normals_png(facing)
        ok, png = cv2.imencode(".png", image)
        if not ok:
            raise InputError(f"{path}: OpenCV could not encode the PNG")
        write_bytes(path, png.data)

    return write


def _link_writer(target: Path, final: Path):
    """A link at ``final`` to ``target``, relative to where it will be (it is written
    elsewhere first)."""

    def write(path: Path) -> None:
        if path.is_symlink() or path.exists():
            path.unlink()
        try:
            os.symlink(os.path.relpath(target.resolve(), final.parent.resolve()), path)
        except OSError:  # file systems without links get a copy
            shutil.copy2(target, path)

    return write


def _ply_writer(ctx: ExportContext):
    def write(path: Path) -> None:
        points = _colmap_points(ctx)
        if points is not None and ctx.options.get("voxel_size") is not None:
            ctx.notes.append(
                f"--voxel-size: not used; {PLY_NAME} holds the scene's own sparse points"
            )
        if points is None:
            from priorbake.export.ply import DEFAULT_MIN_CONFIDENCE

            points = fuse_points(ctx, DEFAULT_MIN_CONFIDENCE, ctx.options.get("voxel_size"))
            ctx.notes.append(
                f"{PLY_NAME}: the scene has no sparse points, so it holds the prior's {len(points[0])} "
                f"confident points (confidence >= {DEFAULT_MIN_CONFIDENCE})"
            )
        write_ply(path, *points)

    return write
