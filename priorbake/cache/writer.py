"""Writing a cache: cameras once, then prior groups view by view.

Every array is chunked one view per chunk, so a view is one chunk write and
an interrupted run loses at most the views in flight. ``done`` is written
last for a view, after its maps and its per-view state (``state/*``: the
alignment method, the failure reason and code, ...), so it is the record of
completion, and every summary attribute is derived from these arrays when a
run finishes: a resumed run ends with the attributes of an uninterrupted one.

Commits come last. A store is built under ``<store>/.staging`` and moved
into place with its root ``zarr.json`` last; a new prior group is built
there and renamed in once its arrays and attributes exist; a prior rebaked
by ``--force`` is baked there whole and swapped in when the run ends, so a
kill at any instant leaves the old state or the new. Leftovers (staging,
interrupted swaps, temporary chunk files) are cleaned, or rolled back, when
a store is next opened for writing, under its lock.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from priorbake.cache import remote
from priorbake.cache.integrity import camera_problems, complete_done_views, damaged_views
from priorbake.cache.layout import ARRAY_DTYPES
from priorbake.cache.lock import StoreLock
from priorbake.cache.remote import Location
from priorbake.cache.store import (
    ChunkReader,
    ChunkWriter,
    compressors,
    consolidate,
    create_array,
    open_group,
    read_flags,
)
from priorbake.cache.versions import ATTRS_KEY, migrate_store, read_element, stamp
from priorbake.errors import InputError, ShapeError
from priorbake.scene.types import Scene

__all__ = [
    "FAILURE_CODES",
    "PROVENANCE_KEYS",
    "STAGING",
    "CacheWriter",
    "PriorStore",
    "PriorWriter",
    "create_prior_arrays",
    "migrate",
    "new_prior_attrs",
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
_STATE: dict[str, tuple[Any, Any]] = {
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
    now = _now()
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
        create_array(group, array, shape=shape, dtype=dtype, chunks=chunks,
                     fill_value=_fill(dtype), compressors=compressors(dtype), overwrite=overwrite)  # fmt: skip
    state = group.require_group("state")
    for key in ("failure", "failure_code"):  # present from the start, as in any rerun
        state_dtype, fill = _STATE[key]
        create_array(state, key, shape=(n,), dtype=state_dtype, chunks=(1,), fill_value=fill,
                     compressors=None if state_dtype is str else compressors(state_dtype),
                     overwrite=overwrite)  # fmt: skip


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _fill(dtype: str):
    kind = np.dtype(dtype).kind
    return False if kind == "b" else np.nan if kind in "fc" else 0


def write_attrs(kind: str, group, attrs: dict, where: Location) -> dict:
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


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _drop_empty(*folders: Path) -> None:
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()


def _clean_leftovers(path: Path) -> None:
    """Roll back interrupted swaps, drop staging and temporary files (the lock is held)."""
    staging = path / STAGING
    trash = staging / "trash"
    if (trash / "zarr.json").exists() and not (path / "zarr.json").exists():
        # A store replacement stopped before its commit: the old store comes back.
        for entry in ("cameras", "priors"):
            if (trash / entry).exists():
                _remove(path / entry)
                os.rename(trash / entry, path / entry)
        os.rename(trash / "zarr.json", path / "zarr.json")
    if (trash / "priors").is_dir():
        for old in (trash / "priors").iterdir():
            if not (path / "priors" / old.name).exists():
                os.rename(old, path / "priors" / old.name)  # a --force swap stopped half way
    _remove(staging)
    if not (path / "zarr.json").exists():
        # Never committed: whatever is there is an interrupted creation.
        for child in path.iterdir():
            if child.name != StoreLock(path).path.name:
                _remove(child)
        return
    for folder, _, files in os.walk(path):
        for name in files:
            if name.endswith(".partial") or (name.startswith(".") and name.endswith(".tmp")):
                os.unlink(os.path.join(folder, name))


def _leaf_differences(old, new, prefix: str) -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            out += _leaf_differences(old.get(key), new.get(key), f"{prefix}.{key}")
        return out
    return [] if old == new else [f"{prefix} {old!r} in the cache, {new!r} now"]


def _describe_difference(old: dict, new: dict, keys: list[str]) -> str:
    parts = []
    for key in keys:
        if key == "weights":

            def sha(w):
                return (w or {}).get("sha256", "none")[:12]

            parts.append(
                f"weights sha256 {sha(old.get(key))}… in the cache, {sha(new.get(key))}… now"
            )
        else:
            parts += _leaf_differences(old.get(key), new.get(key), key)
    return "; ".join(parts)


class CacheWriter:
    """Opens (or creates) a store for writing, holding its lock.

    Args:
        path: the ``.zarr`` folder.
        scene: the scene, with views at the stored resolution (already scaled);
            None to update an existing store (see :meth:`open_existing`).
        scale: the resolution scale the views were scaled by, recorded so that a
            later run at another scale is refused instead of mixed in.
        force: replace a store made from another image set or scale.
        scene_attrs: extra ``scene`` attributes to record (input digests).
    """

    def __init__(
        self,
        path: str | Path,
        scene: Scene | None,
        *,
        scale: float = 1.0,
        force: bool = False,
        scene_attrs: dict | None = None,
    ):
        self.path = Path(path)
        self.scene = scene
        self.scale = float(scale)
        self.force = force
        self.extra_scene_attrs = dict(scene_attrs or {})
        self.lock = StoreLock(self.path)
        self.notes: list[str] = []
        self.group: Any = None
        self.root_attrs: dict = {}
        self._writing = False

    @classmethod
    def open_existing(cls, path: str | Path) -> CacheWriter:
        if not (Path(path) / "zarr.json").is_file():
            raise InputError(f"{path}: no cache there; run `priorbake run` first or check the path")
        return cls(path, None)

    # -- store ---------------------------------------------------------------

    def __enter__(self) -> CacheWriter:
        if not (self.path / "zarr.json").is_file() and self.scene is None:
            raise InputError(f"{self.path}: no cache there; run `priorbake run` first")
        self.lock.acquire()
        try:
            _clean_leftovers(self.path)
            if (self.path / "zarr.json").is_file():
                self._open()
            else:
                self._create(replace=False)
        except BaseException:
            self.lock.release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            # Nothing staged survives a run that stopped (a rerun stages again).
            with contextlib.suppress(OSError):
                _remove(self.path / STAGING)
        self.lock.release()

    def _scene_attrs(self) -> dict:
        return scene_attrs(self._scene, self.scale, self.extra_scene_attrs)

    def _create(self, *, replace: bool) -> None:
        """Build the store in staging, then move it in with the root ``zarr.json`` last."""
        scene = self._scene
        if not scene.views:
            raise InputError(f"scene {scene.id}: no views to write")
        staging = self.path / STAGING / "store"
        _remove(staging)
        staging.mkdir(parents=True)
        group = open_group(staging, "w")
        now = _now()
        attrs = {"scene": self._scene_attrs(), "created": now, "updated": now}
        self.root_attrs = write_attrs("root", group, attrs, self.path)
        self._write_cameras(group.require_group("cameras"))
        group.require_group("priors")
        if replace:
            trash = self.path / STAGING / "trash"
            trash.mkdir(parents=True, exist_ok=True)
            for entry in ("zarr.json", "cameras", "priors"):  # zarr.json first: uncommitted
                if (self.path / entry).exists():
                    os.rename(self.path / entry, trash / entry)
        for entry in ("cameras", "priors", "zarr.json"):  # zarr.json last: the commit
            os.replace(staging / entry, self.path / entry)
        _remove(self.path / STAGING)
        self.group = open_group(self.path, "r+", consolidated=False)
        self._writing = True

    @property
    def _scene(self) -> Scene:
        if self.scene is None:
            raise InputError(f"{self.path}: no scene to write (the store was opened to update it)")
        return self.scene

    def _write_cameras(self, cams) -> None:
        scene = self._scene
        cams.attrs["names"] = [v.name for v in scene.views]
        sizes = np.array([v.size for v in scene.views], dtype=np.int32)
        K = np.stack([np.asarray(v.K, dtype=np.float64) for v in scene.views])
        cfw = np.stack([np.asarray(v.cam_from_world, dtype=np.float64) for v in scene.views])
        for name, data in (("sizes", sizes), ("K", K), ("cam_from_world", cfw)):
            array = create_array(
                cams, name, shape=data.shape, dtype=data.dtype, chunks=data.shape, overwrite=True
            )
            array[...] = data

    def _open(self) -> None:
        group = open_group(self.path, "r+", consolidated=False)
        migrate_store(self.path, group)  # under the lock; refuses versions it cannot read
        attrs = read_element("root", dict(group.attrs.get("priorbake", {})), self.path).attrs
        if "cameras" not in group or "priors" not in group:
            raise InputError(
                f"{self.path}: the store has no {'cameras' if 'cameras' not in group else 'priors'} "
                f"group: it is damaged; rebake with --force or delete it"
            )
        self.group = group
        self.root_attrs = attrs
        if self.scene is not None:
            self._check_same_scene(attrs)
        problems = camera_problems(group["cameras"])
        if problems and self.scene is None:
            raise InputError(
                f"{problems[0]}; rerun `priorbake run` on the scene to write the cameras again"
            )
        if problems:
            # The scene matched the store's digests: its cameras are the ones recorded.
            self.begin_write()
            self._write_cameras(group.require_group("cameras"))
            self.notes.append(f"wrote the cameras again ({'; '.join(problems)})")

    def begin_write(self) -> None:
        """Called before the first change: stamps ``updated``, which drops the consolidated
        metadata, so a reader never trusts metadata that this run may make stale. A run
        that is refused before it writes leaves the store as it was."""
        if self._writing:
            return
        attrs = dict(self.group.attrs["priorbake"])
        attrs["updated"] = _now()
        # Digests a store written before they were recorded gains now.
        attrs["scene"] = {**self.extra_scene_attrs, **attrs["scene"]}
        self.root_attrs = write_attrs("root", self.group, attrs, self.path)
        self._writing = True

    def _check_same_scene(self, attrs: dict) -> None:
        stored = attrs["scene"]
        names = list(self.group["cameras"].attrs["names"])
        mine = self._scene_attrs()
        problem = None
        if names != [v.name for v in self._scene.views]:
            problem = f"its {len(names)} views are not this scene's {len(self._scene.views)} views"
        elif float(stored["scale"]) != self.scale:
            problem = (
                f"it stores maps at --scale {stored['scale']}, not {self.scale}, and the cameras "
                f"of every prior in it are at that scale"
            )
        elif stored["images_digest"] != mine["images_digest"]:
            problem = "the images changed since it was written"
        else:
            for key, what in (
                ("poses_digest", "the camera poses"),
                ("sparse_digest", "the sparse model"),
            ):
                if key in stored and key in mine and stored[key] != mine[key]:
                    problem = f"{what} changed since it was written"
                    break
        if problem is None:
            return
        priors = sorted(self.group["priors"].group_keys())
        drop = f"drop its priors {', '.join(priors)}" if priors else "replace it"
        if not self.force:
            raise InputError(
                f"{self.path}: {problem}; --force would {drop}; or pass another --cache-dir"
            )
        self.notes.append(
            f"replaced {self.path} ({problem}; dropped: {', '.join(priors) or 'none'})"
        )
        self._create(replace=True)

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
        bakes a new group in staging and swaps it in at :meth:`PriorWriter.finish`;
        until then the old group stays as it was.
        """
        priors = self.group["priors"]
        if name in priors:
            existing = dict(priors[name].attrs.get("priorbake_prior", {}))
            differs = [k for k in PROVENANCE_KEYS if existing.get(k) != attrs.get(k)]
            if not differs:
                where = self.path / "priors" / name
                version = read_element(
                    "prior", existing, where, default_version=self.root_attrs["version"]
                ).version
                if version < (1, 1):  # before the writer restamps it 1.1
                    self.begin_write()
                    complete_done_views(priors[name])
                return PriorWriter(self, priors[name])
            if not force:
                detail = _describe_difference(existing, attrs, differs)
                raise InputError(
                    f"{self.path}: prior '{name}' was written with other {', '.join(differs)} "
                    f"({detail}); pass --force to rebake it, or --name to keep both"
                )
            self.notes.append(
                f"rebaking prior '{name}' from scratch (--force; {', '.join(differs)} changed)"
            )
            return self._create_prior(name, attrs, has_depth, has_confidence, staged=True)
        return self._create_prior(name, attrs, has_depth, has_confidence, staged=False)

    def _create_prior(self, name, attrs, has_depth, has_confidence, *, staged) -> PriorWriter:
        full = new_prior_attrs(attrs, prior_array_names(has_depth, has_confidence))
        where = self.path / "priors" / name
        read_element("prior", stamp("prior", full), where)  # refused before anything is made
        self.begin_write()
        staging = self.path / STAGING / "priors" / name
        _remove(staging)
        staging.mkdir(parents=True)
        group = open_group(staging, "w")
        create_prior_arrays(group, full["arrays"], self.sizes)
        write_attrs("prior", group, full, where)
        if staged:
            return PriorWriter(self, group, staged=staging)
        os.rename(staging, where)  # the group appears whole
        _drop_empty(staging.parent, staging.parent.parent)
        return PriorWriter(self, self.group["priors"][name])

    def commit_prior(self, name: str, staging: Path):
        """Swap a staged prior group in for the one of the same name; returns the new group.

        Where the kernel can exchange two paths atomically (Linux renameat2),
        readers see the old group or the new one at every instant; elsewhere
        the old group is moved aside first, and an interrupted swap is rolled
        back when the store is next opened for writing.
        """
        where = self.path / "priors" / name
        trash = self.path / STAGING / "trash" / "priors"
        if where.exists() and _exchange(staging, where):
            _remove(staging)  # now the old group
            _drop_empty(staging.parent, staging.parent.parent)
            return self.group["priors"][name]
        trash.mkdir(parents=True, exist_ok=True)
        if where.exists():
            os.rename(where, trash / name)
        os.rename(staging, where)
        _remove(trash / name)
        _drop_empty(trash, trash.parent, staging.parent, staging.parent.parent)
        return self.group["priors"][name]

    def finish(self) -> None:
        """Consolidate metadata so readers open the store with one read."""
        consolidate(self.path)


class PriorStore(Protocol):
    """What :class:`PriorWriter` uses of its store: a :class:`CacheWriter`, or what
    :mod:`priorbake.cache.shared` knows of a store that work units share."""

    @property
    def path(self) -> Location: ...

    @property
    def names(self) -> list[str]: ...

    @property
    def sizes(self) -> np.ndarray: ...

    def begin_write(self) -> None: ...


class PriorWriter:
    """Writes the views of one prior group, and their per-view state."""

    def __init__(self, cache: PriorStore, group, *, staged: Path | None = None):
        self.cache = cache
        self.group = group
        self.name = group.basename or Path(str(staged)).name
        self.staged = staged
        self.sizes = cache.sizes
        self.names = cache.names
        self.arrays = set(group.attrs["priorbake_prior"]["arrays"])
        self._chunks = {name: ChunkWriter(group[name]) for name in self.arrays}
        self._state: dict = {}
        self._state_writers: dict = {}
        self._state_rows: dict = {}

    @property
    def where(self) -> Location:
        return remote.join(self.cache.path, "priors", self.name)

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs["priorbake_prior"])

    @property
    def done(self) -> np.ndarray:
        return read_flags(self.group["done"])

    # -- per-view state --------------------------------------------------------

    def _state_array(self, key: str, value=None):
        array = self._state.get(key)
        if array is not None:
            return array
        state = self.group.require_group("state")
        if key in state:
            # The config is not stored with the array: a reopened one must write every
            # chunk too, or a rerun leaves a different set of files than the first run.
            array = state[key].with_config({"write_empty_chunks": True})
        elif value is None:
            return None
        else:
            dtype, fill = _STATE.get(key) or (
                (str, "")
                if isinstance(value, str)
                else ("bool", False)
                if isinstance(value, (bool, np.bool_))
                else ("float64", np.nan)
            )
            self.cache.begin_write()
            n = len(self.names)
            array = create_array(
                state,
                key,
                shape=(n,),
                dtype=dtype,
                chunks=(1,),
                fill_value=fill,
                compressors=None if dtype is str else compressors(str(np.dtype(dtype))),
            )
        self._state[key] = array
        return array

    def write_state(self, index: int, state: dict) -> None:
        """Per-view state values (str, bool or number) into ``state/<key>`` arrays of shape (N,)."""
        for key, value in state.items():
            if isinstance(value, np.ndarray) and value.ndim >= 1:
                rows = self._state_rows.get(key)
                if rows is None:
                    rows = self._state_rows[key] = self.rows(key, value.shape, str(value.dtype))
                rows.write(index, value)
                continue
            array = self._state_array(key, value)
            if array.dtype.kind in "TUO":
                array[index] = str(value)
                continue
            writer = self._state_writers.get(key)
            if writer is None:
                writer = self._state_writers[key] = ChunkWriter(array)
            writer.write(index, np.asarray(value))

    def read_state(self, key: str) -> np.ndarray | None:
        """``state/<key>`` for every view (N,), or None when no view has it."""
        array = self._state_array(key)
        if array is None:
            return None
        if array.dtype.kind in "TUO":
            return np.asarray(array[...], dtype=object)
        return np.asarray(array[...])

    def rows(self, key: str, shape: tuple[int, ...], dtype: str) -> _Rows:
        """A per-view state array ``state/<key>`` of shape (N, *shape), one chunk per view."""
        state = self.group.require_group("state")
        if key not in state:
            self.cache.begin_write()
            n = len(self.names)
            create_array(
                state,
                key,
                shape=(n, *shape),
                dtype=dtype,
                chunks=(1, *shape),
                fill_value=_fill(dtype),
                compressors=compressors(dtype),
            )
        return _Rows(state[key])

    def read_rows(self, key: str) -> np.ndarray | None:
        """A per-view state array of rows (N, ...) as stored, or None when there is none."""
        state = self.group.require_group("state")
        if key not in state:
            return None
        reader = ChunkReader(state[key], self.names)
        return np.stack([reader.read(i) for i in range(len(self.names))])

    def read_map(self, key: str, index: int) -> np.ndarray:
        """A written map of view ``index`` at its own size, in the stored dtype."""
        width, height = (int(s) for s in self.sizes[index])
        return ChunkReader(self.group[key]).read(index)[:height, :width]

    # -- views -------------------------------------------------------------------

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
        alignment_method: int | None = None,
        state: dict | None = None,
        mark_done: bool = True,
    ) -> None:
        """Write one view's maps at its own size (h, w); they are NaN-padded to (H, W).

        Maps: depth, depth_model, confidence, confidence_raw (h, w); normal (h, w, 3);
        alignment (3,) = scale, shift, rmse; alignment_method a uint8 code
        (bake.align.METHOD_CODES; ignored by groups written before it existed).
        A map that is None is left as it is. ``state`` holds per-view values
        (``{"method": "sparse"}``), written before ``done``; a view marked done has
        its failure cleared.
        """
        width, height = (int(s) for s in self.sizes[index])
        maps = {
            "depth": depth,
            "depth_model": depth_model,
            "confidence": confidence,
            "confidence_raw": confidence_raw,
            "normal": normal,
        }
        checked = {}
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
            checked[key] = data
        self.cache.begin_write()
        for key, data in checked.items():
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
        if alignment_method is not None and "alignment_method" in self.arrays:
            self._chunks["alignment_method"].write(index, np.asarray(alignment_method, np.uint8))
        state = dict(state or {})
        if mark_done and self._state_array("failure") is not None:
            state.setdefault("failure", "")
            state.setdefault("failure_code", FAILURE_CODES["none"])
        if state:
            self.write_state(index, state)
        if mark_done:
            # Every chunk of a done view exists (a map not given is written as
            # its fill value), so that a missing chunk is known to be damage.
            given = set(checked)
            given |= {"alignment"} if alignment is not None else set()
            given |= {"alignment_method"} if alignment_method is not None else set()
            for key, chunks in self._chunks.items():
                if key != "done" and key not in given and chunks.supported:
                    if not chunks.path(index).exists():
                        chunks.write(index, np.full(chunks.chunk_shape, chunks.fill, chunks.dtype))
            self._chunks["done"].write(index, np.ones((), dtype=bool))

    def mark_failed(self, index: int, reason: str, code: str = "prediction") -> None:
        """Record why view ``index`` has no maps; it is not done (and is retried by a rerun)."""
        self.cache.begin_write()
        self._chunks["done"].write(index, np.zeros((), dtype=bool))
        self.write_state(index, {"failure": reason, "failure_code": FAILURE_CODES[code]})

    def repair_damaged(self) -> list[str]:
        """Mark the written views whose chunks fail their checksum as not done (to be baked
        again); returns their names."""
        version = read_element("prior", self.attrs, self.where).version
        damaged = damaged_views(
            self.group, self.names, decode=False, complete_views=version >= (1, 1)
        )
        for i, problems in sorted(damaged.items()):
            self.mark_failed(i, problems[0], "damaged")
        return [self.names[i] for i in sorted(damaged)]

    def failed(self) -> dict[str, str]:
        """``{view name: reason}`` of the views not done that have a failure recorded."""
        reasons = self.read_state("failure")
        if reasons is None:
            return {}
        done = self.done
        return {self.names[i]: str(r) for i, r in enumerate(reasons) if r and not done[i]}

    def update_attrs(self, update: dict) -> None:
        self.cache.begin_write()
        attrs = {**self.attrs, **update, "updated": _now()}
        write_attrs("prior", self.group, attrs, self.where)

    def finish(self, *, commit: bool = True) -> str:
        """Derive ``status`` and ``failed`` from the arrays and commit a staged group
        (unless not ``commit``: a run that stopped). Returns the status."""
        status = "complete" if bool(self.done.all()) else "partial"
        self.update_attrs({"status": status, "failed": self.failed()})
        if commit and self.staged is not None:
            # Only a CacheWriter stages a group: units of a shared store write in place.
            assert isinstance(self.cache, CacheWriter), (
                "a staged prior group without its CacheWriter"
            )
            self.group = self.cache.commit_prior(self.name, self.staged)
            self._chunks = {name: ChunkWriter(self.group[name]) for name in self.arrays}
            self._state, self._state_writers, self._state_rows = {}, {}, {}
            self.staged = None
        return status


class _Rows:
    """One row per view of a state array, read and written whole."""

    def __init__(self, array):
        self.array = array
        self._writer = ChunkWriter(array)
        self._reader = ChunkReader(array)

    def write(self, index: int, data: np.ndarray) -> None:
        self._writer.write(index, data)

    def read(self, index: int) -> np.ndarray:
        return self._reader.read(index)

    def clear(self, index: int) -> None:
        self._writer.delete(index)
