"""Digests of a bake's inputs: each image's bytes, the camera poses, the sparse model.

Recorded in the store so that a resumed run notices inputs that changed
under it: an image whose content changed is baked again; poses or sparse
points that changed refuse the run (every view's alignment and the shared
cameras depend on them).
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from priorbake.errors import InputError
from priorbake.scene.types import Scene

__all__ = ["image_digests", "scene_digests"]

_BLOCK = 1 << 20


def _file_sha256(path) -> bytes:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while block := f.read(_BLOCK):
                h.update(block)
    except FileNotFoundError:
        raise InputError(f"{path}: image file not found; check the scene's image folder") from None
    except OSError as exc:
        raise InputError(
            f"{path}: cannot read the image ({exc.strerror}); check its permissions"
        ) from None
    return h.digest()


def image_digests(scene: Scene, *, threads: int = 4) -> np.ndarray:
    """(V, 32) uint8: the sha256 of each view's image file (hashlib releases the GIL).

    A file that cannot be read gets an all-zero digest: its view fails when it
    is decoded, with the reason, and the others bake.
    """

    def one(view) -> bytes:
        try:
            return _file_sha256(view.image_path)
        except InputError:
            return bytes(32)

    with ThreadPoolExecutor(max_workers=threads) as pool:
        digests = list(pool.map(one, scene.views))
    return np.frombuffer(b"".join(digests), dtype=np.uint8).reshape(len(scene.views), 32).copy()


def _arrays_sha256(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"\0none")
            continue
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(f"{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def scene_digests(scene: Scene) -> dict[str, str]:
    """``poses_digest`` (every view's K and cam_from_world) and ``sparse_digest`` (the sparse
    points and their per-view observations), sha256 hex, at the images' own resolution."""
    poses = []
    for v in scene.views:
        poses += [np.asarray(v.K), np.asarray(v.cam_from_world)]
    sparse = [scene.points3d]
    for v in scene.views:
        sparse += [v.points2d, v.points_depth]
    return {"poses_digest": _arrays_sha256(poses), "sparse_digest": _arrays_sha256(sparse)}
