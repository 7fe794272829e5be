"""Low-level zarr access shared by the writer and the reader."""

from __future__ import annotations

import os
import sys
import threading
import warnings
from pathlib import Path

import cv2
import numpy as np
import zarr
from numcodecs import Blosc, blosc
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec
from zarr.storage import LocalStore

from priorbake.errors import InputError

__all__ = [
    "ChunkReader",
    "ChunkWriter",
    "as_float32",
    "compressors",
    "copy_cast",
    "consolidate",
    "open_group",
    "read_flags",
]

_SHUFFLE = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE, "bitshuffle": Blosc.BITSHUFFLE}

# numcodecs' default (use_threads None): a call from the main thread uses Blosc's
# own threads (the blocks of one chunk in parallel); a call from any other thread
# runs single-threaded on its own context, without the global lock, so the
# reader's decode threads really run side by side (bench/bench_reader.py).
blosc.use_threads = None
blosc.set_nthreads(max(1, min(8, os.cpu_count() or 1)))


def as_float32(x: np.ndarray) -> np.ndarray:
    """A float32 copy of a stored map (see :func:`copy_cast`)."""
    out = np.empty(x.shape, np.float32)
    copy_cast(x, out)
    return out


def compressors(dtype: str) -> list:
    """Blosc-LZ4 with byte shuffle: priors are smooth fields with NaN padding, and
    shuffling the bytes of floats is what makes them compress; LZ4 decodes
    several times faster than zstd for a few percent more bytes, and trainers
    read far more often than priorbake writes (bench/bench_reader.py)."""
    if dtype == "bool":
        return [BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle"), Crc32cCodec()]
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()]


def open_group(path: Path, mode: str, *, consolidated: bool | None = None) -> zarr.Group:
    try:
        return zarr.open_group(str(path), mode=mode, zarr_format=3, use_consolidated=consolidated)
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
        zarr.consolidate_metadata(str(path))


class _DirectChunks:
    """Whole view chunks of a local store, read and written straight from their files.

    zarr-python's per-chunk machinery (an event loop round trip and several
    buffer copies) costs more than encoding or decoding a Blosc chunk of a
    view; for the layout priorbake writes (one chunk per view, bytes + Blosc
    codecs, optionally + crc32c, a local directory store) the cache handles the
    chunk files itself, byte for byte as zarr would (a test compares them). Any
    other array goes through zarr (``supported`` is False).
    """

    def __init__(self, array):
        self.array = array
        meta = array.metadata
        codecs = list(getattr(meta, "codecs", ()))
        store = array.store_path.store
        chunks = tuple(meta.chunk_grid.chunk_shape)
        self.checksum = bool(codecs) and isinstance(codecs[-1], Crc32cCodec)
        inner = codecs[:-1] if self.checksum else codecs
        self.supported = (
            isinstance(store, LocalStore)
            and len(inner) == 2
            and isinstance(inner[0], BytesCodec)
            and (inner[0].endian is None or inner[0].endian.value == sys.byteorder)
            and isinstance(inner[1], BloscCodec)
            and chunks[0] == 1
            and chunks[1:] == tuple(array.shape)[1:]
        )
        if self.supported:
            blosc_codec = inner[1]
            self.root = Path(store.root) / array.store_path.path
            self.encoding = meta.chunk_key_encoding
            self.chunk_shape = tuple(array.shape)[1:]
            self.dtype = np.dtype(str(array.dtype))
            self.fill = meta.fill_value
            self.codec = Blosc(
                cname=blosc_codec.cname.value,
                clevel=blosc_codec.clevel,
                shuffle=_SHUFFLE[blosc_codec.shuffle.value],
                blocksize=blosc_codec.blocksize,
            )

    def path(self, index: int) -> Path:
        return self.root / self.encoding.encode_chunk_key((index,) + (0,) * len(self.chunk_shape))


def _crc32c(data) -> bytes:
    import google_crc32c  # zarr's crc32c codec uses it; imported where a checksum is read

    return int(google_crc32c.value(data)).to_bytes(4, "little")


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


def _as_rows(x: np.ndarray) -> np.ndarray:
    """An (h, w) or (h, w, c) array as (h, w * c) (a view: rows stay as they are)."""
    return x if x.ndim == 2 else x.reshape(x.shape[0], -1)


def copy_cast(src: np.ndarray, out: np.ndarray) -> None:
    """``out[...] = src`` with a cast; float16 -> float32 through OpenCV, whose
    vectorised conversion is several times faster than numpy's here."""
    if (
        src.dtype == np.float16
        and out.dtype == np.float32
        and out.flags.c_contiguous
        and src.ndim in (2, 3)
        and src.strides[-1] == src.itemsize
        and (src.ndim == 2 or src.strides[1] == src.itemsize * src.shape[2])
        and src.size
    ):
        dst = _as_rows(out)
        got = cv2.multiply(_as_rows(src), 1.0, dst=dst, dtype=cv2.CV_32F)
        if got is dst or np.shares_memory(got, dst):
            return
    np.copyto(out, src, casting="unsafe")


class ChunkReader(_DirectChunks):
    def _raw(self, index: int) -> memoryview | None:
        """The encoded chunk of view ``index`` (checksum verified and stripped), or
        None where zarr wrote no chunk (all fill value)."""
        try:
            with open(self.path(index), "rb", buffering=0) as f:
                size = os.fstat(f.fileno()).st_size
                raw = _SCRATCH.raw_view(size)
                got = f.readinto(raw)
        except FileNotFoundError:
            return None
        raw = raw[:got]
        if self.checksum:
            if len(raw) < 4 or _crc32c(raw[:-4]) != bytes(raw[-4:]):
                raise InputError(
                    f"{self.path(index)}: chunk checksum (crc32c) mismatch: the file is damaged; "
                    f"rebake this view (`priorbake run` with --force, or delete the file and rerun)"
                )
            raw = raw[:-4]
        return raw

    def read(self, index: int) -> np.ndarray:
        """The chunk of view ``index`` (its trailing shape) in the stored dtype."""
        if not self.supported:
            return np.asarray(self.array[index])
        out = np.empty(self.chunk_shape, self.dtype)
        raw = self._raw(index)
        if raw is None:
            out[...] = self.fill
        else:
            blosc.decompress(raw, out)
        return out

    def read_into(self, index: int, out: np.ndarray) -> None:
        """Decode view ``index``'s chunk into ``out``, cropped to ``out``'s shape.

        Args:
            index: the view.
            out: (h, w) or (h, w, C) array, h and w at most the chunk's, any
                float dtype; written in place (no other array of its size is made).
        """
        h, w = out.shape[:2]
        if not self.supported:
            np.copyto(out, np.asarray(self.array[index])[:h, :w], casting="unsafe")
            return
        if (
            out.shape[2:] != self.chunk_shape[2:]
            or h > self.chunk_shape[0]
            or w > self.chunk_shape[1]
        ):
            raise ValueError(f"read_into: out has shape {out.shape}, chunks are {self.chunk_shape}")
        raw = self._raw(index)
        if raw is None:
            out[...] = self.fill
            return
        if out.shape == self.chunk_shape and out.dtype == self.dtype and out.flags.c_contiguous:
            blosc.decompress(raw, out)
            return
        chunk = _SCRATCH.chunk(self.chunk_shape, self.dtype)
        blosc.decompress(raw, chunk)
        copy_cast(chunk[:h, :w], out)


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
        encoded = self.codec.encode(data)
        with open(tmp, "wb") as f:
            f.write(encoded)
            if self.checksum:
                f.write(_crc32c(encoded))
        os.replace(tmp, path)
