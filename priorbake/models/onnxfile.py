"""What priorbake reads from an ``.onnx`` file itself: the pre-load checks' facts, read off
its protobuf wire format, and the sha256 of its weights, computed ahead.

Parsing a model with protobuf copies every weight twice (the file's bytes, then the
message): about 0.3 s for a 270 MB model, more than onnxruntime takes to open it.
The checks need only the IR version, that the graph has nodes, the default opset
and the external-data references, so :func:`quick_summary` walks the records
that hold them and skips every other field by its length (weights included).

It answers None for anything it does not read exactly as protobuf would (a field
given twice that protobuf would merge, an unknown enum value, a malformed record,
an empty graph...): the caller then parses the file with protobuf as before, so
every refusal keeps its message.

The sha256 that a prior's provenance records reads every byte of the weights
(about 0.9 s for a 1.3 GB model); :func:`digest_ahead` starts it in a thread
while onnxruntime opens the same file (which releases the GIL), and
:func:`digest` takes the result, or computes it there when none was started.
"""

from __future__ import annotations

import hashlib
import mmap
import threading
from pathlib import Path

__all__ = ["digest", "digest_ahead", "quick_summary", "sha256_files"]

# onnx-ml.proto field numbers.
_MODEL_IR_VERSION, _MODEL_GRAPH, _MODEL_OPSET = 1, 7, 8
_OPSET_DOMAIN, _OPSET_VERSION = 1, 2
_GRAPH_NODE, _GRAPH_INITIALIZER = 1, 5
_NODE_ATTRIBUTE = 5
_ATTR_T, _ATTR_G, _ATTR_TENSORS, _ATTR_GRAPHS = 5, 6, 10, 11
_TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION = 13, 14
_ENTRY_KEY, _ENTRY_VALUE = 1, 2
_EXTERNAL = 1


class _Unsure(Exception):
    pass


def _varint(data, pos: int, end: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise _Unsure
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _fields(data, pos: int, end: int):
    """(field number, wire type, value) of one message's records; value is the varint, or
    the (start, end) of a length-delimited record."""
    while pos < end:
        key, pos = _varint(data, pos, end)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise _Unsure
        if wire == 0:
            value, pos = _varint(data, pos, end)
            yield number, wire, value
        elif wire == 2:
            size, pos = _varint(data, pos, end)
            if pos + size > end:
                raise _Unsure
            yield number, wire, (pos, pos + size)
            pos += size
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
            if pos > end:
                raise _Unsure
        else:
            raise _Unsure  # groups: not in ONNX
    if pos != end:
        raise _Unsure


def _once(seen: set, number: int) -> None:
    """A singular message field given twice is merged by protobuf: not read here."""
    if number in seen:
        raise _Unsure
    seen.add(number)


def _text(data, span) -> str:
    try:
        return bytes(data[span[0] : span[1]]).decode("utf-8")
    except UnicodeDecodeError:
        raise _Unsure from None


def _tensor(data, span, refs: dict[str, int]) -> None:
    location = 0
    entries: dict[str, str] = {}
    for number, wire, value in _fields(data, *span):
        if number == _TENSOR_DATA_LOCATION:
            if wire != 0 or value not in (0, _EXTERNAL):
                raise _Unsure
            location = value
        elif number == _TENSOR_EXTERNAL_DATA:
            if wire != 2:
                raise _Unsure
            key = val = ""
            for n, w, v in _fields(data, *value):
                if n in (_ENTRY_KEY, _ENTRY_VALUE):
                    if w != 2:
                        raise _Unsure
                    if n == _ENTRY_KEY:
                        key = _text(data, v)
                    else:
                        val = _text(data, v)
            entries[key] = val
    if location != _EXTERNAL or not entries.get("location"):
        return
    try:
        end = int(entries.get("offset", 0) or 0) + int(entries.get("length", 0) or 0)
    except ValueError:
        raise _Unsure from None
    name = entries["location"]
    refs[name] = max(refs.get(name, 0), end)


def _graph(data, span, refs: dict[str, int]) -> int:
    """Walk a graph as onnx._iter_tensors does (initializers, then node attributes' tensors
    and subgraphs); returns its number of nodes."""
    nodes = 0
    later = []
    for number, wire, value in _fields(data, *span):
        if number in (_GRAPH_NODE, _GRAPH_INITIALIZER) and wire != 2:
            raise _Unsure
        if number == _GRAPH_INITIALIZER:
            _tensor(data, value, refs)
        elif number == _GRAPH_NODE:
            nodes += 1
            later.append(value)
    for node in later:
        for number, wire, value in _fields(data, *node):
            if number != _NODE_ATTRIBUTE:
                continue
            if wire != 2:
                raise _Unsure
            seen: set[int] = set()
            for n, w, v in _fields(data, *value):
                if n in (_ATTR_T, _ATTR_G, _ATTR_TENSORS, _ATTR_GRAPHS):
                    if w != 2:
                        raise _Unsure
                    if n in (_ATTR_T, _ATTR_G):
                        _once(seen, n)
                    if n in (_ATTR_T, _ATTR_TENSORS):
                        _tensor(data, v, refs)
                    else:
                        _graph(data, v, refs)
    return nodes


def _summary(data) -> tuple[int | None, dict[str, int]]:
    ir_version = 0
    graph = None
    opset: int | None = None
    for number, wire, value in _fields(data, 0, len(data)):
        if number == _MODEL_IR_VERSION:
            if wire != 0:
                raise _Unsure
            ir_version = value - (1 << 64) if value >= 1 << 63 else value
        elif number == _MODEL_GRAPH:
            if wire != 2 or graph is not None:
                raise _Unsure
            graph = value
        elif number == _MODEL_OPSET:
            if wire != 2:
                raise _Unsure
            domain, version = "", 0
            for n, w, v in _fields(data, *value):
                if n == _OPSET_DOMAIN:
                    if w != 2:
                        raise _Unsure
                    domain = _text(data, v)
                elif n == _OPSET_VERSION:
                    if w != 0:
                        raise _Unsure
                    version = v - (1 << 64) if v >= 1 << 63 else v
            if opset is None and domain in ("", "ai.onnx"):
                opset = version
    refs: dict[str, int] = {}
    if ir_version <= 0 or graph is None or _graph(data, graph, refs) == 0:
        raise _Unsure  # refused: protobuf's parse words the message
    return opset, refs


def quick_summary(path: Path) -> tuple[int | None, dict[str, int]] | None:
    """(default-domain opset or None, external-data location -> bytes needed) of a model
    that certainly has a graph with nodes, read without its weights; None when unsure."""
    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            return _summary(data)
    except (_Unsure, OSError, ValueError, RecursionError):
        return None


# --------------------------------------------------------------------------- sha256 ahead


def sha256_files(files: list[Path]) -> str:
    """The sha256 of the files' bytes, one after the other."""
    h = hashlib.sha256()
    buf = bytearray(1 << 24)  # large reads: few GIL hand-overs when another thread runs Python
    view = memoryview(buf)
    for file in files:
        with open(file, "rb", buffering=0) as f:
            while n := f.readinto(buf):
                h.update(view[:n])
    return h.hexdigest()


class _Ahead(threading.Thread):
    def __init__(self, files: list[Path]):
        # A daemon: a process that stops early (a refused input) does not wait for it.
        super().__init__(name="priorbake-sha256", daemon=True)
        self.files = files
        self.value: str | None = None

    def run(self) -> None:
        try:
            self.value = sha256_files(self.files)
        except BaseException:  # noqa: BLE001 - digest() computes it again and raises there
            self.value = None


#: key (as the caller keys its files: path, mtime, size of each) -> the thread hashing them
_AHEAD: dict[tuple, _Ahead] = {}


def digest_ahead(key: tuple, files: list[Path]) -> None:
    """Start hashing ``files`` in a thread, for a later :func:`digest` with the same key."""
    if key not in _AHEAD:
        _AHEAD[key] = ahead = _Ahead(list(files))
        ahead.start()


def digest(key: tuple, files: list[Path]) -> str:
    """The sha256 of ``files``: the one started ahead with this key, else computed now."""
    ahead = _AHEAD.pop(key, None)
    if ahead is not None:
        ahead.join()
        if ahead.value is not None:
            return ahead.value
    return sha256_files(files)
