"""Writing a cache: cameras once, then prior groups view by view.

Every array is chunked one view per chunk, so a view is one chunk write and
an interrupted run loses at most the views in flight. ``done`` is set only
after a view's maps are written, so it is the record of completion.
"""

from __future__ import annotations

import shutil
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from priorbake.cache.layout import ARRAY_DTYPES
from priorbake.cache.lock import StoreLock
from priorbake.cache.store import ChunkWriter, compressors, consolidate, open_group, read_flags
from priorbake.cache.versions import ATTRS_KEY, migrate_store, read_element, stamp
from priorbake.errors import InputError, ShapeError
from priorbake.scene.types import Scene

__all__ = ["PROVENANCE_KEYS", "CacheWriter", "PriorWriter", "migrate", "write_attrs"]

#: Attributes that must match for views to share one prior group.
PROVENANCE_KEYS = ("model", "weights", "preprocess", "options", "outputs")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def write_attrs(kind: str, group, attrs: dict, where: Path) -> dict:
    """Stamp, validate and write an element's priorbake attributes; returns what was written."""
    stamped = stamp(kind, attrs)
    read_element(kind, stamped, where)
    group.attrs[ATTRS_KEY[kind]] = stamped
    return stamped


def migrate(path: str | Path) -> bool:
    """Upgrade a store written by an older priorbake, under its lock; True if it changed."""
    path = Path(path)
    with StoreLock(path):
        group = open_group(path, "r+", consolidated=False)
        changed = migrate_store(path, group)
        if changed:
            consolidate(path)
    return changed


def _fill(dtype: str):
    return False if dtype == "bool" else np.nan


class CacheWriter:
    """Opens (or creates) a store for writing, holding its lock.

    Args:
        path: the ``.zarr`` folder.
        scene: the scene, with views at the stored resolution (already scaled);
            None to update an existing store (see :meth:`open_existing`).
        scale: the resolution scale the views were scaled by, recorded so that a
            later run at another scale is refused instead of mixed in.
        force: replace a store made from another image set or scale.
    """

    def __init__(
        self, path: str | Path, scene: Scene | None, *, scale: float = 1.0, force: bool = False
    ):
        self.path = Path(path)
        self.scene = scene
        self.scale = float(scale)
        self.force = force
        self.lock = StoreLock(self.path)
        self.notes: list[str] = []
        self.group = None

    @classmethod
    def open_existing(cls, path: str | Path) -> CacheWriter:
        if not (Path(path) / "zarr.json").is_file():
            raise InputError(f"{path}: no cache there; run `priorbake run` first or check the path")
        return cls(path, None)

    # -- store ---------------------------------------------------------------

    def __enter__(self) -> CacheWriter:
        exists = (self.path / "zarr.json").is_file()
        if not exists and self.scene is None:
            raise InputError(f"{self.path}: no cache there; run `priorbake run` first")
        self.lock.acquire()
        try:
            if exists:
                self._open()
            else:
                self._create()
        except BaseException:
            self.lock.release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.lock.release()

    def _scene_attrs(self) -> dict:
        scene = self.scene
        return {
            "id": scene.id,
            "layout": scene.layout,
            "source": str(scene.root),
            "image_dir": str(scene.image_dir),
            "images_digest": scene.images_digest(),
            "num_views": len(scene.views),
            "scale": self.scale,
            "split": scene.split,
            "has_sparse": scene.has_sparse,
        }

    def _create(self) -> None:
        scene = self.scene
        if not scene.views:
            raise InputError(f"scene {scene.id}: no views to write")
        self.path.mkdir(parents=True, exist_ok=True)
        group = open_group(self.path, "a")
        now = _now()
        write_attrs(
            "root", group, {"scene": self._scene_attrs(), "created": now, "updated": now}, self.path
        )
        n = len(scene.views)
        cams = group.require_group("cameras")
        cams.attrs["names"] = [v.name for v in scene.views]
        sizes = np.array([v.size for v in scene.views], dtype=np.int32)
        K = np.stack([np.asarray(v.K, dtype=np.float64) for v in scene.views])
        cfw = np.stack([np.asarray(v.cam_from_world, dtype=np.float64) for v in scene.views])
        for name, data in (("sizes", sizes), ("K", K), ("cam_from_world", cfw)):
            arr = cams.create_array(
                name, shape=data.shape, dtype=data.dtype, chunks=data.shape, overwrite=True
            )
            arr[...] = data
        group.require_group("priors")
        self.group = group
        assert n == len(cams.attrs["names"])

    def _open(self) -> None:
        group = open_group(self.path, "r+", consolidated=False)
        migrate_store(self.path, group)  # under the lock; refuses versions it cannot read
        attrs = read_element("root", dict(group.attrs.get("priorbake", {})), self.path).attrs
        self.group = group
        if self.scene is not None:
            self._check_same_scene(attrs)
            if self.group is not group:  # replaced by --force
                return
        attrs["updated"] = _now()
        # Writing the root attributes drops the consolidated metadata, so a
        # reader never trusts metadata that this run may make stale.
        write_attrs("root", group, attrs, self.path)

    def _check_same_scene(self, attrs: dict) -> None:
        stored = attrs["scene"]
        names = list(self.group["cameras"].attrs["names"])
        mine = self._scene_attrs()
        problem = None
        if names != [v.name for v in self.scene.views]:
            problem = f"its {len(names)} views are not this scene's {len(self.scene.views)} views"
        elif stored["images_digest"] != mine["images_digest"]:
            problem = "the images changed since it was written"
        elif float(stored["scale"]) != self.scale:
            problem = f"it stores maps at --scale {stored['scale']}, not {self.scale}"
        if problem is None:
            return
        if not self.force:
            raise InputError(
                f"{self.path}: {problem}; pass --force to replace the cache, or another --cache-dir"
            )
        self.notes.append(f"replaced {self.path} ({problem})")
        for child in self.path.iterdir():
            if child.name == self.lock.path.name:
                continue
            shutil.rmtree(child) if child.is_dir() else child.unlink()
        self._create()

    @property
    def names(self) -> list[str]:
        return list(self.group["cameras"].attrs["names"])

    @property
    def sizes(self) -> np.ndarray:
        return np.asarray(self.group["cameras/sizes"][...])

    # -- priors --------------------------------------------------------------

    def prior(
        self,
        name: str,
        attrs: dict,
        *,
        has_depth: bool = True,
        has_confidence: bool = False,
        force: bool = False,
    ) -> PriorWriter:
        """Create the prior group ``name``, or reopen it to resume.

        ``attrs`` is the model's provenance plus ``kind``, ``depth``, ``normal``
        and ``confidence`` sections. Reopening a group written with other
        provenance (:data:`PROVENANCE_KEYS`) is refused unless ``force``, which
        starts the group over.
        """
        priors = self.group.require_group("priors")
        if name in priors:
            existing = dict(priors[name].attrs.get("priorbake_prior", {}))
            differs = [k for k in PROVENANCE_KEYS if existing.get(k) != attrs.get(k)]
            if not differs:
                return PriorWriter(self, priors[name])
            if not force:
                detail = _describe_difference(existing, attrs, differs[0])
                raise InputError(
                    f"{self.path}: prior '{name}' was written with other {', '.join(differs)} "
                    f"({detail}); pass --force to rebake it, or --name to keep both"
                )
            self.notes.append(
                f"rebaking prior '{name}' from scratch (--force; {', '.join(differs)} changed)"
            )
            del priors[name]
        return self._create_prior(priors, name, attrs, has_depth, has_confidence)

    def _create_prior(self, priors, name, attrs, has_depth, has_confidence) -> PriorWriter:
        sizes = self.sizes
        n = len(sizes)
        width, height = int(sizes[:, 0].max()), int(sizes[:, 1].max())
        arrays = ["normal", "alignment", "done"]
        if has_depth:
            arrays = ["depth", "depth_model", *arrays]
        if has_confidence:
            arrays += ["confidence", "confidence_raw"]
        arrays = sorted(arrays)
        now = _now()
        full = {
            **attrs,
            "arrays": arrays,
            "status": "partial",
            "failed": {},
            "created": now,
            "updated": now,
        }
        # Validated before anything is created.
        read_element("prior", stamp("prior", full), self.path / "priors" / name)
        group = priors.require_group(name)
        for array in arrays:
            dtype = ARRAY_DTYPES[array]
            if array == "normal":
                shape, chunks = (n, height, width, 3), (1, height, width, 3)
            elif array == "alignment":
                shape, chunks = (n, 3), (1, 3)
            elif array == "done":
                shape, chunks = (n,), (1,)
            else:
                shape, chunks = (n, height, width), (1, height, width)
            group.create_array(
                array,
                shape=shape,
                dtype=dtype,
                chunks=chunks,
                fill_value=_fill(dtype),
                compressors=compressors(dtype),
            )
        write_attrs("prior", group, full, self.path / "priors" / name)
        return PriorWriter(self, group)

    def finish(self) -> None:
        """Consolidate metadata so readers open the store with one read."""
        consolidate(self.path)


def _describe_difference(old: dict, new: dict, key: str) -> str:
    if key == "weights":

        def sha(w):
            return (w or {}).get("sha256", "none")[:12]

        return f"weights sha256 {sha(old.get(key))}… in the cache, {sha(new.get(key))}… now"
    return f"{key} {old.get(key)!r} in the cache, {new.get(key)!r} now"


class PriorWriter:
    """Writes the views of one prior group."""

    def __init__(self, cache: CacheWriter, group):
        self.cache = cache
        self.group = group
        self.name = group.basename
        self.sizes = cache.sizes
        self.names = cache.names
        self.arrays = set(group.attrs["priorbake_prior"]["arrays"])
        self._chunks = {name: ChunkWriter(group[name]) for name in self.arrays}

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs["priorbake_prior"])

    @property
    def done(self) -> np.ndarray:
        return read_flags(self.group["done"])

    def write_view(
        self,
        index: int,
        *,
        depth: np.ndarray | None = None,
        depth_model: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
        confidence_raw: np.ndarray | None = None,
        normal: np.ndarray | None = None,
        alignment: tuple[float, float, float] | np.ndarray | None = None,
        mark_done: bool = True,
    ) -> None:
        """Write one view's maps at its own size (h, w); they are NaN-padded to (H, W).

        Maps: depth, depth_model, confidence, confidence_raw (h, w); normal (h, w, 3);
        alignment (3,) = scale, shift, rmse. A map that is None is left as it is.
        """
        width, height = (int(s) for s in self.sizes[index])
        maps = {
            "depth": depth,
            "depth_model": depth_model,
            "confidence": confidence,
            "confidence_raw": confidence_raw,
            "normal": normal,
        }
        for key, data in maps.items():
            if data is None:
                continue
            if key not in self.arrays:
                raise InputError(
                    f"prior '{self.name}' has no '{key}' array (it has {sorted(self.arrays)})"
                )
            data = np.asarray(data)
            expected = (height, width, 3) if key == "normal" else (height, width)
            if data.shape != expected:
                raise ShapeError(
                    f"{key} of view {index} ({self.names[index]}): expected shape {expected}, got {data.shape}"
                )
            chunks = self._chunks[key]
            padded = np.full(
                chunks.chunk_shape if chunks.supported else self.group[key].shape[1:],
                np.nan,
                dtype=ARRAY_DTYPES[key],
            )
            padded[:height, :width] = data
            chunks.write(index, padded)
        if alignment is not None:
            self._chunks["alignment"].write(
                index, np.asarray(alignment, dtype=np.float64).reshape(1, 3)[0]
            )
        if mark_done:
            self._chunks["done"].write(index, np.ones((), dtype=bool))

    def mark_failed(self, index: int, reason: str) -> None:
        attrs = self.attrs
        failed = dict(attrs.get("failed", {}))
        failed[self.names[index]] = reason
        self.update_attrs({"failed": failed})

    def clear_failed(self, indices) -> None:
        attrs = self.attrs
        failed = dict(attrs.get("failed", {}))
        for i in indices:
            failed.pop(self.names[i], None)
        if failed != attrs.get("failed", {}):
            self.update_attrs({"failed": failed})

    def update_attrs(self, update: dict) -> None:
        attrs = {**self.attrs, **update, "updated": _now()}
        write_attrs("prior", self.group, attrs, self.cache.path / "priors" / self.name)

    def finish(self) -> str:
        """Mark the group complete when every view is done; returns the status."""
        status = "complete" if bool(self.done.all()) else "partial"
        self.update_attrs({"status": status})
        return status
