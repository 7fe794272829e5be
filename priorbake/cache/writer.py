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
from pathlib import Path
from typing import Any

import numpy as np

from priorbake.cache.groups import (
    PROVENANCE_KEYS,
    STAGING,
    create_prior_arrays,
    new_prior_attrs,
    now_utc,
    prior_array_names,
    scene_attrs,
    write_attrs,
)
from priorbake.cache.integrity import camera_problems, complete_done_views
from priorbake.cache.lock import StoreLock
from priorbake.cache.prior_writer import PriorWriter
from priorbake.cache.store import (
    consolidate,
    create_array,
    open_group,
    settle_io,
)
from priorbake.cache.versions import migrate_store, read_element, stamp
from priorbake.errors import InputError
from priorbake.scene.types import Scene

__all__ = ["CacheWriter", "migrate"]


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
    return [] if old == new else [f"{prefix} {_shown(old)} in the cache, {_shown(new)} now"]


def _shown(value) -> str:
    # 12 significant digits: a derived 0.15000000000000002 reads as the 0.15 it came from.
    return f"{value:.12g}" if isinstance(value, float) else repr(value)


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
        #: The images digest to record when the image files changed in place (see _same_image_set).
        self._images_digest: str | None = None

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
            self._unlock(stopped=True, drop_staging=False)  # the next run cleans up
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # Nothing staged survives a run that stopped (a rerun stages again).
        self._unlock(stopped=exc_type is not None, drop_staging=True)

    def _unlock(self, *, stopped: bool, drop_staging: bool) -> None:
        if stopped:
            # zarr writes an array's chunks and metadata concurrently: the other
            # writes of a call that failed land first, under the lock.
            settle_io()
            if drop_staging:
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
        now = now_utc()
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
        attrs["updated"] = now_utc()
        # Digests a store written before they were recorded gains now.
        attrs["scene"] = {**self.extra_scene_attrs, **attrs["scene"]}
        if self._images_digest is not None:
            attrs["scene"]["images_digest"] = self._images_digest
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
        elif stored["images_digest"] != mine["images_digest"] and not self._same_image_set():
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

    def _same_image_set(self) -> bool:
        """The same views at the same image sizes, whose files changed in place (a truncated
        image fixed, a re-encoded one): each prior's ``state/image_sha256`` finds those
        views and the bake does them again, so the store is not refused, and its
        ``images_digest`` is brought up to date when this run first writes."""
        stored = np.asarray(self.group["cameras/sizes"][...])
        mine = np.array([v.size for v in self._scene.views], dtype=stored.dtype)
        if stored.shape != mine.shape or not np.array_equal(stored, mine):
            return False
        self._images_digest = self._scene_attrs()["images_digest"]
        return True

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
        name_option: str = "--name",
    ) -> PriorWriter:
        """Create the prior group ``name``, or reopen it to resume.

        ``name_option``: the command's option that names the group, for the refusal.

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
                    f"({detail}); pass --force to rebake it, or {name_option} to keep both"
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
