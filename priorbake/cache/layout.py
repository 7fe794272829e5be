"""Cache format v1: names, versions, schema validation and the registry of readers.

Versioned I/O dispatches on (format, major version), as anndata's IO registry
does: the writer stamps :data:`VERSION` once in the root attributes, and every
open goes through :func:`check_version`, which accepts this major version,
upgrades an older one through :mod:`priorbake.cache.migrate`, and refuses a
newer one with a message that names it.
"""

from __future__ import annotations

from pathlib import Path

import jsonschema

from priorbake import __version__
from priorbake.errors import InputError, VersionError
from priorbake.resources import schema

__all__ = [
    "ARRAY_DTYPES",
    "FORMAT",
    "PRIOR_ARRAYS",
    "READABLE_MAJORS",
    "VERSION",
    "check_version",
    "parse_version",
    "store_path",
    "validate_prior_attrs",
    "validate_root_attrs",
]

FORMAT = "priorbake-cache"
VERSION = "1.0"
#: Major versions this priorbake reads (older ones need a migration in migrate.py).
READABLE_MAJORS = (1,)

#: Per-view arrays of a prior group: dtype and trailing shape after (N, H, W).
PRIOR_ARRAYS = (
    "depth",
    "depth_model",
    "confidence",
    "confidence_raw",
    "normal",
    "alignment",
    "alignment_method",
    "done",
)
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


def parse_version(text: str, path: Path) -> tuple[int, int]:
    try:
        major, minor = (int(p) for p in str(text).split("."))
    except ValueError:
        raise VersionError(
            f"{path}: cache format version {text!r} is not MAJOR.MINOR; the store is damaged"
        ) from None
    return major, minor


def check_version(attrs: dict, path: Path) -> tuple[int, int]:
    """Validate the (format, version) stamp of a store's root attributes.

    Returns the (major, minor) found. Raises :class:`VersionError` for another
    format or a major version this priorbake does not read.
    """
    if not isinstance(attrs, dict) or attrs.get("format") != FORMAT:
        found = attrs.get("format") if isinstance(attrs, dict) else None
        raise VersionError(
            f"{path}: not a priorbake cache (attrs['priorbake'].format is {found!r}, "
            f"expected {FORMAT!r}); pass the .zarr folder that `priorbake run` wrote"
        )
    major, minor = parse_version(attrs.get("version", ""), path)
    if major > max(READABLE_MAJORS):
        writer = attrs.get("writer", {}).get("version", "a newer priorbake")
        raise VersionError(
            f"{path}: cache format version {major}.{minor} (written by priorbake {writer}) is newer "
            f"than this priorbake {__version__} reads (format {max(READABLE_MAJORS)}.x); "
            f"upgrade priorbake to {writer} or later"
        )
    return major, minor


def _validate(instance: dict, schema_name: str, where: str) -> None:
    validator = jsonschema.Draft202012Validator(schema(schema_name))
    errors = sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        field = ".".join(str(p) for p in err.absolute_path) or "(root)"
        raise InputError(f"{where}: attribute {field}: {err.message} (schemas/{schema_name})")


def validate_root_attrs(attrs: dict, path: Path) -> None:
    major, _ = check_version(attrs, path)
    _validate(attrs, f"cache-{major}.json", f"{path}")


def validate_prior_attrs(attrs: dict, path: Path, major: int = 1) -> None:
    _validate(attrs, f"prior-{major}.json", f"{path}")
