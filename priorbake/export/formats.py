"""Exports of a cached prior into the file layouts other trainers read.

Formats:

``cmgs``
    The authors' trainer (CMGS, PGSR-derived). COLMAP-like scenes:
    ``depth_vggt/<stem>_depth.pt`` and ``conf_vggt/<stem>_conf.pt`` beside
    ``images/`` (in the scene folder, or ``out_dir``); Blender scenes:
    ``vggt/<split>/depth/<stem>_depth.pt`` and ``vggt/<split>/conf/<stem>_conf.pt``.
    float32 torch tensors, depth (H, W), confidence (1, H, W). The folder names
    are the trainer's and do not change with the prior. Invalid depth (NaN in
    the cache) is written as depth 0 with confidence 0, so the trainer's
    weighted loss ignores it; a prior without confidence (monocular) gets
    confidence 1 where its depth is valid (the paper's weight for such priors).
    Needs torch (the ``torch`` extra).

``nerfstudio``
    ``depths/<stem>.npy`` (float32 (H, W), scene units, 0 = no depth, as
    nerfstudio's depth losses mask it) referenced by ``depth_file_path`` in a
    ``transforms.json`` written into ``out_dir`` (default: the scene folder):
    for Blender scenes a copy of the split's ``transforms_<split>.json`` (its
    frames' ``file_path`` made relative to ``out_dir`` with the extension
    spelled out, and fl_x/fl_y/cx/cy/w/h added from the cache's cameras), for
    other scenes one built from the cache's cameras (per-frame fl_x, fl_y, cx,
    cy, w, h and ``transform_matrix`` = camera-to-world in OpenGL axes,
    ``applied_transform`` identity). Normals go to
    ``normals_from_pretrain/<stem>.png`` as dn-splatter reads them with its
    default ``normal_format="opengl"`` and ``normal_frame="camera_frame"``:
    RGB = round(255 (n + 1) / 2) with n in the OpenGL camera frame (x right,
    y up, z backward, i.e. the cache's OpenCV normal times (1, -1, -1));
    pixels without a normal are (128, 128, 128), the zero vector. The depth is
    in scene units, so train with ``--pipeline.datamanager.dataparser.depth-unit-scale-factor 1.0``
    (nerfstudio's default 1e-3 expects millimetres).

``npy``
    Plain arrays: ``depth/<stem>.npy`` (H, W), ``confidence/<stem>.npy`` (H, W),
    ``normal/<stem>.npy`` (H, W, 3) float32 with the cache's conventions (NaN
    invalid, OpenCV camera frame), and ``cameras.json`` (names, sizes, K,
    cam_from_world, the files of each view). Default ``out_dir``:
    ``<scene>/priorbake_npy/<prior>``.

Which depth: the scene-unit ``depth`` when the prior is aligned, else the raw
``depth_model``; :attr:`ExportResult.metadata` says which. An export checks
every target path before it writes anything, and refuses an existing one
unless ``overwrite``. Only views done in the cache are exported.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from priorbake.errors import InputError

__all__ = [
    "FORMATS",
    "ExportResult",
    "encode_normals_png",
    "export_cache",
    "opengl_from_cam_from_world",
]

FORMATS = ("cmgs", "nerfstudio", "npy")
TORCH_MISSING = (
    "the cmgs export needs torch: pip install 'priorbake[torch]' (or torch==2.13.0 here)"
)
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".JPG", ".PNG", ".JPEG")
_BLENDER_LAYOUTS = ("blender", "nerf_synthetic", "shiny_blender")


class ExportResult(list):
    """The paths written (a ``list[Path]``), with ``metadata`` about the export.

    metadata keys: format, prior, out_dir, depth_source ("depth" | "depth_model"
    | None), depth_units ("scene" | "model"), confidence ("model" | "derived" |
    "ones" | None), views (exported), skipped (names of views not done), notes.
    """

    def __init__(self, paths, metadata: dict):
        super().__init__(paths)
        self.metadata = metadata


def opengl_from_cam_from_world(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenGL axes (x right, y up, z backward) from an OpenCV ``[R|t]``.

    The inverse of the Blender conversion in docs/conventions.md (flip y and z columns, invert).

    Args:
        cam_from_world: (3, 4) float.
    Returns:
        (4, 4) float64.
    """
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    if cam_from_world.shape != (3, 4):
        raise InputError(f"cam_from_world: expected shape (3, 4), got {cam_from_world.shape}")
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    c2w[:3, 1:3] *= -1.0
    return c2w


# -- what to export -----------------------------------------------------------


def _depth_source(prior) -> tuple[str | None, str | None]:
    arrays = prior.arrays
    aligned = (prior.attrs.get("depth") or {}).get("aligned", "none")
    if "depth" in arrays and aligned != "none":
        return "depth", "scene"
    if "depth_model" in arrays:
        return "depth_model", "model"
    return None, None


def _confidence_kind(prior) -> str | None:
    if "confidence" not in prior.arrays:
        return None
    return "derived" if (prior.attrs.get("confidence") or {}).get("derived") else "model"


def _stems(names: list[str], indices) -> dict[int, str]:
    stems = {int(i): Path(names[i]).stem for i in indices}
    seen: dict[str, int] = {}
    for i, stem in stems.items():
        if stem in seen:
            raise InputError(
                f"views {names[seen[stem]]!r} and {names[i]!r} share the file stem {stem!r}, so their "
                f"exported files would collide; export the splits or folders separately"
            )
        seen[stem] = i
    return stems


def _find_image(scene_root: Path, name: str) -> Path:
    for folder in (scene_root / "images", scene_root / "image", scene_root):
        if (folder / name).is_file():
            return folder / name
    return scene_root / "images" / name


# -- writers --------------------------------------------------------------------


def _nan_to_zero(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=np.float32, copy=True)
    x[~np.isfinite(x)] = 0.0
    return x


def _save_torch(torch, array: np.ndarray) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        # A fresh contiguous tensor, so torch.save stores this map and nothing else.
        torch.save(torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32)).clone(), path)

    return write


def _save_npy(array: np.ndarray) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        np.save(path, np.ascontiguousarray(array, dtype=np.float32))

    return write


def _save_text(text: str) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        path.write_text(text, encoding="utf-8")

    return write


def encode_normals_png(normal: np.ndarray) -> np.ndarray:
    """(H, W, 3) OpenCV-frame normals -> (H, W, 3) uint8 BGR for cv2.imwrite, dn-splatter style.

    RGB = round(255 (n_gl + 1) / 2), n_gl = n * (1, -1, -1); invalid pixels 128 (zero vector).
    """
    n = np.asarray(normal, dtype=np.float32) * np.array([1.0, -1.0, -1.0], np.float32)
    invalid = ~np.isfinite(n).all(axis=-1)
    rgb = np.clip(np.rint((np.nan_to_num(n) + 1.0) * 127.5), 0, 255).astype(np.uint8)
    rgb[invalid] = 128
    return np.ascontiguousarray(rgb[..., ::-1])


def _save_png(normal: np.ndarray) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        if not cv2.imwrite(str(path), encode_normals_png(normal)):
            raise InputError(f"{path}: could not write the PNG; check the folder is writable")

    return write


# -- the export -----------------------------------------------------------------


def export_cache(
    cache_path: str | Path,
    prior: str,
    fmt: str,
    out_dir: str | Path | None = None,
    *,
    overwrite: bool = False,
    scene_root: str | Path | None = None,
    split: str | None = None,
) -> ExportResult:
    """Export a cached prior to another trainer's layout (see the module docstring).

    Args:
        cache_path: the cache's ``.zarr`` folder.
        prior: the prior group to export (e.g. ``vggt`` or ``depth_anything+consistency``).
        fmt: "cmgs", "nerfstudio" or "npy".
        out_dir: where to write; default the scene folder (cmgs, nerfstudio) or
            ``<scene>/priorbake_npy/<prior>`` (npy).
        overwrite: replace existing files; without it an existing target is refused
            before anything is written.
        scene_root: the scene folder, when it moved since the bake (default: the
            cache's record of it). Needed for Blender transforms and image paths.
        split: the Blender split (default: the cache's).
    Returns:
        :class:`ExportResult`: the paths written, and ``metadata``.
    """
    import priorbake

    if fmt not in FORMATS:
        raise InputError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    torch = None
    if fmt == "cmgs":
        try:
            import torch
        except ImportError:
            raise InputError(TORCH_MISSING) from None
    cache = priorbake.open_cache(cache_path)
    source = cache.prior(prior)
    scene = cache.scene
    scene_root = Path(scene_root) if scene_root is not None else Path(scene["source"])
    layout = scene.get("layout", "colmap")
    blender = layout in _BLENDER_LAYOUTS
    split = split or scene.get("split") or "train"
    if out_dir is None:
        if not scene_root.is_dir():
            raise InputError(
                f"{scene_root}: scene folder not found (the cache records it); pass --out or --scene-root"
            )
        out_dir = scene_root / "priorbake_npy" / prior if fmt == "npy" else scene_root
    out_dir = Path(out_dir)
    depth_source, depth_units = _depth_source(source)
    confidence = _confidence_kind(source)
    done = np.flatnonzero(np.asarray(source.done, dtype=bool))
    if len(done) == 0:
        raise InputError(
            f"{cache.path}: prior '{prior}' has no finished views to export; run `priorbake run` first"
        )
    stems = _stems(cache.names, done)
    metadata = {
        "format": fmt,
        "prior": prior,
        "model": source.attrs.get("model"),
        "out_dir": str(out_dir),
        "depth_source": depth_source,
        "depth_units": depth_units,
        "confidence": confidence,
        "views": len(done),
        "skipped": [cache.names[i] for i in range(len(cache)) if i not in stems],
        "notes": [],
    }
    if fmt == "cmgs":
        if depth_source is None:
            raise InputError(
                f"{cache.path}: prior '{prior}' has no depth; the cmgs export needs depth and confidence"
            )
        if confidence is None:
            metadata["confidence"] = "ones"
            metadata["notes"].append(
                "no confidence in the prior: written as 1 where depth is valid"
            )
        plan = _plan_cmgs(torch, source, stems, out_dir, blender, split, depth_source)
    elif fmt == "nerfstudio":
        if depth_units == "model":
            metadata["notes"].append("depth is the model's raw output, not scene units")
        metadata["notes"].append(
            "train with depth-unit-scale-factor 1.0: depths are in scene units, 0 = none"
        )
        plan = _plan_nerfstudio(
            cache, source, stems, out_dir, scene_root, blender, split, depth_source
        )
    else:
        plan = _plan_npy(cache, source, stems, out_dir, depth_source, metadata)
    return ExportResult(_run(plan, overwrite), metadata)


def _run(
    plan: list[tuple[Path, Callable[[], Callable[[Path], None]]]], overwrite: bool
) -> list[Path]:
    """Check every target, then write them; ``plan`` holds (path, make_writer) pairs."""
    paths = [p for p, _ in plan]
    if len(set(paths)) != len(paths):
        raise InputError("export: two views map to the same file; check the view names")
    if not overwrite:
        for path in paths:
            if path.exists():
                raise InputError(
                    f"{path}: already exists; pass --overwrite to replace it, or another --out"
                )
    written = []
    for path, make in plan:
        path.parent.mkdir(parents=True, exist_ok=True)
        make()(path)
        written.append(path)
    return written


class _Views:
    """One view's maps at a time (the plan is made up front, the maps read when written)."""

    def __init__(self, prior):
        self.prior = prior
        self.index = None
        self.view = None

    def __call__(self, index: int):
        if self.index != index:
            self.view = self.prior[index]
            self.index = index
        return self.view


def _plan_cmgs(torch, source, stems, out_dir, blender, split, depth_source):
    views = _Views(source)
    if blender:
        depth_dir, conf_dir = out_dir / "vggt" / split / "depth", out_dir / "vggt" / split / "conf"
    else:
        depth_dir, conf_dir = out_dir / "depth_vggt", out_dir / "conf_vggt"

    def depth_of(i):
        return _nan_to_zero(getattr(views(i), depth_source))

    def conf_of(i):
        view = views(i)
        raw_depth = getattr(view, depth_source)
        valid = np.isfinite(raw_depth)
        conf = (
            np.ones(raw_depth.shape, np.float32)
            if view.confidence is None
            else _nan_to_zero(view.confidence)
        )
        conf[~valid] = 0.0
        return conf[None]

    plan = []
    for i, stem in stems.items():
        plan.append((depth_dir / f"{stem}_depth.pt", lambda i=i: _save_torch(torch, depth_of(i))))
        plan.append((conf_dir / f"{stem}_conf.pt", lambda i=i: _save_torch(torch, conf_of(i))))
    return plan


def _relpath(path: Path, start: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path(start).resolve())).as_posix()


def _intrinsics_fields(K: np.ndarray, size) -> dict:
    return {
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "w": int(size[0]),
        "h": int(size[1]),
    }


def _blender_frames(scene_root: Path, split: str, names: list[str], stems: dict[int, str]):
    source = scene_root / f"transforms_{split}.json"
    if not source.is_file():
        raise InputError(
            f"{source}: not found; pass --scene-root (the Blender scene folder) or --split"
        )
    try:
        meta = json.loads(source.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{source}: not valid JSON ({exc}); fix or regenerate the file") from None
    by_name = {names[i]: i for i in stems}
    matched = []
    for frame in meta.get("frames", []):
        candidate = scene_root / str(frame.get("file_path", ""))
        options = [candidate] + [
            candidate.parent / (candidate.name + ext) for ext in _IMAGE_EXTENSIONS
        ]
        image = next((p for p in options if p.is_file()), None)
        if image is None:
            continue
        name = _relpath(image, scene_root)
        if name in by_name:
            matched.append((frame, image, by_name[name]))
    return meta, matched, source


def _plan_nerfstudio(cache, source, stems, out_dir, scene_root, blender, split, depth_source):
    views = _Views(source)
    plan = []
    sizes, Ks = cache.sizes, cache.K
    if blender:
        meta, matched, json_source = _blender_frames(scene_root, split, cache.names, stems)
        if not matched:
            raise InputError(
                f"{json_source}: none of its frames are views of the cache; pass the right --scene-root or --split"
            )
        meta = json.loads(json.dumps(meta))
        frames = []
        for frame, image, i in matched:
            frame = dict(frame)
            frame["file_path"] = _relpath(image, out_dir)
            frames.append((frame, i))
    else:
        meta = {"camera_model": "PINHOLE", "applied_transform": np.eye(4)[:3].tolist()}
        frames = []
        for i in stems:
            frame = {
                "file_path": _relpath(_find_image(scene_root, cache.names[i]), out_dir),
                "transform_matrix": opengl_from_cam_from_world(cache.cam_from_world[i]).tolist(),
                **_intrinsics_fields(Ks[i], sizes[i]),
            }
            frames.append((frame, i))
    shared = {json.dumps(_intrinsics_fields(Ks[i], sizes[i])) for _, i in frames}
    if len(shared) == 1:
        meta.update(_intrinsics_fields(Ks[frames[0][1]], sizes[frames[0][1]]))
    else:
        for frame, i in frames:
            frame.update(_intrinsics_fields(Ks[i], sizes[i]))
    meta["frames"] = []
    for frame, i in frames:
        stem = stems[i]
        if depth_source is not None:
            path = out_dir / "depths" / f"{stem}.npy"
            frame["depth_file_path"] = f"depths/{stem}.npy"
            plan.append(
                (path, lambda i=i: _save_npy(_nan_to_zero(getattr(views(i), depth_source))))
            )
        if "normal" in source.arrays:
            plan.append(
                (
                    out_dir / "normals_from_pretrain" / f"{stem}.png",
                    lambda i=i: _save_png(views(i).normal),
                )
            )
        meta["frames"].append(frame)
    plan.append(
        (out_dir / "transforms.json", lambda: _save_text(json.dumps(meta, indent=2) + "\n"))
    )
    return plan


def _plan_npy(cache, source, stems, out_dir, depth_source, metadata):
    views = _Views(source)
    plan = []
    records = []
    for i, stem in stems.items():
        files = {}
        if depth_source is not None:
            files["depth"] = f"depth/{stem}.npy"
            plan.append(
                (out_dir / files["depth"], lambda i=i: _save_npy(getattr(views(i), depth_source)))
            )
        if "confidence" in source.arrays:
            files["confidence"] = f"confidence/{stem}.npy"
            plan.append((out_dir / files["confidence"], lambda i=i: _save_npy(views(i).confidence)))
        if "normal" in source.arrays:
            files["normal"] = f"normal/{stem}.npy"
            plan.append((out_dir / files["normal"], lambda i=i: _save_npy(views(i).normal)))
        records.append(
            {
                "name": cache.names[i],
                "size": [int(s) for s in cache.sizes[i]],
                "K": cache.K[i].tolist(),
                "cam_from_world": cache.cam_from_world[i].tolist(),
                "files": files,
            }
        )
    doc = {
        "prior": metadata["prior"],
        "model": metadata["model"],
        "depth_source": depth_source,
        "depth_units": metadata["depth_units"],
        "confidence": metadata["confidence"],
        "conventions": {
            "camera": "OpenCV (x right, y down, z forward); cam_from_world is [R|t]",
            "pixels": "K has the top-left pixel centre at (0.5, 0.5)",
            "depth": "z-depth float32, NaN invalid",
            "normal": "unit, OpenCV camera frame, facing the camera; NaN invalid",
            "confidence": "[0, 1], per-view min-max normalised",
        },
        "views": records,
    }
    plan.append((out_dir / "cameras.json", lambda: _save_text(json.dumps(doc, indent=2) + "\n")))
    return plan
