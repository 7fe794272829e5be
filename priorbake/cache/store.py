"""Low-level zarr access shared by the writer and the reader."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import zarr
from numcodecs import Blosc, blosc
from zarr.codecs import BloscCodec, BytesCodec
from zarr.storage import LocalStore

from priorbake.cache.remote import zarr_store
from priorbake.errors import InputError

__all__ = [
    "ChunkReader",
    "ChunkWriter",
    "as_float32",
    "compressors",
    "consolidate",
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
    """Blosc-LZ4 with byte shuffle: priors are smooth fields with NaN padding, and
    shuffling the bytes of floats is what makes them compress; LZ4 decodes
    several times faster than zstd for a few percent more bytes, and trainers
    read far more often than priorbake writes (bench/bench_reader.py)."""
    if dtype == "bool":
        return [BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle")]
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]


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


class _DirectChunks:
    """Whole view chunks of a local store, read and written straight from their files.

    zarr-python's per-chunk machinery (an event loop round trip and several
    buffer copies) costs more than encoding or decoding a Blosc chunk of a
    view; for the layout priorbake writes (one chunk per view, bytes + Blosc
    codecs, a local directory store) the cache handles the chunk files itself,
    byte for byte as zarr would (a test compares them). Any other array goes
    through zarr (``supported`` is False).
    """

    def __init__(self, array):
        self.array = array
        meta = array.metadata
        codecs = list(getattr(meta, "codecs", ()))
        store = array.store_path.store
        chunks = tuple(meta.chunk_grid.chunk_shape)
        self.dtype = np.dtype(str(array.dtype))
        self.supported = (
            isinstance(store, LocalStore)
            and len(codecs) == 2
            and isinstance(codecs[0], BytesCodec)
            and (codecs[0].endian is None or codecs[0].endian.value == sys.byteorder)
            and isinstance(codecs[1], BloscCodec)
            and chunks[0] == 1
            and chunks[1:] == tuple(array.shape)[1:]
        )
        if self.supported:
            blosc_codec = codecs[1]
            self.root = Path(store.root) / array.store_path.path
            self.encoding = meta.chunk_key_encoding
            self.chunk_shape = tuple(array.shape)[1:]
            self.fill = meta.fill_value
            self.codec = Blosc(
                cname=blosc_codec.cname.value,
                clevel=blosc_codec.clevel,
                shuffle=_SHUFFLE[blosc_codec.shuffle.value],
                blocksize=blosc_codec.blocksize,
            )

    def path(self, index: int) -> Path:
        return self.root / self.encoding.encode_chunk_key((index,) + (0,) * len(self.chunk_shape))


class ChunkReader(_DirectChunks):
    def read(self, index: int) -> np.ndarray:
        """The chunk of view ``index`` (its trailing shape) in the stored dtype."""
        if not self.supported:
            return np.asarray(self.array[index])
        try:
            raw = self.path(index).read_bytes()
        except FileNotFoundError:
            # zarr writes no chunk that equals the fill value.
            return np.full(self.chunk_shape, self.fill, dtype=self.dtype)
        return np.frombuffer(blosc.decompress(raw), dtype=self.dtype).reshape(self.chunk_shape)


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
            flags[int(entry.name)] = bool(reader.read(int(entry.name)))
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
        tmp.write_bytes(self.codec.encode(data))
        os.replace(tmp, path)
