"""Benchmark datasets: their scene lists and how their folders are laid out.

Layouts, detected from the folder (the dataset name only picks the label):

- ``blender``: ``transforms_{split}.json`` (NeRF-synthetic, Shiny Blender).
- ``dtu``: a COLMAP model in a DTU scan (``images/``, ``mask/``, ``sparse/0``), as
  distributed for 2DGS and PGSR.
- ``dtu-idr``: a DTU scan with ``cameras.npz`` and no sparse model (IDR, NeuS).
- ``tnt``: Tanks and Temples after COLMAP undistortion (a COLMAP layout).
- ``colmap``: any other ``sparse/0`` or ``sparse`` + ``images/``.
"""

from __future__ import annotations

from pathlib import Path

from priorbake.errors import InputError
from priorbake.scene.colmap import find_sparse_model
from priorbake.scene.dtu import find_idr_cameras

__all__ = [
    "DATASETS",
    "DTU_SCANS",
    "LAYOUTS",
    "NERF_SYNTHETIC_SCENES",
    "SHINY_SCENES",
    "TNT_SCENES",
    "benchmark_scenes",
    "detect_layout",
    "normalize_scene_name",
]

DTU_SCANS = (24, 37, 40, 55, 63, 65, 69, 83, 97, 105, 106, 110, 114, 118, 122)
TNT_SCENES = ("Barn", "Caterpillar", "Courthouse", "Ignatius", "Meetingroom", "Truck")
SHINY_SCENES = ("car", "coffee", "helmet", "toaster")
NERF_SYNTHETIC_SCENES = ("chair", "drums", "ficus", "hotdog", "lego", "materials", "mic", "ship")

LAYOUTS = ("blender", "colmap", "dtu", "dtu-idr", "tnt")

DATASETS = {
    "dtu": tuple(f"scan{n}" for n in DTU_SCANS),
    "tnt": TNT_SCENES,
    "shiny_blender": SHINY_SCENES,
    "nerf_synthetic": NERF_SYNTHETIC_SCENES,
}
#: Datasets whose COLMAP scenes get their own layout label.
_COLMAP_LAYOUTS = {"dtu": "dtu", "tnt": "tnt"}
_ALIASES = {
    "tanks_and_temples": "tnt",
    "tanksandtemples": "tnt",
    "shiny": "shiny_blender",
    "nerf-synthetic": "nerf_synthetic",
    "blender": "nerf_synthetic",
}


def _dataset_key(dataset: str) -> str:
    key = dataset.strip().lower()
    return _ALIASES.get(key, key)


def benchmark_scenes(dataset: str) -> list[str]:
    """Scene ids (``"dtu/scan24"``) of a dataset's usual benchmark split.

    Args:
        dataset: ``dtu``, ``tnt``, ``shiny_blender`` or ``nerf_synthetic`` (aliases:
            ``tanks_and_temples``, ``shiny``, ``blender``).
    """
    key = _dataset_key(dataset)
    if key not in DATASETS:
        raise InputError(
            f"unknown dataset '{dataset}'; choose one of {', '.join(sorted(DATASETS))}"
        )
    return [f"{key}/{name}" for name in DATASETS[key]]


def normalize_scene_name(dataset: str, name: str) -> str:
    """``dtu/24`` -> ``scan24``; other names unchanged."""
    if _dataset_key(dataset) == "dtu" and name.isdigit():
        return f"scan{int(name)}"
    return name


def detect_layout(root: str | Path, dataset: str | None = None) -> str:
    """The layout of a scene folder (one of :data:`LAYOUTS`).

    A sparse model wins over ``cameras.npz`` (2DGS's DTU ships both). The
    dataset name turns a COLMAP layout into ``dtu`` or ``tnt``.

    Raises:
        InputError: the folder matches no layout; the message lists what was looked for.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: scene folder not found; check --scene and --data-root")
    key = _dataset_key(dataset) if dataset else None
    if any(root.glob("transforms_*.json")):
        return "blender"
    if find_sparse_model(root) is not None:
        return _COLMAP_LAYOUTS.get(key or "", "colmap")
    if find_idr_cameras(root) is not None:
        return "dtu-idr"
    if (root / "sparse").is_dir():
        # An incomplete model folder: the COLMAP loader says what is missing.
        return _COLMAP_LAYOUTS.get(key or "", "colmap")
    raise InputError(
        f"{root}: not a scene folder (looked for transforms_*.json, sparse/0 or sparse with a "
        "COLMAP model, "
        "and cameras.npz); point --scene at a scene folder"
    )
