"""ONNX Runtime sessions: providers, pre-load checks, I/O contracts, weights provenance.

Everything that opens an ``.onnx`` file goes through :func:`open_session`, so
that every model gets the same checks before onnxruntime sees the file (the
file exists, parses as ONNX, its external-data files are beside it), the same
report of which execution provider really runs it, and the same float16
handling. :func:`check_contract` finds a model's tensors by name (never by
position) and checks rank and dtype, failing with one message that lists what
was expected and what the file has.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from priorbake.errors import InputError, ShapeError
from priorbake.models.onnxfile import digest, digest_ahead, quick_summary

if TYPE_CHECKING:
    import onnxruntime as ort

__all__ = [
    "DEVICES",
    "OnnxModel",
    "RUNTIME_DISTRIBUTIONS",
    "TensorInfo",
    "TensorSpec",
    "check_contract",
    "describe_tensors",
    "external_data_files",
    "hash_weights_ahead",
    "import_onnxruntime",
    "installed_runtimes",
    "open_session",
    "providers_for",
    "runtime_summary",
    "weights_info",
]

#: ``--device`` choices.
DEVICES = ("auto", "cpu", "cuda", "tensorrt", "coreml", "dml")

_CPU = "CPUExecutionProvider"

_DEVICE_PROVIDERS = {
    "cpu": [_CPU],
    "cuda": ["CUDAExecutionProvider", _CPU],
    "tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", _CPU],
    "coreml": ["CoreMLExecutionProvider", _CPU],
    "dml": ["DmlExecutionProvider", _CPU],
}

# TensorRT is left out of "auto": it builds an engine per input shape (minutes
# for a ViT-L, again for every new size of a dynamic model), which a user asks
# for with --device tensorrt, not by accident.
_AUTO_ORDER = ["CUDAExecutionProvider", "CoreMLExecutionProvider", "DmlExecutionProvider", _CPU]

_ORT_DTYPES: dict[str, np.dtype] = {
    "tensor(float)": np.dtype(np.float32),
    "tensor(float16)": np.dtype(np.float16),
    "tensor(double)": np.dtype(np.float64),
    "tensor(int64)": np.dtype(np.int64),
    "tensor(int32)": np.dtype(np.int32),
    "tensor(int16)": np.dtype(np.int16),
    "tensor(int8)": np.dtype(np.int8),
    "tensor(uint8)": np.dtype(np.uint8),
    "tensor(uint16)": np.dtype(np.uint16),
    "tensor(bool)": np.dtype(np.bool_),
}


@dataclass(frozen=True)
class TensorInfo:
    """A model input or output as the file declares it.

    ``shape`` holds ints for static axes and a str (symbolic name) or None for
    dynamic ones.
    """

    name: str
    shape: tuple[int | str | None, ...]
    dtype: np.dtype

    @property
    def rank(self) -> int:
        return len(self.shape)

    def describe(self) -> str:
        dims = ",".join("?" if d is None else str(d) for d in self.shape)
        return f"{self.name} [{dims}] {np.dtype(self.dtype).name}"


@dataclass(frozen=True)
class TensorSpec:
    """What a model contract expects of one tensor (``role``: ``"image"``, ``"depth"``...)."""

    role: str
    names: tuple[str, ...]
    ranks: tuple[int, ...]
    dtypes: tuple[str, ...] = ("float32", "float16")

    def describe(self) -> str:
        names = "|".join(self.names)
        ranks = "|".join(str(r) for r in self.ranks)
        return f"name {names}, rank {ranks}, dtype {'|'.join(self.dtypes)}"


def describe_tensors(tensors: dict[str, TensorInfo]) -> str:
    """``"a [1,3,?,?] float32, b [1,?,?] float32"``, or ``"none"``."""
    return ", ".join(t.describe() for t in tensors.values()) or "none"


#: The distributions that provide the ``onnxruntime`` module; exactly one should be installed.
RUNTIME_DISTRIBUTIONS = ("onnxruntime", "onnxruntime-gpu")


def installed_runtimes() -> list[tuple[str, str]]:
    """(distribution, version) of each installed onnxruntime distribution."""
    from importlib import metadata

    found = []
    for dist in RUNTIME_DISTRIBUTIONS:
        try:
            found.append((dist, metadata.version(dist)))
        except metadata.PackageNotFoundError:
            continue
    return found


def import_onnxruntime() -> ModuleType:
    """The ``onnxruntime`` module, or an :class:`InputError` that says how to install one."""
    import importlib.util

    from priorbake.entry import interrupt_cause

    try:
        import onnxruntime
    except ImportError as exc:
        # Ctrl-C or SIGTERM inside the extension's initialisation surfaces as ImportError.
        cause = interrupt_cause(exc)
        if cause is not None:
            raise cause from None
        if importlib.util.find_spec("onnxruntime") is not None:
            raise InputError(
                f"onnxruntime is installed but does not import ({exc}); reinstall one "
                "distribution: pip install --force-reinstall 'priorbake[cpu]' (or [gpu])"
            ) from None
        raise InputError(
            "onnxruntime is not installed: pip install 'priorbake[cpu]' (or 'priorbake[gpu]' "
            "for CUDA); plane sweep runs without it"
        ) from None
    return onnxruntime


def runtime_summary() -> str:
    """One line: which onnxruntime distribution is active and its providers.

    Both distributions installed side by side share one module, so which one
    answers depends on install order; the line says so and how to fix it.
    """
    dists = installed_runtimes()
    if not dists:
        return "onnxruntime: not installed (pip install 'priorbake[cpu]' or 'priorbake[gpu]')"
    ort = import_onnxruntime()
    line = (
        f"onnxruntime {ort.__version__} ({', '.join(f'{d} {v}' for d, v in dists)}): "
        f"providers {', '.join(ort.get_available_providers())}"
    )
    if len(dists) > 1:
        line += (
            "; both distributions are installed and share one module: keep one "
            "(pip uninstall -y onnxruntime onnxruntime-gpu, then install 'priorbake[gpu]')"
        )
    return line


def providers_for(device: str) -> list[str]:
    """Execution providers to request for ``--device``, best first.

    ``auto`` is whatever this onnxruntime build has, best first (TensorRT only
    when asked for by name). An unknown device is an :class:`InputError`.
    """
    if device == "auto":
        ort = import_onnxruntime()
        available = set(ort.get_available_providers())
        return [p for p in _AUTO_ORDER if p in available] or [_CPU]
    if device not in _DEVICE_PROVIDERS:
        raise InputError(
            f"--device {device!r} is not one of {', '.join(DEVICES)}; pick one of those"
        )
    return list(_DEVICE_PROVIDERS[device])


class OnnxModel:
    """An open onnxruntime session with its I/O description.

    Attributes:
        path: the ``.onnx`` file.
        inputs, outputs: name -> :class:`TensorInfo`, in the file's order.
        provider: the execution provider that really runs the model.
        requested: the providers asked for, best first.
        device: the ``--device`` value it was opened with.
        fallback_message: set when the requested device is not the one
            running (e.g. CUDA missing), None otherwise.
        opset: the graph's default-domain opset, or None if unknown.
        seconds_in_run: total wall time spent inside ``session.run``.
    """

    def __init__(
        self,
        path: Path,
        session: ort.InferenceSession,
        *,
        device: str,
        requested: list[str],
        fallback_message: str | None,
        opset: int | None,
    ):
        self.path = Path(path)
        self.session = session
        self.device = device
        self.requested = list(requested)
        self.fallback_message = fallback_message
        self.opset = opset
        self.provider = session.get_providers()[0]
        self.inputs = {i.name: _tensor_info(i) for i in session.get_inputs()}
        self.outputs = {o.name: _tensor_info(o) for o in session.get_outputs()}
        self.seconds_in_run = 0.0
        self.runs = 0

    def run(
        self, feeds: dict[str, np.ndarray], output_names: list[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Run the session once.

        Float feeds are cast to the input's dtype (a float16 model gets
        float16); floating outputs come back as float32. A feed whose rank or
        static axes disagree with the file is a :class:`ShapeError`.
        """
        prepared = {}
        for name, value in feeds.items():
            info = self.inputs.get(name)
            if info is None:
                raise ShapeError(
                    f"{self.path.name}: no input named {name!r}; the file has inputs "
                    f"{describe_tensors(self.inputs)}"
                )
            arr = np.asarray(value)
            if arr.ndim != info.rank or any(
                isinstance(d, int) and d != s for d, s in zip(info.shape, arr.shape, strict=False)
            ):
                raise ShapeError(
                    f"{self.path.name}: input {info.describe()} fed shape "
                    f"{list(arr.shape)} {arr.dtype}"
                )
            if arr.dtype != info.dtype and arr.dtype.kind == "f" and info.dtype.kind == "f":
                arr = arr.astype(info.dtype)
            prepared[name] = np.ascontiguousarray(arr)
        names = list(output_names) if output_names is not None else list(self.outputs)
        t0 = time.perf_counter()
        values = self.session.run(names, prepared)
        self.seconds_in_run += time.perf_counter() - t0
        self.runs += 1
        out = {}
        for name, value in zip(names, values, strict=True):
            value = np.asarray(value)
            if value.dtype.kind == "f" and value.dtype != np.float32:
                value = value.astype(np.float32)
            out[name] = value
        return out

    def runtime_attrs(self) -> dict:
        """Provenance of the runtime: onnxruntime version, providers, opset."""
        ort = import_onnxruntime()

        return {
            "onnxruntime": ort.__version__,
            "provider": self.provider,
            "providers_requested": list(self.requested),
            "opset": self.opset,
        }

    def close(self) -> None:
        self.session = None


def _tensor_info(arg) -> TensorInfo:
    shape = tuple(d if isinstance(d, int | str) or d is None else None for d in (arg.shape or ()))
    dtype = _ORT_DTYPES.get(arg.type, np.dtype(object))
    return TensorInfo(arg.name, shape, dtype)


# --------------------------------------------------------------------------- pre-load checks


def _onnx_pb():
    """onnx's generated protobuf classes (``ModelProto``, ``TensorProto``).

    ``import onnx`` costs about a second here, nearly all of it the ml_dtypes
    extension, which these checks never use; the generated module needs only
    protobuf, so it is loaded on its own unless onnx is already imported. The
    classes are the same ones ``import onnx`` gives later (protobuf keeps one
    class per message name).
    """
    if "onnx" in sys.modules:
        return sys.modules["onnx"]
    cached = sys.modules.get("_priorbake_onnx_pb2")
    if cached is not None:
        return cached
    spec = importlib.util.find_spec("onnx")
    file = Path(spec.origin).parent / "onnx_ml_pb2.py" if spec and spec.origin else None
    if file is None or not file.is_file():
        import onnx

        return onnx
    module_spec = importlib.util.spec_from_file_location("_priorbake_onnx_pb2", file)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    sys.modules["_priorbake_onnx_pb2"] = module
    return module


def _load_proto(path: Path):
    """Parse the graph without its external data; InputError if it is not ONNX."""
    from google.protobuf.message import DecodeError

    try:
        proto = _onnx_pb().ModelProto()
        proto.ParseFromString(path.read_bytes())
    except DecodeError as exc:
        raise InputError(
            f"{path} is not an ONNX model: {exc}; pass the .onnx file with --weights"
        ) from None
    except Exception as exc:  # noqa: BLE001 - anything the parser refuses is "not ONNX" to the user
        raise InputError(
            f"{path} is not an ONNX model: {type(exc).__name__}: {exc}; pass the .onnx file with "
            "--weights"
        ) from None
    if proto.ir_version <= 0 or not proto.HasField("graph") or not proto.graph.node:
        raise InputError(
            f"{path} is not an ONNX model: it has no graph; pass the .onnx file with --weights"
        )
    return proto


def _iter_tensors(graph):
    yield from graph.initializer
    for node in graph.node:
        for attr in node.attribute:
            if attr.HasField("t"):
                yield attr.t
            yield from attr.tensors
            if attr.HasField("g"):
                yield from _iter_tensors(attr.g)
            for sub in attr.graphs:
                yield from _iter_tensors(sub)


def _external_refs(proto) -> dict[str, int]:
    """External-data location -> the bytes the model needs from it (max offset + length)."""
    external = _onnx_pb().TensorProto.EXTERNAL
    refs: dict[str, int] = {}
    for tensor in _iter_tensors(proto.graph):
        if tensor.data_location != external:
            continue
        entries = {e.key: e.value for e in tensor.external_data}
        location = entries.get("location")
        if not location:
            continue
        end = int(entries.get("offset", 0) or 0) + int(entries.get("length", 0) or 0)
        refs[location] = max(refs.get(location, 0), end)
    return refs


def _check_external(path: Path, refs: dict[str, int]) -> list[Path]:
    files = []
    for location, needed in sorted(refs.items()):
        file = path.parent / location
        if not file.is_file():
            raise InputError(
                f"{path.name} keeps its weights in {location}, which is missing: put {file} "
                f"beside {path.name} (see `priorbake models --guide`)"
            )
        size = file.stat().st_size
        if needed > size:
            raise InputError(
                f"{file} is truncated: {path.name} needs {needed} bytes, the file has {size}; "
                f"download or export it again"
            )
        files.append(file)
    return files


def _check_exists(path: Path) -> None:
    if not path.is_file():
        raise InputError(
            f"weights not found: {path}; put the ONNX file there or pass --weights (see "
            "`priorbake models --guide`)"
        )


def _opset(proto) -> int | None:
    for entry in proto.opset_import:
        if entry.domain in ("", "ai.onnx"):
            return int(entry.version)
    return None


# key of the .onnx file -> its external-data files, so weights_info parses once
_EXTERNAL_CACHE: dict[tuple, list[Path]] = {}
_SHA_CACHE: dict[tuple, str] = {}


def _file_key(path: Path) -> tuple:
    st = path.stat()
    return (str(path.resolve()), st.st_mtime_ns, st.st_size)


def _summary(path: Path) -> tuple[int | None, list[Path], bool]:
    """(opset, external-data files (checked), whether protobuf parsed the file).

    Read off the wire format where that is certain (onnxfile.quick_summary: no copy of
    the weights), else parsed. A file read that way that is refused later is parsed
    then, so that protobuf's refusal comes first, as when every file was parsed.
    """
    quick = quick_summary(path)
    if quick is None:
        proto = _load_proto(path)
        return _opset(proto), _check_external(path, _external_refs(proto)), True
    try:
        return quick[0], _check_external(path, quick[1]), False
    except InputError:
        _load_proto(path)
        raise


def external_data_files(path: str | Path) -> list[Path]:
    """The external-data files a model references, sorted; checked to exist."""
    path = Path(path)
    _check_exists(path)
    key = _file_key(path)
    if key not in _EXTERNAL_CACHE:
        _EXTERNAL_CACHE[key] = _summary(path)[1]
    return list(_EXTERNAL_CACHE[key])


def weights_info(path: str | Path) -> dict:
    """``{"file", "sha256", "bytes"}`` of a model and its external data.

    The sha256 runs over the ``.onnx`` file, then its external-data files
    sorted by name; it is computed once per process for a given (path, mtime,
    size) of every file involved.
    """
    path = Path(path)
    files = [path, *external_data_files(path)]
    key = tuple(_file_key(f) for f in files)
    if key not in _SHA_CACHE:
        _SHA_CACHE[key] = digest(key, files)
    return {"file": path.name, "sha256": _SHA_CACHE[key], "bytes": sum(k[2] for k in key)}


def hash_weights_ahead(path: str | Path) -> None:
    """Start :func:`weights_info`'s sha256 of a model in a thread (see onnxfile); nothing
    when the file is missing or not certainly readable (the checks then say why)."""
    path = Path(path)
    quick = quick_summary(path) if path.is_file() else None
    if quick is None:
        return
    # As _check_external lists them: sorted by location.
    files = [path, *(path.parent / location for location in sorted(quick[1]))]
    if all(f.is_file() for f in files):
        key = tuple(_file_key(f) for f in files)
        if key not in _SHA_CACHE:
            digest_ahead(key, files)


# --------------------------------------------------------------------------- sessions


def open_session(
    path: str | Path, device: str = "auto", *, threads: int | None = None
) -> OnnxModel:
    """Open an ONNX model for inference on ``device`` (one of :data:`DEVICES`).

    Checks before loading: the file exists, parses as ONNX, and its
    external-data files are beside it and long enough. After loading, the
    active provider is compared with the request; ``fallback_message`` says
    when they differ.
    """
    ort = import_onnxruntime()

    path = Path(path)
    requested = providers_for(device)
    _check_exists(path)
    opset, _EXTERNAL_CACHE[_file_key(path)], parsed = _summary(path)

    available = set(ort.get_available_providers())
    usable = [p for p in requested if p in available] or [_CPU]
    options = ort.SessionOptions()
    # onnxruntime's own warnings would go straight to the terminal; the
    # fallback is reported through fallback_message instead.
    options.log_severity_level = 3
    if threads is not None:
        options.intra_op_num_threads = int(threads)
    # onnxruntime's pool threads spin for new work after every run; between the
    # runs of a bake that spinning took ~45 ms of CPU a view from the decode and
    # writer threads (bench/bench_bake.py). Within a run they still spin.
    options.add_session_config_entry("session.force_spinning_stop", "1")
    error = None
    try:
        session = ort.InferenceSession(str(path), sess_options=options, providers=usable)
    except Exception as exc:  # noqa: BLE001 - decide below whether CPU can still run it
        if not parsed:
            _load_proto(path)  # a file protobuf refuses is "not an ONNX model", as before
        if usable == [_CPU]:
            raise InputError(
                f"{path}: onnxruntime cannot load this model: {_one_line(exc)}"
            ) from None
        error = _one_line(exc)
        try:
            session = ort.InferenceSession(str(path), sess_options=options, providers=[_CPU])
        except Exception as exc2:  # noqa: BLE001
            raise InputError(
                f"{path}: onnxruntime cannot load this model: {_one_line(exc2)}"
            ) from None

    active = session.get_providers()[0]
    fallback = None
    if active != requested[0]:
        why = "is not available" if requested[0] not in available else "failed to start"
        if error:
            why += f" ({error})"
        fallback = f"{device} requested but {requested[0]} {why}: running on {active}"
    return OnnxModel(
        path, session, device=device, requested=requested, fallback_message=fallback, opset=opset
    )


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] + ("..." if len(text) > 300 else "")


# --------------------------------------------------------------------------- contracts


def check_contract(
    model: OnnxModel,
    inputs: list[TensorSpec],
    outputs: list[TensorSpec],
    *,
    contract: str | None = None,
) -> dict[str, str]:
    """Find each role's tensor by name and check its rank and dtype.

    Returns role -> the name the file uses. Every failing role goes into one
    :class:`InputError` that says what was expected and lists what the file
    has. ``contract`` names the model family in that message.
    """
    found: dict[str, str] = {}
    problems: list[str] = []
    for side, specs, tensors in (
        ("input", inputs, model.inputs),
        ("output", outputs, model.outputs),
    ):
        for spec in specs:
            name = next((n for n in spec.names if n in tensors), None)
            if name is None:
                problems.append(f"{side} {spec.role}: expected {spec.describe()}; no such name")
                continue
            info = tensors[name]
            bad = []
            if info.rank not in spec.ranks:
                bad.append(f"rank {info.rank}")
            if np.dtype(info.dtype).name not in spec.dtypes:
                bad.append(f"dtype {np.dtype(info.dtype).name}")
            if bad:
                problems.append(
                    f"{side} {spec.role}: expected {spec.describe()}; {name} has "
                    f"{' and '.join(bad)}"
                )
                continue
            found[spec.role] = name
    if problems:
        what = f"the {contract} contract" if contract else "the expected contract"
        raise InputError(
            f"{model.path} does not match {what}: {'; '.join(problems)}. "
            f"The file has inputs: {describe_tensors(model.inputs)}; "
            f"outputs: {describe_tensors(model.outputs)}"
        )
    return found
