"""Cache format v1: names and array dtypes.

Versions, their readers and migrations are in :mod:`priorbake.cache.versions`.
"""

from __future__ import annotations

import warnings
from pathlib import Path

__all__ = ["ARRAY_DTYPES", "UNITS_DIR", "array_keys", "store_path"]

#: The folder of a prior group that holds the work units' records and locks (not zarr).
UNITS_DIR = "units"

#: dtype of each per-view array of a prior group.
ARRAY_DTYPES = {
    "depth": "float32",
    "depth_model": "float32",
    "confidence": "float16",
    "confidence_raw": "float32",
    "normal": "float16",
    "alignment": "float64",
    # a code per view, table in attrs depth.alignment.acceptance.codes (bake.align.METHOD_CODES)
    "alignment_method": "uint8",
    "done": "bool",
}


def store_path(cache_dir: str | Path, scene_id: str, split: str | None = None) -> Path:
    """``<cache-dir>/<dataset>/<scene>.zarr`` for a ``dataset/scene`` id.

    A Blender split other than ``train`` gets its own store,
    ``<scene>_<split>.zarr``: its views are other images, and one store holds
    one image set.
    """
    parts = scene_id.strip("/").split("/")
    dataset, name = (parts[-2], parts[-1]) if len(parts) >= 2 else ("scenes", parts[-1])
    if split and split != "train":
        name = f"{name}_{split}"
    return Path(cache_dir) / dataset / f"{name}.zarr"


def array_keys(group) -> list[str]:
    """The sorted names of a zarr group's arrays, without zarr's warning about a prior
    group's ``units/`` folder of records (plain JSON beside the arrays, by design)."""
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=f"Object at {UNITS_DIR} is not recognized", category=UserWarning
        )
        return sorted(group.array_keys())
