"""Blender / NeRF-synthetic / Shiny Blender scenes: ``transforms_{split}.json``.

Intrinsics come from ``camera_angle_x`` (and ``camera_angle_y`` when given),
with the principal point at the image centre, or from ``fl_x``/``fl_y``/
``cx``/``cy`` (instant-ngp / nerfstudio style, already in continuous pixel
coordinates where the image centre is (w/2, h/2)); per-frame values override
the file's. ``transform_matrix`` is camera-to-world in OpenGL axes (x right,
y up, z backward): flipping its y and z columns gives OpenCV axes, and the
inverse is ``cam_from_world``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from priorbake.checks import check_shape
from priorbake.errors import InputError
from priorbake.scene.images import read_image_size
from priorbake.scene.loading import IMAGE_EXTENSIONS, build_scene, image_view
from priorbake.scene.types import Scene

__all__ = ["blender_cam_from_world", "blender_intrinsics", "load_blender", "transforms_path"]

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def transforms_path(root: str | Path, split: str) -> Path:
    return Path(root) / f"transforms_{split}.json"


def blender_cam_from_world(transform_matrix: np.ndarray) -> np.ndarray:
    """OpenCV ``cam_from_world`` from a Blender/NeRF camera-to-world matrix.

    Args:
        transform_matrix: (4, 4) or (3, 4) camera-to-world, OpenGL camera axes.
    Returns:
        (3, 4) float64 ``[R|t]``.
    """
    m = np.asarray(transform_matrix, dtype=np.float64)
    check_shape("transform_matrix", m, "4 4 | 3 4")
    world_from_cam = np.eye(4)
    world_from_cam[:3, :] = m[:3, :]
    world_from_cam = world_from_cam @ _GL_TO_CV
    R_wc = world_from_cam[:3, :3]
    # Rotation part orthonormal in every file seen; the closed-form inverse keeps it so.
    R = R_wc.T
    t = -R @ world_from_cam[:3, 3]
    return np.concatenate([R, t[:, None]], axis=1)


def blender_intrinsics(meta: dict, frame: dict, size: tuple[int, int], source: Path) -> np.ndarray:
    """K (3, 3) in COLMAP pixels for one frame of a transforms file.

    Args:
        meta: the whole transforms file.
        frame: the frame's entry (its keys override ``meta``'s).
        size: (w, h) of the frame's image.
        source: the transforms file, for error messages.
    """
    w, h = size

    def get(key):
        value = frame.get(key, meta.get(key))
        if value is None:
            return None
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise InputError(
                f"{source}: '{key}' must be a number, got {value!r}; fix the file"
            ) from None
        if not math.isfinite(value):
            raise InputError(f"{source}: '{key}' is not finite; fix the file")
        return value

    fl_x, fl_y = get("fl_x"), get("fl_y")
    angle_x, angle_y = get("camera_angle_x"), get("camera_angle_y")
    if fl_x is None and angle_x is not None:
        if not 0 < angle_x < math.pi:
            raise InputError(
                f"{source}: camera_angle_x={angle_x} is not an angle in (0, pi) radians; fix the "
                "file"
            )
        fl_x = 0.5 * w / math.tan(0.5 * angle_x)
    if fl_y is None and angle_y is not None:
        if not 0 < angle_y < math.pi:
            raise InputError(
                f"{source}: camera_angle_y={angle_y} is not an angle in (0, pi) radians; fix the "
                "file"
            )
        fl_y = 0.5 * h / math.tan(0.5 * angle_y)
    if fl_x is None and fl_y is None:
        raise InputError(
            f"{source}: no intrinsics (need camera_angle_x or fl_x/fl_y); add them to the file"
        )
    fl_x = fl_y if fl_x is None else fl_x
    fl_y = fl_x if fl_y is None else fl_y
    cx, cy = get("cx"), get("cy")
    cx = w / 2.0 if cx is None else cx
    cy = h / 2.0 if cy is None else cy
    return np.array([[fl_x, 0.0, cx], [0.0, fl_y, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _frame_image(root: Path, file_path: str, source: Path) -> Path:
    rel = Path(file_path)
    candidate = (root / rel) if not rel.is_absolute() else rel
    if candidate.is_file():
        return candidate
    # NeRF-synthetic and Shiny Blender name frames without their extension.
    for ext in IMAGE_EXTENSIONS:
        with_ext = candidate.parent / (candidate.name + ext)
        if with_ext.is_file():
            return with_ext
    raise InputError(
        f"{candidate}: image named by {source} is missing (also tried .png/.jpg); "
        "copy the image there or fix its file_path"
    )


def load_blender(
    root: str | Path, *, scene_id: str, split: str = "train", layout: str = "blender"
) -> Scene:
    """Load a Blender-format scene's split.

    Views are named by their path relative to the scene folder, extension
    included (``train/r_0.png``), and sorted by name (digit runs numerically).
    An image with an alpha channel is composited on white at load time and its
    alpha is the view's mask.

    Args:
        root: folder with ``transforms_{split}.json``.
        scene_id: ``dataset/name``.
        split: ``train``, ``test``, ``val``.
    Returns:
        Scene without sparse points.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: scene folder not found; check --scene and --data-root")
    source = transforms_path(root, split)
    if not source.is_file():
        found = sorted(p.name for p in root.glob("transforms_*.json"))
        hint = f"splits here: {', '.join(found)}" if found else "no transforms_*.json here"
        raise InputError(
            f"{source}: transforms file for split '{split}' not found ({hint}); pass --split or "
            "fix --scene"
        )
    try:
        meta = json.loads(source.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{source}: not valid JSON ({exc}); fix or regenerate the file") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{source}: no 'frames' list in the file; fix or regenerate it")

    views = []
    for index, frame in enumerate(frames):
        if (
            not isinstance(frame, dict)
            or "file_path" not in frame
            or "transform_matrix" not in frame
        ):
            raise InputError(
                f"{source}: frame {index} needs 'file_path' and 'transform_matrix'; fix the file"
            )
        try:
            c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(
                f"{source}: frame {index} has a transform_matrix that is not a 4x4 matrix; fix "
                "the file"
            ) from None
        if c2w.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(c2w)):
            raise InputError(
                f"{source}: frame {index} has a transform_matrix that is not a finite 4x4 matrix; "
                "fix the file"
            )
        image_path = _frame_image(root, str(frame["file_path"]), source)
        if "w" in meta and "h" in meta and "w" not in frame:
            size = (int(meta["w"]), int(meta["h"]))
        elif "w" in frame and "h" in frame:
            size = (int(frame["w"]), int(frame["h"]))
        else:
            size = read_image_size(image_path)
        try:
            name = image_path.resolve().relative_to(root.resolve()).as_posix()
        except ValueError:  # an absolute file_path outside the scene
            name = image_path.name
        views.append(
            image_view(
                name,
                image_path,
                size,
                blender_intrinsics(meta, frame, size, source),
                blender_cam_from_world(c2w),
            )
        )
    return build_scene(
        views,
        scene_id=scene_id,
        layout=layout,
        root=root,
        image_dir=root,
        source=source,
        entries="frames",
        split=split,
        extras={"transforms": str(source)},
    )
