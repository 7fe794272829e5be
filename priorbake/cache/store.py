"""Low-level zarr access shared by the writer and the reader."""

from __future__ import annotations

import asyncio
import contextlib
import mmap
import os
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import cv2
import google_crc32c
import numpy as np
import zarr
from numcodecs import Blosc, VLenUTF8, Zstd, blosc
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, VLenUTF8Codec, ZstdCodec
from zarr.errors import ContainsArrayError
from zarr.storage import LocalStore

from priorbake.cache.remote import Location, zarr_store
from priorbake.errors import InputError

__all__ = [
    "ChunkReader",
    "ChunkWriter",
    "DamagedChunkError",
    "as_float32",
    "compressors",
    "consolidate",
    "copy_cast",
    "create_array",
    "create_or_open_array",
    "open_group",
    "read_flags",
    "read_scalars",
    "settle_io",
    "scalar_damage",
]

_SHUFFLE = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE, "bitshuffle": Blosc.BITSHUFFLE}

# numcodecs' default (use_threads None): a call from the main thread uses Blosc's
# own threads (the blocks of one chunk in parallel); a call from any other thread
# runs single-threaded on its own context, without the global lock, so the
# reader's decode threads really run side by side (bench/bench_reader.py).
blosc.use_threads = None
blosc.set_nthreads(max(1, min(8, os.cpu_count() or 1)))


def _as_rows(x: np.ndarray) -> np.ndarray:
    """An (h, w) or (h, w, c) array as (h, w * c) (a view: rows stay as they are)."""
    return x if x.ndim == 2 else x.reshape(x.shape[0], -1)


def copy_cast(src: np.ndarray, out: np.ndarray) -> None:
    """``out[...] = src`` with a cast; float16 <-> float32 through OpenCV, whose
    vectorised conversion is several times faster than numpy's here (exact: the
    same bits for every number, ties to even, overflow to inf; a NaN stays NaN,
    though a signalling NaN's payload is quieted where numpy truncates it)."""
    pair = (src.dtype, out.dtype)
    if (
        pair in ((np.float16, np.float32), (np.float32, np.float16))
        and out.shape == src.shape
        and out.flags.c_contiguous
        and src.ndim in (2, 3)
        and src.strides[-1] == src.itemsize
        and (src.ndim == 2 or src.strides[1] == src.itemsize * src.shape[2])
        and src.size
    ):
        dst = _as_rows(out)
        depth = cv2.CV_32F if out.dtype == np.float32 else cv2.CV_16F
        got = cv2.multiply(_as_rows(src), 1.0, dst=dst, dtype=depth)
        if got is dst or np.shares_memory(got, dst):
            return
    np.copyto(out, src, casting="unsafe")


def as_float32(x: np.ndarray) -> np.ndarray:
    """A float32 copy of a stored map (see :func:`copy_cast`)."""
    out = np.empty(x.shape, np.float32)
    copy_cast(x, out)
    return out


class _Scratch(threading.local):
    """Per-thread buffers reused from chunk to chunk: fresh memory for every
    chunk costs a page fault per 4 KiB, which is as much as decoding it."""

    def __init__(self):
        self.raw = bytearray()
        self.chunks: dict[tuple, np.ndarray] = {}

    def raw_view(self, size: int) -> memoryview:
        if len(self.raw) < size:
            self.raw = bytearray(size)
        return memoryview(self.raw)[:size]

    def chunk(self, shape: tuple, dtype: np.dtype) -> np.ndarray:
        key = (shape, dtype.str)
        buf = self.chunks.get(key)
        if buf is None:
            buf = self.chunks[key] = np.empty(shape, dtype)
        return buf


_SCRATCH = _Scratch()
# Chunk files this large are mapped, not copied (see _DirectChunks.verify).
_MAP_FILE_AT = 1 << 20
_MAP_POPULATE = getattr(mmap, "MAP_POPULATE", 0)
_WILLNEED = getattr(os, "POSIX_FADV_WILLNEED", None) if hasattr(os, "posix_fadvise") else None
_VLEN_UTF8 = VLenUTF8()
_CREATE = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)


def _write_all(fd: int, data) -> None:
    """os.write until every byte is written (a write may stop short, e.g. on a signal)."""
    view = memoryview(data).cast("B")
    while view:
        view = view[os.write(fd, view) :]


def compressors(dtype: str, *, channels: int = 1) -> list:
    """Blosc-LZ4 with byte shuffle, then zarr's crc32c checksum of the chunk.

    Priors are smooth fields with NaN padding, and shuffling the bytes of
    floats is what makes them compress; LZ4 decodes several times faster than
    zstd for a few percent more bytes, and trainers read far more often than
    priorbake writes (bench/bench_reader.py). The checksum makes a corrupt or
    truncated chunk an error instead of wrong values.

    Maps of ``channels`` > 1 (the normals' (H, W, 3) float16) are not
    shuffled: on a 1 MP normal map like a model's (bench/bench_reader.py's
    maps) byte shuffle saved no bytes (0.997 against 0.998 of the raw size;
    0.184 against 0.174 on a bake's smooth synthetic map) and cost twice the
    encode (3.8 against 2.0 ms) and 3 x the decode (1.2 against 0.4 ms);
    whole-scene loads (``--sweep``) are the same within noise. Blosc records
    the shuffle in every chunk's header, so any reader decodes either."""
    if dtype == "bool" or channels > 1:
        return [BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle"), Crc32cCodec()]
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()]


def create_array(group: Any, name: str, **kwargs) -> Any:
    """An array of ``group`` as priorbake stores every array (``zarr.Group.create_array`` arguments).

    Every chunk carries a crc32c checksum (``compressors`` defaults to zstd +
    crc32c), and every chunk is written even when it equals the fill value, so
    a missing chunk of a written view is damage, never an empty map.
    """
    if kwargs.get("compressors") is None:
        kwargs["compressors"] = [ZstdCodec(level=3), Crc32cCodec()]
    return group.create_array(name, config={"write_empty_chunks": True}, **kwargs)


def create_or_open_array(group: Any, name: str, **kwargs) -> Any:
    """:func:`create_array`, or the array another writer created meanwhile.

    The units of a distributed bake write one store at once, and the first of
    them to write a new state array creates it: one that finds it created
    between its check and its own creation opens it (re-read until its
    metadata parses: the other writer may still be writing it).
    """
    try:
        return create_array(group, name, **kwargs)
    except ContainsArrayError:
        pass
    for attempt in range(50):
        try:
            return group[name].with_config({"write_empty_chunks": True})
        except (KeyError, ValueError):
            if attempt == 49:
                raise
            time.sleep(0.02)
    raise AssertionError("unreachable")


def open_group(
    path: Location, mode: Literal["r", "r+", "a", "w", "w-"], *, consolidated: bool | None = None
) -> Any:
    # Any: members of a zarr.Group are typed Array | Group, which every use here would narrow.
    try:
        store = zarr_store(path, read_only=mode == "r")
        return zarr.open_group(store, mode=mode, zarr_format=3, use_consolidated=consolidated)
    except FileNotFoundError:
        raise InputError(
            f"{path}: no cache there; run `priorbake run` first or check the path"
        ) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(
            f"{path}: not a readable zarr v3 store ({exc}); pass the .zarr folder that `priorbake run` wrote"
        ) from None


def consolidate(path: Location) -> None:
    # zarr warns that consolidated metadata is not in the v3 spec yet; the
    # store stays readable without it, so the warning is noise for users.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(zarr_store(path))


def _mapped(fd: int, size: int) -> memoryview | None:
    """The file's bytes mapped read-only in one call, or None where the kernel or
    the file system cannot (then the caller copies them).

    A copy out of the page cache took 3-5 ms for a map's 8 MB chunk, the
    mapping 1.1-1.6 ms.
    """
    if not _MAP_POPULATE:
        return None
    try:
        flags, prot = mmap.MAP_SHARED | _MAP_POPULATE, mmap.PROT_READ
        return memoryview(mmap.mmap(fd, size, flags=flags, prot=prot))
    except (OSError, ValueError):  # a file system without mmap (some FUSE mounts)
        return None


class DamagedChunkError(InputError):
    """A chunk file that is missing, truncated or fails its checksum."""


class _DirectChunks:
    """Whole view chunks of a local store, read and written straight from their files.

    zarr-python's per-chunk machinery (an event loop round trip and several
    buffer copies) costs more than encoding or decoding a Blosc chunk of a
    view; for the layouts priorbake writes (one chunk per view; bytes + Blosc
    for numbers, vlen-utf8 + zstd for the strings of ``state/``; crc32c last;
    a local directory store) the cache handles the chunk files itself, byte
    for byte as zarr would (a test compares them). Any other array goes
    through zarr (``supported`` is False).

    ``names`` (view names) only serve the message of a damaged chunk.
    """

    def __init__(self, array, names: list[str] | None = None):
        self.array = array
        self.names = names
        meta = array.metadata
        codecs = list(getattr(meta, "codecs", ()))
        store = array.store_path.store
        chunks = tuple(meta.chunk_grid.chunk_shape)
        strings = array.dtype.kind in "TUO"
        self.dtype: Any = np.dtype(object) if strings else np.dtype(str(array.dtype))
        self.local = isinstance(store, LocalStore)
        # zarr's crc32c codec, when last, appends the checksum of every chunk's bytes.
        self.crc = bool(codecs) and isinstance(codecs[-1], Crc32cCodec)
        inner = codecs[:-1] if self.crc else codecs
        self.per_view = bool(chunks) and chunks[0] == 1 and chunks[1:] == tuple(array.shape)[1:]
        self.chunk_shape = tuple(array.shape)[1:]
        if self.local:
            self.root = Path(store.root) / array.store_path.path
            self.root_str = str(self.root)
            self.encoding = meta.chunk_key_encoding
        self.codec: Any = None
        if self.local and self.per_view and len(inner) == 2:
            first, second = inner
            if (
                not strings
                and isinstance(first, BytesCodec)
                and (first.endian is None or first.endian.value == sys.byteorder)
                and isinstance(second, BloscCodec)
            ):
                self.codec = Blosc(
                    cname=second.cname.value,
                    clevel=second.clevel,
                    shuffle=_SHUFFLE[second.shuffle.value],
                    blocksize=second.blocksize,
                )
            elif strings and isinstance(first, VLenUTF8Codec) and isinstance(second, ZstdCodec):
                self.codec = Zstd.from_config({"level": second.level, "checksum": second.checksum})
        self.strings = strings
        self.supported = self.codec is not None
        if self.supported:
            self.fill = meta.fill_value
            self.nbytes = self.dtype.itemsize * int(np.prod(self.chunk_shape, dtype=np.int64))

    def _key(self, index: int) -> tuple[int, ...]:
        return (index,) + (0,) * len(self.chunk_shape)

    def path(self, index: int) -> Path:
        return self.root / self.encoding.encode_chunk_key(self._key(index))

    def damaged(self, index: int, what: str) -> DamagedChunkError:
        view = f"view {index}" + (f" ({self.names[index]})" if self.names else "")
        return DamagedChunkError(
            f"{self.root}: the chunk of {view} {what}; rerun `priorbake run` on the scene to "
            f"re-bake the view"
        )

    def verify(self, index: int, *, required: bool) -> memoryview | None:
        """The chunk's bytes without their checksum, checked; None when absent and not required.

        The bytes are this thread's scratch buffer, valid until its next call,
        or, for a chunk file of :data:`_MAP_FILE_AT` bytes or more, a read-only
        mapping of the file, valid while the returned memoryview is held. A
        writer replaces chunk files, never rewrites them, so a mapping keeps
        the bytes that were checked (docs/cache-format.md says what it risks).
        """
        try:
            with open(self.path(index), "rb", buffering=0) as f:
                size = os.fstat(f.fileno()).st_size
                raw = _mapped(f.fileno(), size) if size >= _MAP_FILE_AT else None
                if raw is None:
                    raw = _SCRATCH.raw_view(size)
                    raw = raw[: f.readinto(raw)]
        except FileNotFoundError:
            if required:
                raise self.damaged(index, "is missing") from None
            return None
        return self._checked(index, raw)

    def _checked(self, index: int, raw: memoryview) -> memoryview:
        """A chunk file's bytes without their checksum, once the checksum matches."""
        if not self.crc:
            return raw
        if len(raw) < 4 or google_crc32c.value(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            raise self.damaged(index, "fails its crc32c checksum (corrupt or truncated)")
        return raw[:-4]


class ChunkReader(_DirectChunks):
    def read(self, index: int, *, required: bool = False) -> np.ndarray:
        """The chunk of view ``index`` (its trailing shape) in the stored dtype.

        A missing chunk is the fill value unless ``required`` (a view marked
        done has every chunk: priorbake writes empty chunks too); a chunk
        that fails its checksum or does not decode raises :class:`DamagedChunkError`.
        """
        if not self.supported:
            return np.asarray(self.array[index])
        raw = self.verify(index, required=required)
        if raw is None:
            return np.full(self.chunk_shape, self.fill, dtype=self.dtype)
        return self._decoded(index, raw)

    def _decoded(self, index: int, raw: memoryview) -> np.ndarray:
        """A checked chunk's values (its trailing shape, the stored dtype)."""
        if self.strings:
            try:
                items = _VLEN_UTF8.decode(self.codec.decode(raw))
            except Exception:
                raise self.damaged(index, "does not decompress") from None
            if items.size != max(1, int(np.prod(self.chunk_shape))):
                raise self.damaged(index, f"holds {items.size} strings, not one")
            return items.reshape(self.chunk_shape)
        out = np.empty(self.chunk_shape, self.dtype)
        self._decompress(index, raw, out)
        return out

    def _decompress(self, index: int, raw: memoryview, out: np.ndarray) -> None:
        # Blosc's 16-byte header holds the decompressed size at bytes 4-8 (little endian).
        if len(raw) < 16:
            raise self.damaged(index, "does not decompress")
        nbytes = int.from_bytes(raw[4:8], "little")
        if nbytes != self.nbytes:
            raise self.damaged(index, f"holds {nbytes} bytes, not {self.nbytes}")
        try:
            blosc.decompress(raw, out)
        except Exception:
            raise self.damaged(index, "does not decompress") from None

    def read_ahead(self, index: int) -> None:
        """Ask the kernel to start reading view ``index``'s chunk file into the page
        cache (``POSIX_FADV_WILLNEED``) and return at once; a no-op where that
        cannot be done (no file, another store, no ``posix_fadvise``)."""
        if not (self.supported and _WILLNEED) or not 0 <= index < self.array.shape[0]:
            return
        try:
            fd = os.open(self.path(index), os.O_RDONLY)
        except OSError:
            return
        try:
            os.posix_fadvise(fd, 0, 0, _WILLNEED)
        except OSError:
            pass
        finally:
            os.close(fd)

    def read_into(self, index: int, out: np.ndarray, *, required: bool = False) -> None:
        """Decode view ``index``'s chunk into ``out``, cropped to ``out``'s shape.

        Full-size chunks of the stored dtype decode straight into ``out``;
        others into this thread's scratch chunk, then one cast copy (no other
        array of the chunk's size is made). ``required`` as for :meth:`read`.

        Args:
            index: the view.
            out: (h, w) or (h, w, C) array, h and w at most the chunk's, any
                float dtype; written in place.
        """
        h, w = out.shape[:2]
        if not self.supported:
            np.copyto(out, np.asarray(self.array[index])[:h, :w], casting="unsafe")
            return
        shape = self.chunk_shape
        if self.strings:
            raise ValueError("read_into: a string array has no maps; use read")
        if out.shape[2:] != shape[2:] or h > shape[0] or w > shape[1]:
            raise ValueError(f"read_into: out has shape {out.shape}, chunks are {shape}")
        raw = self.verify(index, required=required)
        if raw is None:
            out[...] = self.fill
            return
        if out.shape == shape and out.dtype == self.dtype and out.flags.c_contiguous:
            self._decompress(index, raw, out)
            return
        chunk = _SCRATCH.chunk(shape, self.dtype)
        self._decompress(index, raw, chunk)
        copy_cast(chunk[:h, :w], out)


def _written(reader: ChunkReader) -> Iterator[tuple[int, memoryview]]:
    """(view, chunk file bytes, unchecked) of every chunk file that exists, of a local
    array chunked one element per chunk.

    One directory listing, and each file opened relative to its directory,
    instead of a lookup from the root per view (the per-view state is tiny, so
    path handling was most of its cost); names are matched to the array's own
    chunk key encoding (``c/<i>`` or ``c.<i>``).
    """
    first = reader.path(0)
    prefix, n = first.name[:-1], reader.array.shape[0]
    try:
        folder = os.open(first.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except (FileNotFoundError, NotADirectoryError):
        return
    try:
        with os.scandir(folder) as entries:
            found = [e.name for e in entries if e.name.startswith(prefix)]
        indices = {int(k[len(prefix) :]): k for k in found if k[len(prefix) :].isdigit()}
        for i in sorted(k for k in indices if k < n):
            try:
                fd = os.open(indices[i], os.O_RDONLY, dir_fd=folder)
            except FileNotFoundError:  # deleted since the listing: as if never written
                continue
            try:
                parts = [os.read(fd, 1 << 16)]
                while len(parts[-1]) == 1 << 16:
                    parts.append(os.read(fd, 1 << 16))
            finally:
                os.close(fd)
            yield i, memoryview(b"".join(parts))
    finally:
        os.close(folder)


def read_flags(
    array, names: list[str] | None = None, damaged: dict[int, list[str]] | None = None
) -> np.ndarray:
    """A (N,) bool array chunked one element per chunk, as ``done`` is.

    zarr reads it chunk by chunk; here only the chunk files that exist are
    read (a missing chunk is the fill value, False). A damaged chunk reads as
    False, and with ``damaged`` its error (naming the view, ``names``) is
    appended to ``damaged[view]``.
    """
    reader = ChunkReader(array, names)
    if not reader.supported or reader.chunk_shape != ():
        return np.asarray(array[...], dtype=bool)
    flags = np.zeros(array.shape[0], dtype=bool)
    for i, raw in _written(reader):
        try:
            flags[i] = bool(reader._decoded(i, reader._checked(i, raw)))
        except DamagedChunkError as exc:
            # a damaged flag is no record of completion: the view is baked again
            if damaged is not None:
                damaged.setdefault(i, []).append(str(exc))
    return flags


def scalar_damage(
    array, views: np.ndarray, names: list[str] | None, *, required: bool, decode: bool
) -> dict[int, list[str]] | None:
    """``{view: [error]}`` of the chunks of ``views`` that are damaged (and, when
    ``required``, missing), for an array chunked one element per chunk, from one
    listing of its folder; None when the array is not such a local array (check
    it chunk by chunk instead). ``decode``: also decompress each chunk."""
    reader = ChunkReader(array, names)
    if not (reader.supported and reader.local and reader.chunk_shape == ()):
        return None
    wanted = np.zeros(array.shape[0], dtype=bool)
    wanted[views] = True
    present = np.zeros(array.shape[0], dtype=bool)
    damaged: dict[int, list[str]] = {}
    for i, raw in _written(reader):
        present[i] = True
        if not wanted[i]:
            continue
        try:
            checked = reader._checked(i, raw)
            if decode:
                reader._decoded(i, checked)
        except DamagedChunkError as exc:
            damaged.setdefault(i, []).append(str(exc))
    if required:
        for view in np.flatnonzero(wanted & ~present).tolist():
            damaged.setdefault(view, []).append(str(reader.damaged(view, "is missing")))
    return damaged


def read_scalars(array, names: list[str] | None = None) -> np.ndarray:
    """The (N,) values of an array chunked one element per chunk (``state/<key>``).

    As zarr reads them (strings as an object array), but only the chunk files
    that exist are opened, straight from the files: through zarr, each of the
    N chunks costs an event-loop round trip (0.5 ms, which made the end of a
    bake of 10,000 views take seconds per state array).

    Raises:
        DamagedChunkError: a chunk that fails its checksum or does not decode,
            naming the view (``names``).
    """
    reader = ChunkReader(array, names)
    if not reader.supported or reader.chunk_shape != ():
        values = np.asarray(array[...])
        return values.astype(object) if values.dtype.kind in "TUO" else values
    values = np.full(array.shape[0], reader.fill, dtype=reader.dtype)
    for i, raw in _written(reader):
        values[i] = reader._decoded(i, reader._checked(i, raw))[()]
    return values


class ChunkWriter(_DirectChunks):
    def write(self, index: int, data: Any) -> None:
        """Replace the chunk of view ``index`` with ``data`` (its full trailing shape;
        a str for a string array)."""
        if self.strings:
            data = np.asarray(data, dtype=object).reshape(self.chunk_shape)
        elif np.asarray(data).dtype != self.dtype:
            cast = np.empty(np.shape(data), self.dtype)
            copy_cast(np.asarray(data), cast)
            data = cast
        data = np.asarray(data)
        if not data.flags.c_contiguous:  # (not ascontiguousarray: it makes a 0-d array 1-d)
            data = data.copy()
        if not self.supported:
            self.array[index] = data
            return
        if data.shape != self.chunk_shape:
            raise ValueError(
                f"chunk of view {index}: expected shape {self.chunk_shape}, got {data.shape}"
            )
        if self.strings:
            items = np.array([str(v) for v in data.reshape(-1)], dtype=object)
            encoded = self.codec.encode(_VLEN_UTF8.encode(items))
        else:
            encoded = self.codec.encode(data)
        self._replace(index, encoded)

    def _replace(self, index: int, encoded: bytes) -> None:
        # os-level calls on str paths: pathlib and buffered files cost a view's
        # dozen chunk writes ~0.9 ms more on a 1 MP bake (measured).
        path = os.path.join(self.root_str, self.encoding.encode_chunk_key(self._key(index)))
        folder, name = os.path.split(path)
        # Write then rename, so an interrupted write never leaves half a chunk.
        tmp = os.path.join(folder, f".{name}.{os.getpid()}.tmp")
        try:
            try:
                fd = os.open(tmp, _CREATE, 0o666)
            except FileNotFoundError:
                # The chunk's folder is made on first use only: a mkdir before
                # every chunk cost more than writing most of them.
                os.makedirs(folder, exist_ok=True)
                fd = os.open(tmp, _CREATE, 0o666)
            try:
                _write_all(fd, encoded)
                if self.crc:
                    _write_all(fd, google_crc32c.value(encoded).to_bytes(4, "little"))
            finally:
                os.close(fd)
            os.replace(tmp, path)
        except BaseException as exc:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)  # a full disk leaves no half chunk behind
            if isinstance(exc, OSError) and exc.filename is None:
                raise OSError(exc.errno, exc.strerror, path) from exc
            raise

    def delete(self, index: int) -> None:
        """Drop the chunk of view ``index``: it reads as the fill value."""
        if not self.supported:
            self.array[index] = np.full(
                self.array.shape[1:], self.array.fill_value, dtype=self.dtype
            )
            return
        self.path(index).unlink(missing_ok=True)


def settle_io(timeout: float = 60.0) -> None:
    """Wait for the work zarr's event loop still has in flight.

    zarr writes an array's chunks concurrently: when one write fails (a full
    disk, an interrupt) the error reaches the caller while the others go on in
    zarr's IO thread. A writer that stops on an error waits for them before it
    removes what it staged and releases the store's lock, so that no write of
    its lands after another writer took the lock.
    """
    sync = sys.modules.get("zarr.core.sync")
    loop = None if sync is None else sync.loop[0]
    if loop is None or loop.is_closed() or not loop.is_running():
        return

    async def drain() -> None:
        me = asyncio.current_task()
        pending = [t for t in asyncio.all_tasks() if t is not me]
        if pending:
            await asyncio.wait(pending, timeout=timeout)

    asyncio.run_coroutine_threadsafe(drain(), loop).result(timeout + 5)
