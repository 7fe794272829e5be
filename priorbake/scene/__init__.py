"""Posed scenes in: find a scene folder, detect its layout, load views, cameras and sparse points.

``--scene dataset/name`` resolves to ``<data-root>/dataset/name``; the data
root is the ``data_root`` argument, else the environment variable
``PRIORBAKE_DATA``, else ``./data``. A path to an existing folder works too;
its scene id is ``"<parent folder name>/<folder name>"`` (so
``/mnt/dtu/scan24`` is ``dtu/scan24``, and the parent names the dataset).
"""

from __future__ import annotations

import os
from pathlib import Path

from priorbake.errors import InputError
from priorbake.scene.blender import load_blender
from priorbake.scene.colmap import load_colmap
from priorbake.scene.datasets import detect_layout, normalize_scene_name
from priorbake.scene.dtu import load_dtu_idr
from priorbake.scene.images import LoadedImage, load_image, read_image_size
from priorbake.scene.types import Scene, View

__all__ = [
    "DATA_ENV",
    "LoadedImage",
    "Scene",
    "View",
    "default_data_root",
    "expand_scenes",
    "load_image",
    "load_scene",
    "read_image_size",
    "resolve_scene",
]

DATA_ENV = "PRIORBAKE_DATA"


def default_data_root(data_root: str | Path | None = None) -> tuple[Path, str]:
    """The data root and where it came from (``--data-root``, ``$PRIORBAKE_DATA`` or the default)."""
    if data_root is not None:
        return Path(data_root).expanduser(), "--data-root"
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env).expanduser(), f"${DATA_ENV}"
    return Path("data"), "the default ./data"


def _path_id(path: Path) -> str:
    path = path.resolve()
    parent = path.parent.name
    return f"{parent}/{path.name}" if parent else path.name


def resolve_scene(spec: str | Path, data_root: str | Path | None = None) -> tuple[Path, str]:
    """Find a scene folder and its id.

    A relative ``dataset/name`` is looked up under the data root first
    (``dtu/24`` also finds ``dtu/scan24``), then as a path from the current
    folder; an absolute path only as itself.

    Args:
        spec: ``"dataset/name"`` or a folder path.
        data_root: overrides ``$PRIORBAKE_DATA`` and ``./data``.
    Returns:
        (absolute scene folder, scene id ``"dataset/name"``).
    Raises:
        InputError: nothing found; the message lists the folders tried.
    """
    spec_str = str(spec).strip()
    if not spec_str:
        raise InputError("--scene is empty; pass dataset/name (e.g. dtu/scan24) or a scene folder")
    root, origin = default_data_root(data_root)
    as_path = Path(spec_str).expanduser()
    tried: list[Path] = []
    if not as_path.is_absolute():
        parts = Path(spec_str).parts
        candidates = [root / spec_str]
        if len(parts) == 2:
            normalized = normalize_scene_name(parts[0], parts[1])
            if normalized != parts[1]:
                candidates.append(root / parts[0] / normalized)
        for candidate in candidates:
            tried.append(candidate)
            if candidate.is_dir():
                scene_id = "/".join(Path(candidate).relative_to(root).parts[-2:])
                return candidate.resolve(), scene_id
    tried.append(as_path)
    if as_path.is_dir():
        return as_path.resolve(), _path_id(as_path)
    if as_path.exists():
        raise InputError(
            f"{as_path}: is a file, not a scene folder; pass the folder that holds the scene"
        )
    if as_path.is_absolute():
        raise InputError(f"{as_path}: scene folder not found; check the path given to --scene")
    listed = ", ".join(str(p) for p in tried)
    raise InputError(
        f"scene '{spec_str}' not found (tried {listed}; data root from {origin}); "
        f"pass --data-root or set {DATA_ENV} to the folder holding <dataset>/<scene>"
    )


def expand_scenes(
    specs: list[str] | tuple[str, ...],
    scenes_file: str | Path | None = None,
    data_root: str | Path | None = None,
) -> list[str]:
    """The scenes a dataset run names: ``--scene`` values, globs, and ``--scenes FILE`` lines.

    A value with ``*``, ``?`` or ``[`` is a glob over folders under the data
    root (``'dtu/*'``), expanded in sorted order; ``FILE`` holds one scene a
    line (``#`` starts a comment). Order is kept, duplicates are dropped.

    Returns:
        Scene specs for :func:`load_scene`, in the order named.
    """
    # (spec, where it was named): the --scenes file's line, for the error that names it.
    wanted: list[tuple[str, str | None]] = [(s, None) for s in specs]
    if scenes_file is not None:
        path = Path(scenes_file)
        try:
            lines = path.read_text().splitlines()
        except OSError as exc:
            raise InputError(f"--scenes {path}: cannot read it ({exc.strerror or exc})") from None
        wanted += [
            (line.split("#", 1)[0].strip(), f"--scenes {path} line {n}")
            for n, line in enumerate(lines, start=1)
        ]
    root, origin = default_data_root(data_root)
    found: list[str] = []
    folders: set[Path] = set()
    for spec, where in ((s.strip(), w) for s, w in wanted):
        if not spec:
            continue
        if any(c in spec for c in "*?["):
            base = Path(spec).expanduser()
            matches = (
                sorted(
                    str(p)
                    for p in Path(base.anchor).glob(str(base.relative_to(base.anchor)))
                    if p.is_dir()
                )
                if base.is_absolute()
                else sorted(str(p.relative_to(root)) for p in root.glob(spec) if p.is_dir())
            )
            if not matches:
                raise InputError(
                    f"--scene {spec!r}: no scene folder matches under {root} (data root from {origin})"
                )
        else:
            matches = [spec]
        for match in matches:
            try:
                folder = resolve_scene(match, data_root)[0]
            except InputError as exc:
                raise InputError(f"{where}: {exc}" if where else str(exc)) from None
            # One scene named twice (dtu/scan1 and its folder's path) is baked once.
            if folder not in folders:
                folders.add(folder)
                found.append(match)
    if not found:
        raise InputError("no scene named: pass --scene dataset/name (repeatable) or --scenes FILE")
    return found


def load_scene(
    spec: str | Path,
    data_root: str | Path | None = None,
    *,
    split: str = "train",
    undistort: bool = False,
) -> Scene:
    """Resolve, detect the layout of, and load a scene.

    Args:
        spec: ``"dataset/name"`` or a folder (see :func:`resolve_scene`).
        data_root: overrides ``$PRIORBAKE_DATA`` and ``./data``.
        split: Blender split (``train``, ``test``, ``val``); another layout refuses any but
            ``train`` (its only one).
        undistort: undistort a distorted COLMAP model into ``<scene>/priorbake_undistorted``
            (reused when present) instead of refusing it.
    Returns:
        Scene, views sorted by name.
    """
    root, scene_id = resolve_scene(spec, data_root)
    dataset = scene_id.split("/")[0] if "/" in scene_id else None
    layout = detect_layout(root, dataset)
    # Options a layout would ignore are refused: a "test" bake of a COLMAP scene would
    # silently be its only split, under the train store's name.
    if layout != "blender" and split not in (None, "train"):
        raise InputError(
            f"--split {split}: applies to Blender scenes, and {root} is {layout}; drop it"
        )
    if undistort and layout in ("blender", "dtu-idr"):
        raise InputError(
            f"--undistort applies to COLMAP scenes, and {root} is {layout} (its cameras have no "
            "distortion); drop it"
        )
    if layout == "blender":
        return load_blender(root, scene_id=scene_id, split=split)
    if layout == "dtu-idr":
        return load_dtu_idr(root, scene_id=scene_id)
    return load_colmap(root, scene_id=scene_id, layout=layout, undistort=undistort)
