"""Writing one prior group view by view: maps, alignment, per-view state, then ``done``.

``done`` is written last for a view, after its maps and its ``state/*`` arrays, so it is
the record of completion; :mod:`priorbake.cache.writer` creates and commits the group.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from priorbake.cache import remote
from priorbake.cache.groups import FAILURE_CODES, STATE_ARRAYS, fill_value_for, now_utc, write_attrs
from priorbake.cache.integrity import damaged_views
from priorbake.cache.layout import ARRAY_DTYPES
from priorbake.cache.remote import Location
from priorbake.cache.store import (
    ChunkReader,
    ChunkWriter,
    compressors,
    create_or_open_array,
    read_flags,
    read_scalars,
)
from priorbake.cache.versions import read_element
from priorbake.errors import InputError, ShapeError

__all__ = ["PriorStore", "PriorWriter"]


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
            dtype, fill = STATE_ARRAYS.get(key) or (
                (str, "")
                if isinstance(value, str)
                else ("bool", False)
                if isinstance(value, (bool, np.bool_))
                else ("float64", np.nan)
            )
            self.cache.begin_write()
            n = len(self.names)
            array = create_or_open_array(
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
            writer = self._state_writers.get(key)
            if writer is None:
                writer = self._state_writers[key] = ChunkWriter(array)
            if writer.strings and not writer.supported:
                array[index] = str(value)
            else:
                writer.write(index, str(value) if writer.strings else np.asarray(value))

    def read_state(self, key: str) -> np.ndarray | None:
        """``state/<key>`` for every view (N,), or None when no view has it."""
        array = self._state_array(key)
        if array is None:
            return None
        return read_scalars(array, self.names)

    def rows(self, key: str, shape: tuple[int, ...], dtype: str) -> _Rows:
        """A per-view state array ``state/<key>`` of shape (N, *shape), one chunk per view."""
        state = self.group.require_group("state")
        if key not in state:
            self.cache.begin_write()
            n = len(self.names)
            create_or_open_array(
                state,
                key,
                shape=(n, *shape),
                dtype=dtype,
                chunks=(1, *shape),
                fill_value=fill_value_for(dtype),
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
            shape = chunks.chunk_shape if chunks.supported else self.group[key].shape[1:]
            if data.shape != shape:
                # A view smaller than the largest: NaN around it.
                padded = np.full(shape, np.nan, dtype=ARRAY_DTYPES[key])
                padded[:height, :width] = data
                data = padded
            chunks.write(index, data)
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

    def failed(self, done: np.ndarray | None = None) -> dict[str, str]:
        """``{view name: reason}`` of the views not done that have a failure recorded
        (``done``: the (N,) flags, when already read)."""
        reasons = self.read_state("failure")
        if reasons is None:
            return {}
        done = self.done if done is None else done
        return {self.names[i]: str(r) for i, r in enumerate(reasons) if r and not done[i]}

    def update_attrs(self, update: dict) -> None:
        self.cache.begin_write()
        attrs = {**self.attrs, **update, "updated": now_utc()}
        write_attrs("prior", self.group, attrs, self.where)

    def finish(
        self, *, commit: bool = True, derive: Callable[[np.ndarray], dict] | None = None
    ) -> str:
        """Derive ``status`` and ``failed`` from the arrays and commit a staged group
        (unless not ``commit``: a run that stopped). Returns the status.

        ``derive(done)``, given the (N,) done flags, returns more attributes derived
        from the arrays; they are written with ``status`` in one update (one read
        of the flags, and no state where one half of the attributes is new)."""
        done = self.done
        status = "complete" if bool(done.all()) else "partial"
        update = {} if derive is None else derive(done)
        self.update_attrs({**update, "status": status, "failed": self.failed(done)})
        if commit and self.staged is not None:
            # Only a CacheWriter stages a group: units of a shared store write in place.
            from priorbake.cache.writer import CacheWriter  # it imports this module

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
