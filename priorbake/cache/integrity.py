"""Checks of a store's chunks: what `inspect --validate`, readers and reruns call.

Every chunk priorbake writes carries zarr's crc32c checksum, and every chunk of
a view marked done exists, so damage is found without trusting values: a
missing chunk, a checksum that does not match (corrupt or truncated bytes) or
a chunk that does not decode. Checks name the array and the view.
"""

from __future__ import annotations

import google_crc32c
import numpy as np

from priorbake.cache.layout import array_keys
from priorbake.cache.store import ChunkReader, DamagedChunkError, read_flags, scalar_damage

__all__ = ["camera_problems", "complete_done_views", "damaged_views"]

_CAMERAS = ("sizes", "K", "cam_from_world")


def camera_problems(cameras) -> list[str]:
    """Problems of the ``cameras`` group's arrays (each one chunk): missing or failing its checksum."""
    problems = []
    for name in _CAMERAS:
        if name not in cameras:
            problems.append(f"cameras/{name} is missing")
            continue
        reader = ChunkReader(cameras[name])
        if not reader.local:
            continue
        key = reader.encoding.encode_chunk_key((0,) * len(cameras[name].shape))
        path = reader.root / key
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            problems.append(f"{reader.root}: its chunk is missing")
            continue
        if reader.crc:
            if len(raw) < 4 or google_crc32c.value(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
                problems.append(f"{reader.root}: its chunk fails its crc32c checksum")
    return problems


def _state_arrays(group) -> list:
    if "state" not in group:
        return []
    state = group["state"]
    return [state[k] for k in sorted(state.array_keys())]


def damaged_views(
    group, names: list[str], *, decode: bool = True, complete_views: bool = True
) -> dict[int, list[str]]:
    """``{view index: [what is damaged]}`` for the views of a prior group.

    A view counts as written when its ``done`` chunk says so; its chunks of every
    map and ``alignment`` must then exist, and they and its per-view state
    chunks must pass their checksum (and, with ``decode``, decompress to the right size). A ``done``
    chunk that is damaged itself is reported too. Without ``decode`` only the
    checksums are computed: what a rerun does before it decides what to bake.
    """
    damaged: dict[int, list[str]] = {}
    done = read_flags(group["done"], names, damaged)
    written = np.flatnonzero(done)
    maps = [
        (ChunkReader(group[k], names), complete_views) for k in array_keys(group) if k != "done"
    ]
    # A state array may be added after some views were written: a missing
    # chunk there is "not recorded", and only chunks that exist are checked.
    state = [(ChunkReader(a, names), False) for a in _state_arrays(group)]
    for reader, required in maps + state:
        if not (reader.local and reader.per_view):
            continue
        # (N,) arrays (alignment_method, the per-view state): one folder listing,
        # not a lookup from the root for every view
        found = scalar_damage(reader.array, written, names, required=required, decode=decode)
        if found is not None:
            for i, errors in found.items():
                damaged.setdefault(i, []).extend(errors)
            continue
        for view in written:
            i = int(view)
            try:
                if decode and reader.supported:
                    reader.read(i, required=required)
                else:
                    reader.verify(i, required=required)
            except DamagedChunkError as exc:
                damaged.setdefault(i, []).append(str(exc))
    return damaged


def complete_done_views(group) -> int:
    """Write the fill value for every missing map chunk of a view marked done.

    Format 1.1 keeps every chunk of a done view, so that a missing chunk is
    damage; a prior written before (whose writers could leave a map out) is
    brought there when a writer opens it, under the lock. Returns the number
    of chunks written.
    """
    from priorbake.cache.store import ChunkWriter, read_flags

    done = read_flags(group["done"])
    written = 0
    for key in array_keys(group):
        if key == "done":
            continue
        writer = ChunkWriter(group[key])
        if not writer.supported:
            continue
        for view in np.flatnonzero(done):
            if not writer.path(int(view)).exists():
                writer.write(int(view), np.full(writer.chunk_shape, writer.fill, writer.dtype))
                written = written + 1
    return written
