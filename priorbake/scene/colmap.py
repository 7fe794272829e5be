"""COLMAP scenes: a sparse model (``sparse/0`` or ``sparse``, binary or text) and ``images/``.

Models are read with ``pycolmap.Reconstruction``. pycolmap's binary reader
trusts the counts in the file: random bytes make it loop for ever or crash, so
binary models are walked here first (counts and record sizes only, no
values) and a file that does not add up is refused with a message naming it.
"""

from __future__ import annotations

import os
import shutil
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, overload

import numpy as np

from priorbake.errors import InputError
from priorbake.scene.loading import build_scene, find_mask_dir, image_view
from priorbake.scene.types import Scene

if TYPE_CHECKING:
    import pycolmap

__all__ = [
    "PINHOLE_MODELS",
    "UNDISTORTED_DIR",
    "find_sparse_model",
    "intrinsics_matrix",
    "load_colmap",
    "read_model",
    "undistort_scene",
]

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
# Perspective models that are exact pinholes when their distortion parameters are all zero.
_ZERO_DISTORTION_OK = {"SIMPLE_RADIAL": 3, "RADIAL": 3, "OPENCV": 4, "FULL_OPENCV": 4}
UNDISTORTED_DIR = "priorbake_undistorted"
MODEL_FILES = ("cameras", "images", "points3D")


def find_sparse_model(root: str | Path) -> Path | None:
    """The folder of a scene's sparse model: ``sparse/0`` first, then ``sparse``.

    A folder counts when it holds ``cameras``, ``images`` and ``points3D`` as
    ``.bin`` or ``.txt``.

    Returns:
        the model folder, or None when there is none.
    """
    root = Path(root)
    for candidate in (root / "sparse" / "0", root / "sparse"):
        if _model_format(candidate) is not None:
            return candidate
    return None


def _model_format(folder: Path) -> str | None:
    for ext in (".bin", ".txt"):
        if all((folder / f"{name}{ext}").is_file() for name in MODEL_FILES):
            return ext
    return None


# ---------------------------------------------------------------------------
# Binary model walk: counts and record sizes, so that pycolmap never reads past the end.


class _Truncated(Exception):
    pass


class _Cursor:
    def __init__(self, data: bytes):
        self.data = data
        self.pos = 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise _Truncated
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, nbytes: int) -> None:
        if nbytes < 0 or self.pos + nbytes > len(self.data):
            raise _Truncated
        self.pos += nbytes

    def count(self, fmt: str, min_record: int) -> int:
        (n,) = self.take(fmt)
        if n * min_record > len(self.data) - self.pos:
            raise _Truncated
        return n


def _camera_param_counts() -> dict[int, int]:
    import pycolmap

    counts = {}
    for name, model_id in pycolmap.CameraModelId.__members__.items():
        if name != "INVALID":
            counts[int(model_id)] = len(
                pycolmap.Camera.create_from_model_id(0, model_id, 1.0, 1, 1).params
            )
    return counts


def _walk_cameras(c: _Cursor) -> None:
    params = _camera_param_counts()
    for _ in range(c.count("<Q", 24)):
        _, model_id, _, _ = c.take("<IiQQ")
        if model_id not in params:
            raise _Truncated
        c.skip(8 * params[model_id])


_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<u8")])
_INVALID_POINT3D = np.uint64(2**64 - 1)


def _walk_images(c: _Cursor) -> dict:
    """image_id -> (N,) structured points2D (x, y, point3D_id), read straight from the file."""
    points2d = {}
    for _ in range(c.count("<Q", 69)):
        (image_id,) = c.take("<I")
        c.skip(56 + 4)
        end = c.data.find(b"\0", c.pos)
        if end < 0:
            raise _Truncated
        c.pos = end + 1
        n_points = c.count("<Q", 24)
        start = c.pos
        c.skip(24 * n_points)
        points2d[image_id] = np.frombuffer(c.data, dtype=_POINT2D, count=n_points, offset=start)
    return points2d


def _walk_points3d(c: _Cursor) -> tuple[np.ndarray, np.ndarray]:
    """(ids (P,) uint64, xyz (P, 3) float64) read straight from the file."""
    data, unpack = c.data, struct.unpack_from
    n = c.count("<Q", 51)
    pos, size = c.pos, len(data)
    offsets = np.empty(n, dtype=np.int64)
    for k in range(n):
        if pos + 51 > size:
            raise _Truncated
        offsets[k] = pos
        (track,) = unpack("<Q", data, pos + 43)
        pos += 51 + 8 * track
    if pos > size:
        raise _Truncated
    c.pos = pos
    raw = np.frombuffer(data, dtype=np.uint8)
    record = raw[offsets[:, None] + np.arange(32)].copy()  # id (u8) then x, y, z (f8)
    ids = record[:, :8].view("<u8").reshape(n)
    xyz = record[:, 8:].view("<f8").reshape(n, 3).astype(np.float64)
    return ids, xyz


def _walk_rigs(c: _Cursor) -> None:
    for _ in range(c.count("<Q", 8)):
        _, n_sensors = c.take("<II")
        if n_sensors > 0:
            c.skip(8)
        for _ in range(max(n_sensors - 1, 0)):
            (has_pose,) = c.take("<8xB")
            c.skip(56 if has_pose else 0)


def _walk_frames(c: _Cursor) -> None:
    for _ in range(c.count("<Q", 68)):
        c.skip(8 + 56)
        n_data = c.count("<I", 16)
        c.skip(16 * n_data)


_WALKERS = {
    "rigs": _walk_rigs,
    "cameras": _walk_cameras,
    "frames": _walk_frames,
    "images": _walk_images,
    "points3D": _walk_points3d,
}


def _check_binary_model(folder: Path) -> dict:
    """Walk every binary model file; returns what the walkers read ("images", "points3D")."""
    found = {}
    for name, walk in _WALKERS.items():
        path = folder / f"{name}.bin"
        if not path.is_file():
            continue  # rigs and frames are absent in models written before COLMAP 3.12
        cursor = _Cursor(path.read_bytes())
        try:
            found[name] = walk(cursor)
        except (_Truncated, struct.error):
            raise InputError(
                f"{path}: not a readable COLMAP model file (truncated or corrupt); "
                "re-export the model (colmap model_converter) or rerun the reconstruction"
            ) from None
        if cursor.pos != len(cursor.data):
            raise InputError(
                f"{path}: not a readable COLMAP model file ({len(cursor.data) - cursor.pos} bytes "
                "after the last record); re-export the model (colmap model_converter)"
            )
    return found


@overload
def read_model(
    folder: str | Path, *, with_arrays: Literal[False] = False
) -> pycolmap.Reconstruction: ...


@overload
def read_model(
    folder: str | Path, *, with_arrays: Literal[True]
) -> tuple[pycolmap.Reconstruction, dict[str, Any] | None]: ...


def read_model(
    folder: str | Path, *, with_arrays: bool = False
) -> pycolmap.Reconstruction | tuple[pycolmap.Reconstruction, dict[str, Any] | None]:
    """Read a sparse model with pycolmap, turning its failures into one-line InputErrors.

    Args:
        folder: the model folder (``.bin`` or ``.txt`` files).
        with_arrays: also return the bulk arrays of a binary model (see below).
    Returns:
        pycolmap.Reconstruction; with ``with_arrays`` a pair (reconstruction, arrays) where
        arrays is None for a text model, else a dict with "images" (image_id -> structured
        points2D) and "points3D" (ids, xyz): pycolmap's per-element Python access costs about
        a microsecond per observation, numpy reads them in bulk.
    """
    import pycolmap

    folder = Path(folder)
    fmt = _model_format(folder)
    if fmt is None:
        raise InputError(
            f"{folder}: no COLMAP model here (need cameras, images and points3D as .bin or .txt); "
            "run COLMAP's mapper or point --scene at the right folder"
        )
    arrays = _check_binary_model(folder) if fmt == ".bin" else None
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises ValueError, IndexError, RuntimeError on bad files
        reason = " ".join(str(exc).split())
        if len(reason) > 160:
            reason = reason[:157] + "..."
        raise InputError(
            f"{folder}: cannot read the COLMAP model ({type(exc).__name__}: {reason}); "
            "re-export it with colmap model_converter or rerun the reconstruction"
        ) from None
    return (rec, arrays) if with_arrays else rec


def intrinsics_matrix(
    camera: pycolmap.Camera, model_file: Path, image_dir: Path, sparse_dir: Path
) -> np.ndarray:
    """K (3, 3) float64 of a pinhole pycolmap camera; a distorted model is refused."""
    name = camera.model.name
    params = np.asarray(camera.params, dtype=np.float64)
    zero_from = _ZERO_DISTORTION_OK.get(name)
    undistorted = name in PINHOLE_MODELS or (
        zero_from is not None and not np.any(params[zero_from:])
    )
    if not undistorted:
        raise InputError(
            f"{model_file}: camera {camera.camera_id} uses the distorted model {name}; undistort "
            "the scene "
            f"with `colmap image_undistorter --image_path {image_dir} --input_path {sparse_dir} "
            "--output_path OUT --output_type COLMAP` and use OUT, or pass --undistort"
        )
    return np.asarray(camera.calibration_matrix(), dtype=np.float64)


def _has_distortion(rec) -> bool:
    for camera in rec.cameras.values():
        name = camera.model.name
        zero_from = _ZERO_DISTORTION_OK.get(name)
        params = np.asarray(camera.params)
        if name not in PINHOLE_MODELS and not (
            zero_from is not None and not np.any(params[zero_from:])
        ):
            return True
    return False


def undistort_scene(root: str | Path, sparse_dir: str | Path, image_dir: str | Path) -> Path:
    """Undistort a scene with pycolmap into ``<root>/priorbake_undistorted`` (reused when present).

    The output is written to a temporary sibling folder and renamed when
    complete, so an interrupted run never leaves a half-written model behind.

    Returns:
        the undistorted scene folder (``images/`` and ``sparse/``).
    """
    import pycolmap

    root = Path(root)
    out = root / UNDISTORTED_DIR
    if find_sparse_model(out) is not None:
        return out
    tmp = root / f"{UNDISTORTED_DIR}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        pycolmap.undistort_images(str(tmp), str(sparse_dir), str(image_dir), output_type="COLMAP")
    except Exception as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(
            f"{sparse_dir}: undistortion failed ({' '.join(str(exc).split())[:160]}); "
            "run colmap image_undistorter by hand"
        ) from None
    if out.exists():  # an older partial output: replace it
        shutil.rmtree(out)
    tmp.rename(out)
    return out


def _sparse_arrays(rec, arrays):
    """Point ids (P,) uint64 sorted, xyz (P, 3), and a function image -> (xy (N, 2), ids (N,)).

    Uses the bulk arrays of a binary model when given (checked against pycolmap's
    counts), else pycolmap's per-element accessors.
    """
    if arrays is not None and "points3D" in arrays and "images" in arrays:
        ids, xyz = arrays["points3D"]
        per_image = arrays["images"]
        if len(ids) == rec.num_points3D() and set(per_image) >= set(rec.images):
            order = np.argsort(ids, kind="stable")

            def from_file(image):
                records = per_image[image.image_id]
                records = records[records["point3D_id"] != _INVALID_POINT3D]
                xy = np.stack([records["x"], records["y"]], axis=1).astype(np.float64)
                return xy, records["point3D_id"].astype(np.uint64)

            return ids[order], xyz[order], from_file
    point_ids = np.array(sorted(rec.point3D_ids()), dtype=np.uint64)
    xyz = np.array([rec.points3D[int(pid)].xyz for pid in point_ids], dtype=np.float64).reshape(
        -1, 3
    )

    def from_pycolmap(image):
        observed = [p for p in image.points2D if p.has_point3D()]
        xy = np.array([p.xy for p in observed], dtype=np.float64).reshape(-1, 2)
        return xy, np.array([p.point3D_id for p in observed], dtype=np.uint64)

    return point_ids, xyz, from_pycolmap


def load_colmap(
    root: str | Path,
    *,
    scene_id: str,
    layout: str = "colmap",
    undistort: bool = False,
) -> Scene:
    """Load a COLMAP scene: ``<root>/sparse[/0]`` and ``<root>/images``; masks from ``<root>/mask[s]``.

    Only registered images (with a pose) become views, sorted by name. Each
    view's sparse points are the 2D observations that have a 3D point in front
    of the camera: ``points2d`` (P, 2) in COLMAP pixels and ``points_depth``
    (P,) z-depth, in the image's point2D order.

    Args:
        root: the scene folder.
        scene_id: ``dataset/name``.
        layout: recorded in the scene (``colmap``, ``dtu``, ``tnt``).
        undistort: undistort a distorted model with pycolmap instead of refusing it.
    Returns:
        Scene with ``points3d`` (P, 3) sorted by point id.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: scene folder not found; check --scene and --data-root")
    sparse_dir = find_sparse_model(root)
    if sparse_dir is None:
        raise InputError(
            f"{root}: no sparse model (looked for sparse/0 and sparse with cameras, images and "
            "points3D "
            "as .bin or .txt); run COLMAP's mapper or copy the model there"
        )
    image_dir = root / "images"
    if not image_dir.is_dir():
        raise InputError(
            f"{image_dir}: image folder not found; put the scene's images in {image_dir}"
        )
    rec, arrays = read_model(sparse_dir, with_arrays=True)
    extras: dict = {"sparse_dir": str(sparse_dir)}
    mask_dir = find_mask_dir(root)
    if undistort and _has_distortion(rec):
        undistorted = undistort_scene(root, sparse_dir, image_dir)
        extras["undistorted_from"] = str(sparse_dir)
        if mask_dir is not None:
            extras.setdefault("warnings", []).append(
                f"{mask_dir}: masks are not undistorted and were not used; undistort them like "
                "the images"
            )
            mask_dir = None
        found = find_sparse_model(undistorted)
        if found is None:
            raise InputError(
                f"{undistorted}: the undistortion wrote no sparse model; delete the folder and "
                "rerun"
            )
        sparse_dir = found
        image_dir = undistorted / "images"
        rec, arrays = read_model(sparse_dir, with_arrays=True)
        extras["sparse_dir"] = str(sparse_dir)
    model_file = sparse_dir / (
        "cameras.bin" if _model_format(sparse_dir) == ".bin" else "cameras.txt"
    )
    intrinsics = {
        cid: intrinsics_matrix(cam, model_file, image_dir, sparse_dir)
        for cid, cam in rec.cameras.items()
    }

    point_ids, points3d, observations = _sparse_arrays(rec, arrays)

    views = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        camera = rec.cameras[image.camera_id]
        image_path = image_dir / image.name
        if not image_path.is_file():
            raise InputError(
                f"{image_path}: image named by the model {sparse_dir} is missing; "
                "copy it there or remove it from the model"
            )
        cam_from_world = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        xy, ids = observations(image)
        # Observations of points the model does not hold are dropped, as pycolmap does.
        where = np.searchsorted(point_ids, ids)
        where = np.minimum(where, max(len(point_ids) - 1, 0))
        known = (point_ids[where] == ids) if len(point_ids) else np.zeros(len(ids), dtype=bool)
        world = points3d[where[known]]
        depth = world @ cam_from_world[2, :3] + cam_from_world[2, 3]
        in_front = depth > 0
        points2d, points_depth = xy[known][in_front], depth[in_front]
        views.append(
            image_view(
                image.name,
                image_path,
                (int(camera.width), int(camera.height)),
                intrinsics[image.camera_id].copy(),
                cam_from_world,
                mask_dir=mask_dir,
                points2d=points2d,
                points_depth=points_depth,
            )
        )
    if not views:
        raise InputError(
            f"{sparse_dir}: the model has no registered images; rerun the reconstruction"
        )
    return build_scene(
        views,
        scene_id=scene_id,
        layout=layout,
        root=root,
        image_dir=image_dir,
        source=sparse_dir,
        points3d=points3d,
        extras=extras,
    )
