"""Many writers, one store: work units of one prior written at once by different processes.

The rules that make it safe:

* The store, its cameras and the prior group are created once, by whichever
  unit gets there first, under the store's writer lock (the kernel lock of
  :mod:`priorbake.cache.lock`, held only for that moment); creation is
  idempotent, so the others find them made and only check that they are the
  same scene and the same provenance.
* A unit writes only its own views' chunks (and ``done`` last, per view) and
  one record of its own, ``priors/<prior>/units/<unit>.json``, whole; it never
  writes shared metadata (no attribute of the store or the group).
* Each unit runs under its own kernel lock
  (``priors/<prior>/units/<unit>.lock``, not blocking), so two runs of the same
  unit exclude each other and different units do not.
* :func:`finish_prior`, run once after the last unit (or by
  ``priorbake status --finish``), derives the group's summary attributes
  from the ``done`` array and the unit records and consolidates the metadata.

A remote store (``s3://``) has no file locks: there only a scene's first
unit creates the store and the group (the others wait for them), and the
executors hand every unit to exactly one worker.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from priorbake.cache import remote
from priorbake.cache.groups import (
    PROVENANCE_KEYS,
    create_prior_arrays,
    new_prior_attrs,
    prior_array_names,
    scene_attrs,
    write_attrs,
)
from priorbake.cache.layout import UNITS_DIR
from priorbake.cache.lock import StoreLock
from priorbake.cache.prior_writer import PriorWriter
from priorbake.cache.store import consolidate, create_array, open_group, read_flags
from priorbake.cache.versions import read_element, stamp
from priorbake.cache.writer import CacheWriter
from priorbake.errors import CacheLockedError, InputError
from priorbake.scene.types import Scene

__all__ = ["SharedStore", "finish_prior", "read_unit_records"]

#: How long a unit waits for the store's lock while another process creates or finishes it.
LOCK_WAIT_S = 120.0
#: How long a unit of a remote store waits for the scene's first unit to create it.
REMOTE_WAIT_S = 3600.0


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _safe(key: str) -> str:
    return key.replace("/", "__").replace(":", "--")


@contextmanager
def _creation_lock(location):
    """The store's writer lock (:class:`StoreLock`), waited for: creating and finishing are short.

    The serial bake holds the same lock for its whole run, so it and the
    creation or finishing of a bake over units exclude each other (units
    already running are not stopped by a serial bake; do not mix the two).
    """
    if remote.is_remote(location):
        yield
        return
    lock = StoreLock(Path(location))
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            lock.acquire()
            break
        except CacheLockedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    try:
        yield
    finally:
        lock.release()


def _state_arrays(prior: PriorWriter, rows: dict | None = None) -> None:
    """The per-view state arrays every written view fills, made with the group: units
    must not race to create them. ``rows``: more state arrays of rows, key -> (shape, dtype)."""
    prior._state_array("method", "")
    prior._state_array("normal_source", "")
    prior.rows("image_sha256", (32,), "uint8")
    for key, (shape, dtype) in sorted((rows or {}).items()):
        prior.rows(key, tuple(shape), dtype)


def _made(priors, name: str) -> bool:
    return name in priors and "priorbake_prior" in priors[name].attrs


class _StoreInfo:
    """What :class:`PriorWriter` needs of its store."""

    def __init__(self, location: remote.Location, group: Any):
        self.path = location if remote.is_remote(location) else Path(location)
        self.group = group
        self.names: list[str] = list(group["cameras"].attrs["names"])
        self.sizes = np.asarray(group["cameras/sizes"][...])
        self.root_attrs: dict = dict(group.attrs.get("priorbake", {}))

    def begin_write(self) -> None:
        """Units stamp nothing shared (the finishing step stamps ``updated``)."""


class SharedStore:
    """A store that work units write into at once.

    Args:
        location: the ``.zarr`` folder or URL.
        scene: the scene, with views at the stored resolution (already scaled).
        scale: the resolution scale, recorded as :class:`CacheWriter` does.
        creator: may create the store and the group. A remote store has no lock
            to create it under, so there only the scene's first unit creates
            them and the others wait until they are made (units run in plan
            order, so that unit never waits on them).
    """

    def __init__(
        self,
        location: str | Path,
        scene: Scene,
        *,
        scale: float = 1.0,
        creator: bool = True,
        scene_attrs: dict | None = None,
    ):
        self.location = str(location)
        self.scene = scene
        self.scale = float(scale)
        self.extra_scene_attrs = dict(scene_attrs or {})
        self.creator = creator or not remote.is_remote(self.location)
        self.info: _StoreInfo | None = None

    def _wait_for(self, made, what: str) -> None:
        deadline = time.monotonic() + REMOTE_WAIT_S
        while not made():
            if time.monotonic() > deadline:
                raise InputError(
                    f"{self.location}: waited {REMOTE_WAIT_S / 60:.0f} min for the scene's first "
                    f"unit to create {what}; run that unit (or the whole bake) first"
                )
            time.sleep(1.0)

    def _opened(self) -> _StoreInfo:
        """The open store's information (:meth:`open` reads it)."""
        if self.info is None:
            raise RuntimeError(f"{self.location}: the shared store is not open; call open() first")
        return self.info

    def _scene_attrs(self) -> dict:
        return scene_attrs(self.scene, self.scale, self.extra_scene_attrs)

    def _cache_writer(self) -> CacheWriter:
        """The serial writer, entered (its lock taken) when it is free: a local store and its
        prior groups are created by the same code as a serial bake's, in staging."""
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            writer = CacheWriter(
                self.location, self.scene, scale=self.scale, scene_attrs=self.extra_scene_attrs
            )
            try:
                return writer.__enter__()
            except CacheLockedError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def _exists(self) -> bool:
        """Whether the store is made: its root attributes, written last, are there."""
        if not remote.exists(remote.join(self.location, "zarr.json")):
            return False
        return "priorbake" in open_group(self.location, "r", consolidated=False).attrs

    def open(self) -> SharedStore:
        """Create the store if it is not there (once, under the creation lock), else check it."""
        if not self._exists():
            if not self.creator:
                # Only wait: creating it again would rewrite the cameras under the
                # first unit while it reads them.
                self._wait_for(self._exists, "the store")
            elif not remote.is_remote(self.location):
                self._cache_writer().__exit__(None, None, None)
            else:
                self._create()
        group = open_group(self.location, "r+", consolidated=False)
        attrs = read_element("root", dict(group.attrs.get("priorbake", {})), self.location).attrs
        self.info = _StoreInfo(self.location, group)
        self._check_same_scene(attrs)
        return self

    def _create(self) -> None:
        scene = self.scene
        if not scene.views:
            raise InputError(f"scene {scene.id}: no views to write")
        if not remote.is_remote(self.location):
            Path(self.location).mkdir(parents=True, exist_ok=True)
        group = open_group(self.location, "a")
        now = _now()
        root = {"scene": self._scene_attrs(), "created": now, "updated": now}
        read_element("root", stamp("root", root), self.location)  # validated before writing
        cams = group.require_group("cameras")
        cams.attrs["names"] = [v.name for v in scene.views]
        sizes = np.array([v.size for v in scene.views], dtype=np.int32)
        K = np.stack([np.asarray(v.K, dtype=np.float64) for v in scene.views])
        cfw = np.stack([np.asarray(v.cam_from_world, dtype=np.float64) for v in scene.views])
        for name, data in (("sizes", sizes), ("K", K), ("cam_from_world", cfw)):
            arr = create_array(
                cams, name, shape=data.shape, dtype=data.dtype, chunks=data.shape, overwrite=True
            )
            arr[...] = data
        group.require_group("priors")
        # The root attributes last: a store is there (zarr.json with the stamp)
        # only once its cameras are.
        write_attrs("root", group, root, self.location)

    def _check_same_scene(self, attrs: dict) -> None:
        stored = attrs["scene"]
        info = self._opened()
        problem = None
        if info.names != [v.name for v in self.scene.views]:
            problem = (
                f"its {len(info.names)} views are not this scene's {len(self.scene.views)} views"
            )
        elif float(stored["scale"]) != self.scale:
            problem = f"it stores maps at --scale {stored['scale']}, not {self.scale}"
        elif stored["images_digest"] != self.scene.images_digest():
            # Units cannot tell which views' images changed (each prior's per-view digests
            # are compared by a serial bake, under the store's lock), so they leave it to one.
            raise InputError(
                f"{self.location}: the images changed since it was written; bake this scene "
                f"serially once (`priorbake run --scene {self.scene.id} ...` without --shard or "
                f"--executor), which bakes again the views whose images changed, then rerun"
            )
        if problem is not None:
            raise InputError(
                f"{self.location}: {problem}; rebake it serially with --force, or use another --cache-dir"
            )

    def prior(
        self,
        name: str,
        attrs: dict,
        *,
        has_depth: bool = True,
        has_confidence: bool = False,
        rows: dict | None = None,
    ) -> PriorWriter:
        """The prior group ``name``, created (once, under the creation lock) if absent.

        ``rows``: state arrays of rows made with the group, key -> (row shape, dtype).
        """
        if self.info is None:
            self.open()
        priors = self._opened().group["priors"]
        # A group is made only once its attributes are written (they come last),
        # so one without them is still being created: wait for the creator.
        if not _made(priors, name) and not self.creator:
            self._wait_for(
                lambda: _made(open_group(self.location, "r", consolidated=False)["priors"], name),
                f"prior '{name}'",
            )
            self.open()
            priors = self._opened().group["priors"]
        if not _made(priors, name):
            if remote.is_remote(self.location):
                group = open_group(self.location, "r+", consolidated=False)
                self._create_prior(group["priors"], name, attrs, has_depth, has_confidence, rows)
            else:
                writer = self._cache_writer()
                try:
                    if not _made(writer.group["priors"], name):
                        made = writer.prior(
                            name, attrs, has_depth=has_depth, has_confidence=has_confidence
                        )
                        _state_arrays(made, rows)
                finally:
                    writer.__exit__(None, None, None)
            self.open()
            priors = self._opened().group["priors"]
        existing = dict(priors[name].attrs.get("priorbake_prior", {}))
        differs = [k for k in PROVENANCE_KEYS if existing.get(k) != attrs.get(k)]
        if differs:
            raise InputError(
                f"{self.location}: prior '{name}' was written with other {', '.join(differs)}; "
                f"rebake it serially with --force, or pass --name to keep both"
            )
        return PriorWriter(self._opened(), priors[name])

    def _create_prior(self, priors, name, attrs, has_depth, has_confidence, rows) -> None:
        full = new_prior_attrs(attrs, prior_array_names(has_depth, has_confidence))
        where = remote.join(self.location, "priors", name)
        read_element("prior", stamp("prior", full), where)  # validated before anything is made
        group = priors.require_group(name)
        # overwrite: what a creator that died part way left
        create_prior_arrays(group, full["arrays"], self._opened().sizes, overwrite=True)
        group.require_group("state")
        write_attrs("prior", group, full, where)
        root = open_group(self.location, "r+", consolidated=False)
        _state_arrays(PriorWriter(_StoreInfo(self.location, root), group), rows)

    @contextmanager
    def unit_lock(self, prior: str, unit: str):
        """Exclusive, non-blocking: a second run of ``unit`` raises :class:`CacheLockedError`."""
        if remote.is_remote(self.location):
            yield
            return
        folder = Path(self.location) / "priors" / prior / UNITS_DIR
        lock = StoreLock(folder, f"{_safe(unit)}.lock")
        try:
            lock.acquire()
        except CacheLockedError:
            try:
                holder = json.loads(lock.path.read_text())
                who = f"pid {holder['pid']} on {holder['host']}"
            except (OSError, ValueError, KeyError, TypeError):
                who = "pid unknown"
            raise CacheLockedError(
                f"unit {unit} is being baked by another running priorbake ({who}; {lock.path}); "
                f"wait for it to finish"
            ) from None
        try:
            yield
        finally:
            lock.release()

    def has_record(self, prior: str, unit: str) -> bool:
        where = remote.join(self.location, "priors", prior, UNITS_DIR, f"{_safe(unit)}.json")
        return remote.read_text(where) is not None

    def write_record(self, prior: str, unit: str, record: dict) -> None:
        """The unit's own record (no time stamps: a unit run twice writes the same bytes)."""
        text = json.dumps(record, sort_keys=True, indent=1) + "\n"
        where = remote.join(self.location, "priors", prior, UNITS_DIR, f"{_safe(unit)}.json")
        remote.write_text(where, text)


def read_unit_records(location: str | Path, prior: str) -> list[dict]:
    """Every unit record of a prior group, sorted by unit key."""
    folder = remote.join(str(location), "priors", prior, UNITS_DIR)
    records = []
    for name in remote.list_names(folder, ".json"):
        text = remote.read_text(remote.join(folder, name))
        if text:
            records.append(json.loads(text))
    return sorted(records, key=lambda r: r["unit"])


def finish_prior(
    location: str | Path, prior: str, derive: Callable[[PriorWriter], dict] | None = None
) -> dict:
    """Derive a prior group's summary attributes from its arrays and unit records.

    ``status`` from the ``done`` array; ``failed`` (views not done whose last
    unit failed them) from the unit records; ``derive(prior)`` returns the rest of
    the summary from the per-view arrays (the bake's
    :func:`priorbake.bake.summary.summary_attrs`, which a serial bake uses too). Then the store's metadata is consolidated. Run it once
    after the last unit; running it again gives the same attributes.

    Returns:
        ``{"status", "done", "total", "failed", "units"}``.
    """
    location = str(location)
    with _creation_lock(location):
        group = open_group(location, "r+", consolidated=False)
        if "priors" not in group or prior not in group["priors"]:
            raise InputError(f"{location}: no prior '{prior}' to finish")
        pgroup = group["priors"][prior]
        attrs = dict(pgroup.attrs["priorbake_prior"])
        done = read_flags(pgroup["done"])
        names = list(group["cameras"].attrs["names"])
        records = read_unit_records(location, prior)
        methods: dict[str, int] = {}
        failed: dict[str, str] = {}
        normal_sources: dict[str, int] = {}
        for record in records:
            for method, count in record.get("methods", {}).items():
                methods[method] = methods.get(method, 0) + count
            for view, reason in record.get("failed", {}).items():
                failed[view] = reason
            for source, count in record.get("normal_sources", {}).items():
                normal_sources[source] = normal_sources.get(source, 0) + count
        index = {n: i for i, n in enumerate(names)}
        failed = {v: r for v, r in sorted(failed.items()) if not done[index[v]]}
        derived = derive(PriorWriter(_StoreInfo(location, group), pgroup)) if derive else {}
        status = "complete" if bool(done.all()) else "partial"
        attrs.update({**derived, "failed": failed, "status": status, "updated": _now()})
        write_attrs("prior", pgroup, attrs, remote.join(location, "priors", prior))
        root = dict(group.attrs["priorbake"])
        root["updated"] = attrs["updated"]
        write_attrs("root", group, root, location)
        consolidate(location)
    return {
        "status": status,
        "done": int(done.sum()),
        "total": len(names),
        "failed": failed,
        "units": len(records),
    }
