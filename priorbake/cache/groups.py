"""A store's groups as priorbake lays them out: the scene attributes, a prior group's
arrays and its per-view state arrays, and the stamped attributes of every element.

What the local writer (:mod:`priorbake.cache.writer`) and a store shared by work units
(:mod:`priorbake.cache.shared`) both build, so both build it the same way.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import numpy as np

from priorbake.cache.layout import ARRAY_DTYPES
from priorbake.cache.remote import Location
from priorbake.cache.store import (
    compressors,
    create_array,
)
from priorbake.cache.versions import ATTRS_KEY, read_element, stamp
from priorbake.scene.types import Scene

__all__ = [
    "FAILURE_CODES",
    "PROVENANCE_KEYS",
    "STAGING",
    "STATE_ARRAYS",
    "create_prior_arrays",
    "fill_value_for",
    "new_prior_attrs",
    "now_utc",
    "prior_array_names",
    "scene_attrs",
    "write_attrs",
]

#: Attributes that must match for views to share one prior group.
PROVENANCE_KEYS = ("model", "weights", "preprocess", "options", "outputs")
#: Where stores, new prior groups and --force rebakes are built before their commit.
STAGING = ".staging"
#: ``state/failure_code`` of a view: why it is not done.
FAILURE_CODES = {"none": 0, "prediction": 1, "image": 2, "damaged": 3, "input_changed": 4}
#: dtype and fill value of the per-view state arrays priorbake itself writes.
STATE_ARRAYS: dict[str, tuple[Any, Any]] = {
    "method": (str, ""),
    "normal_source": (str, ""),
    "failure": (str, ""),
    "failure_code": ("uint8", 0),
}


def scene_attrs(scene: Scene, scale: float, extra: dict) -> dict:
    """The root's ``scene`` attributes of a store baked from ``scene`` at ``scale``."""
    return {
        "id": scene.id,
        "layout": scene.layout,
        "source": str(scene.root),
        "image_dir": str(scene.image_dir),
        "images_digest": scene.images_digest(),
        "num_views": len(scene.views),
        "scale": scale,
        "split": scene.split,
        "has_sparse": scene.has_sparse,
        **extra,
    }


def prior_array_names(has_depth: bool, has_confidence: bool) -> list[str]:
    """The arrays of a new prior group, sorted: what a model gives decides which."""
    arrays = ["normal", "alignment", "done"]
    if has_depth:
        arrays = ["depth", "depth_model", "alignment_method", *arrays]
    if has_confidence:
        arrays += ["confidence", "confidence_raw"]
    return sorted(arrays)


def new_prior_attrs(attrs: dict, arrays: list[str]) -> dict:
    """A new prior group's ``priorbake_prior`` attributes: the model's, its arrays, partial."""
    now = now_utc()
    return {**attrs, "arrays": arrays, "status": "partial", "failed": {}, "created": now,
            "updated": now}  # fmt: skip


def create_prior_arrays(
    group, arrays: list[str], sizes: np.ndarray, *, overwrite: bool = False
) -> None:
    """Create a prior group's arrays (one view per chunk, padded to the largest view) and the
    state arrays every rerun expects from the start.

    Args:
        group: the zarr group of the prior.
        arrays: from :func:`prior_array_names`.
        sizes: (V, 2) int (width, height) of the views.
        overwrite: replace arrays that exist (what a creator that died part way left).
    """
    n = len(sizes)
    width, height = int(sizes[:, 0].max()), int(sizes[:, 1].max())
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    for array in arrays:
        dtype = ARRAY_DTYPES[array]
        if array == "normal":
            shape, chunks = (n, height, width, 3), (1, height, width, 3)
        elif array == "alignment":
            shape, chunks = (n, 3), (1, 3)
        elif array in ("done", "alignment_method"):
            shape, chunks = (n,), (1,)
        else:
            shape, chunks = (n, height, width), (1, height, width)
        channels = shape[3] if len(shape) == 4 else 1
        create_array(group, array, shape=shape, dtype=dtype, chunks=chunks,
                     fill_value=fill_value_for(dtype), compressors=compressors(dtype, channels=channels),
                     overwrite=overwrite)  # fmt: skip
    state = group.require_group("state")
    for key in ("failure", "failure_code"):  # present from the start, as in any rerun
        state_dtype, fill = STATE_ARRAYS[key]
        create_array(state, key, shape=(n,), dtype=state_dtype, chunks=(1,), fill_value=fill,
                     compressors=None if state_dtype is str else compressors(state_dtype),
                     overwrite=overwrite)  # fmt: skip


def now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def fill_value_for(dtype: str):
    kind = np.dtype(dtype).kind
    return False if kind == "b" else np.nan if kind in "fc" else 0


def write_attrs(kind: str, group, attrs: dict, where: Location) -> dict:
    """Stamp, validate and write an element's priorbake attributes; returns what was written."""
    stamped = stamp(kind, attrs)
    read_element(kind, stamped, where)
    group.attrs[ATTRS_KEY[kind]] = stamped
    return stamped
