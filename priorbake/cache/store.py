"""Low-level zarr access shared by the writer and the reader."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import cv2
import google_crc32c
import numpy as np
import zarr
from numcodecs import Blosc, blosc
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ZstdCodec
from zarr.storage import LocalStore

from priorbake.cache.remote import zarr_store
from priorbake.errors import InputError

__all__ = [
    "ChunkReader",
    "DamagedChunkError",
    "ChunkWriter",
    "as_float32",
    "compressors",
    "consolidate",
    "create_array",
    "open_group",
    "read_flags",
]

_SHUFFLE = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE, "bitshuffle": Blosc.BITSHUFFLE}

# Blosc's own threads decode the blocks of one chunk in parallel.
blosc.use_threads = True
blosc.set_nthreads(max(1, min(8, os.cpu_count() or 1)))


def as_float32(x: np.ndarray) -> np.ndarray:
    """A float32 copy of a stored map; float16 goes through OpenCV, whose
    vectorised conversion is several times faster than numpy's here."""
    if x.dtype == np.float16 and x.ndim in (2, 3) and (x.ndim == 2 or x.shape[2] <= 4) and x.size:
        return cv2.multiply(x, 1.0, dtype=cv2.CV_32F).reshape(x.shape)
    return x.astype(np.float32)


def compressors(dtype: str) -> list:
    """Blosc-LZ4 with byte shuffle, then zarr's crc32c checksum of the chunk.

    Priors are smooth fields with NaN padding, and shuffling the bytes of
    floats is what makes them compress; LZ4 decodes several times faster than
    zstd for a few percent more bytes, and trainers read far more often than
    priorbake writes (bench/bench_reader.py). The checksum makes a corrupt or
    truncated chunk an error instead of wrong values."""
    if dtype == "bool":
        return [BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle"), Crc32cCodec()]
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()]


def create_array(group: zarr.Group, name: str, **kwargs):
    """An array of ``group`` as priorbake stores every array (``zarr.Group.create_array`` arguments).

    Every chunk carries a crc32c checksum (``compressors`` defaults to zstd +
    crc32c), and every chunk is written even when it equals the fill value, so
    a missing chunk of a written view is damage, never an empty map.
    """
    if kwargs.get("compressors") is None:
        kwargs["compressors"] = [ZstdCodec(level=3), Crc32cCodec()]
    return group.create_array(name, config={"write_empty_chunks": True}, **kwargs)


def open_group(path: Path, mode: str, *, consolidated: bool | None = None) -> zarr.Group:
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


def consolidate(path: Path) -> None:
    # zarr warns that consolidated metadata is not in the v3 spec yet; the
    # store stays readable without it, so the warning is noise for users.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(zarr_store(path))


class DamagedChunkError(InputError):
    """A chunk file that is missing, truncated or fails its checksum."""


class _DirectChunks:
    """Whole view chunks of a local store, read and written straight from their files.

    zarr-python's per-chunk machinery (an event loop round trip and several
    buffer copies) costs more than encoding or decoding a Blosc chunk of a
    view; for the layout priorbake writes (one chunk per view, bytes + Blosc
    (+ crc32c) codecs, a local directory store) the cache handles the chunk
    files itself, byte for byte as zarr would (a test compares them). Any other
    array goes through zarr (``supported`` is False).

    ``names`` (view names) only serve the message of a damaged chunk.
    """

    def __init__(self, array, names: list[str] | None = None):
        self.array = array
        self.names = names
        meta = array.metadata
        codecs = list(getattr(meta, "codecs", ()))
        store = array.store_path.store
        chunks = tuple(meta.chunk_grid.chunk_shape)
        self.dtype = np.dtype(str(array.dtype)) if array.dtype.kind not in "TUO" else None
        self.local = isinstance(store, LocalStore)
        # zarr's crc32c codec, when last, appends the checksum of every chunk's bytes.
        self.crc = bool(codecs) and isinstance(codecs[-1], Crc32cCodec)
        inner = codecs[:-1] if self.crc else codecs
        self.per_view = bool(chunks) and chunks[0] == 1 and chunks[1:] == tuple(array.shape)[1:]
        self.chunk_shape = tuple(array.shape)[1:]
        if self.local:
            self.root = Path(store.root) / array.store_path.path
            self.encoding = meta.chunk_key_encoding
        self.supported = (
            self.local
            and self.per_view
            and len(inner) == 2
            and isinstance(inner[0], BytesCodec)
            and (inner[0].endian is None or inner[0].endian.value == sys.byteorder)
            and isinstance(inner[1], BloscCodec)
        )
        if self.supported:
            blosc_codec = inner[1]
            self.fill = meta.fill_value
            self.nbytes = self.dtype.itemsize * int(np.prod(self.chunk_shape, dtype=np.int64))
            self.codec = Blosc(
                cname=blosc_codec.cname.value,
                clevel=blosc_codec.clevel,
                shuffle=_SHUFFLE[blosc_codec.shuffle.value],
                blocksize=blosc_codec.blocksize,
            )

    def path(self, index: int) -> Path:
        return self.root / self.encoding.encode_chunk_key((index,) + (0,) * len(self.chunk_shape))

    def damaged(self, index: int, what: str) -> DamagedChunkError:
        view = f"view {index}" + (f" ({self.names[index]})" if self.names else "")
        return DamagedChunkError(
            f"{self.root}: the chunk of {view} {what}; rerun `priorbake run` on the scene to "
            f"re-bake the view"
        )

    def verify(self, index: int, *, required: bool) -> memoryview | None:
        """The chunk's bytes without their checksum, checked; None when absent and not required."""
        try:
            raw = self.path(index).read_bytes()
        except FileNotFoundError:
            if required:
                raise self.damaged(index, "is missing") from None
            return None
        if not self.crc:
            return memoryview(raw)
        if len(raw) < 4 or google_crc32c.value(memoryview(raw)[:-4]) != int.from_bytes(
            raw[-4:], "little"
        ):
            raise self.damaged(index, "fails its crc32c checksum (corrupt or truncated)")
        return memoryview(raw)[:-4]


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
        try:
            data = blosc.decompress(raw)
        except Exception:
            raise self.damaged(index, "does not decompress") from None
        if len(data) != self.nbytes:
            raise self.damaged(index, f"holds {len(data)} bytes, not {self.nbytes}")
        return np.frombuffer(data, dtype=self.dtype).reshape(self.chunk_shape)


def read_flags(array) -> np.ndarray:
    """A (N,) bool array chunked one element per chunk, as ``done`` is.

    zarr reads it chunk by chunk; here only the chunk files that exist are
    read (a missing chunk is the fill value, False).
    """
    reader = ChunkReader(array)
    if not reader.supported or reader.chunk_shape != ():
        return np.asarray(array[...], dtype=bool)
    flags = np.zeros(array.shape[0], dtype=bool)
    folder = reader.path(0).parent
    if not folder.is_dir():
        return flags
    for entry in os.scandir(folder):
        if entry.name.isdigit() and int(entry.name) < len(flags):
            try:
                flags[int(entry.name)] = bool(reader.read(int(entry.name)))
            except DamagedChunkError:
                pass  # a damaged flag is no record of completion: the view is baked again
    return flags


class ChunkWriter(_DirectChunks):
    def write(self, index: int, data: np.ndarray) -> None:
        """Replace the chunk of view ``index`` with ``data`` (its full trailing shape)."""
        data = np.asarray(data, dtype=self.dtype)
        if not data.flags.c_contiguous:
            data = data.copy()
        if not self.supported:
            self.array[index] = data
            return
        if data.shape != self.chunk_shape:
            raise ValueError(
                f"chunk of view {index}: expected shape {self.chunk_shape}, got {data.shape}"
            )
        path = self.path(index)
        path.parent.mkdir(parents=True, exist_ok=True)
        # Write then rename, so an interrupted write never leaves half a chunk.
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        encoded = self.codec.encode(data)
        if self.crc:
            encoded = encoded + google_crc32c.value(encoded).to_bytes(4, "little")
        try:
            tmp.write_bytes(encoded)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)  # a full disk leaves no half chunk behind
            raise

    def delete(self, index: int) -> None:
        """Drop the chunk of view ``index``: it reads as the fill value."""
        if not self.supported:
            self.array[index] = np.full(
                self.array.shape[1:], self.array.fill_value, dtype=self.dtype
            )
            return
        self.path(index).unlink(missing_ok=True)
