"""Single-view ONNX models described by a declarative spec (TOML).

A spec says how to feed the model (input names, channel order, value range or
mean/std, size policy) and what each output means (disparity, relative or
metric depth, normals in some axis frame, confidence with an activation).
Depth-Anything V2 (relative and metric) and StableNormal are built-in specs in
``priorbake/models/spec/builtin/``; a user's spec file runs the same way, with no new code.
The format is documented in ``priorbake/models/guide.md`` (``priorbake models --guide``) and checked against
``schemas/model-spec.schema.json``.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from priorbake.errors import InputError
from priorbake.geometry.normals import orient_normals
from priorbake.models.base import Batch, BatchResult, DepthKind, PriorModel, ViewPrediction
from priorbake.models.onnx import (
    OnnxModel,
    TensorSpec,
    check_contract,
    describe_tensors,
    open_session,
    weights_info,
)
from priorbake.models.preprocess import (
    InputPlan,
    InputPolicy,
    crop_to_view,
    make_tensor,
    plan_input,
    take_map,
    take_vectors,
)
from priorbake.resources import conforms, schema
from priorbake.scene.images import LoadedImage
from priorbake.scene.types import Scene

__all__ = [
    "DEPTH_OUTPUT_KINDS",
    "FRAMES",
    "ModelSpec",
    "OutputSpec",
    "SpecModel",
    "SpecPass",
    "builtin_specs",
    "frame_to_opencv",
    "load_spec",
    "parse_spec",
]

#: A spec's depth output kind -> the :class:`DepthKind` it gives the bake loop.
DEPTH_OUTPUT_KINDS = {
    "disparity": DepthKind.DISPARITY,
    "relative_depth": DepthKind.RELATIVE,
    "metric_depth": DepthKind.METRIC,
}

_ALIASES = {"opencv": "x_right_y_down_z_forward", "opengl": "x_right_y_up_z_viewer"}
_AXIS_SIGN = {"right": 1.0, "left": -1.0, "down": 1.0, "up": -1.0, "forward": 1.0, "viewer": -1.0}

#: Normal frames a spec may name: ``x_<right|left>_y_<down|up>_z_<forward|viewer>``,
#: plus ``opencv`` (x right, y down, z forward) and ``opengl`` (x right, y up, z toward the viewer).
FRAMES = ("opencv", "opengl") + tuple(
    f"x_{x}_y_{y}_z_{z}"
    for x in ("right", "left")
    for y in ("down", "up")
    for z in ("forward", "viewer")
)

_SCHEMA_FILE = "model-spec.schema.json"


def frame_to_opencv(frame: str) -> np.ndarray:
    """(3,) per-axis signs taking a vector in ``frame`` to the OpenCV camera frame."""
    name = _ALIASES.get(frame, frame)
    parts = name.split("_")
    if frame not in FRAMES or len(parts) != 6:
        raise InputError(f"normal frame {frame!r} is not one of {', '.join(FRAMES)}")
    return np.array([_AXIS_SIGN[parts[1]], _AXIS_SIGN[parts[3]], _AXIS_SIGN[parts[5]]], np.float32)


@dataclass(frozen=True)
class OutputSpec:
    """One output of a spec: ONNX name alternatives, accepted ranks, meaning."""

    kind: str
    names: tuple[str, ...]
    ranks: tuple[int, ...]
    scale: float = 1.0
    frame: str | None = None
    encoding: str = "signed"
    activation: str | None = None

    @property
    def role(self) -> str:
        """``depth``, ``normal`` or ``confidence``: at most one output per role."""
        return "depth" if self.kind in DEPTH_OUTPUT_KINDS else self.kind

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "kind": self.kind,
            "names": list(self.names),
            "ranks": list(self.ranks),
        }
        if self.role == "depth":
            d["scale"] = self.scale
        if self.kind == "normal":
            d["frame"] = self.frame
            d["encoding"] = self.encoding
        if self.kind == "confidence":
            d["activation"] = self.activation
        return d


@dataclass(frozen=True)
class ModelSpec:
    """A parsed, validated spec.

    ``source`` is the built-in name or the file path; ``sha256`` is over the
    spec file's bytes.
    """

    name: str
    kind: str
    description: str
    input_names: tuple[str, ...]
    policy: InputPolicy
    outputs: tuple[OutputSpec, ...]
    source: str
    sha256: str

    @property
    def depth_kind(self) -> DepthKind:
        for out in self.outputs:
            if out.role == "depth":
                return DEPTH_OUTPUT_KINDS[out.kind]
        return DepthKind.NONE

    def output(self, role: str) -> OutputSpec | None:
        return next((o for o in self.outputs if o.role == role), None)


# --------------------------------------------------------------------------- loading and validation


def _specs_dir():
    return resources.files("priorbake.models.spec") / "builtin"


def builtin_specs() -> list[str]:
    """Names of the specs shipped with priorbake, sorted."""
    return sorted(
        p.name[: -len(".toml")] for p in _specs_dir().iterdir() if p.name.endswith(".toml")
    )


def _schema() -> dict:
    return schema(_SCHEMA_FILE)


def load_spec(spec: str | Path) -> ModelSpec:
    """A built-in spec by name (``"depth-anything-v2"``) or a spec file (path)."""
    text = str(spec)
    is_path = (
        isinstance(spec, Path)
        or text.endswith(".toml")
        or "/" in text
        or "\\" in text
        or Path(text).is_file()
    )
    if not is_path:
        if text not in builtin_specs():
            raise InputError(
                f"unknown model {text!r}: built-in specs are {', '.join(builtin_specs())}; "
                "for another model pass its spec file with --spec FILE (see `priorbake models "
                "--guide`)"
            )
        raw = (_specs_dir() / f"{text}.toml").read_bytes()
        return parse_spec(raw, source=text)
    path = Path(spec)
    if not path.is_file():
        raise InputError(f"spec file not found: {path}; pass an existing TOML file with --spec")
    return parse_spec(path.read_bytes(), source=str(path))


def _schema_errors(data) -> list:
    """jsonschema's errors, sorted; only for a spec that is not certainly valid (importing
    jsonschema costs more than the rest of loading a spec)."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(_schema())
    return sorted(
        validator.iter_errors(data), key=lambda e: (list(map(str, e.absolute_path)), e.message)
    )


def _where(path) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def parse_spec(raw: bytes | str | dict, source: str = "<spec>") -> ModelSpec:
    """Parse and validate a spec (TOML bytes/str or an already-parsed dict).

    Every problem is an :class:`InputError` ``"spec SOURCE: FIELD: what is wrong"``.
    """
    if isinstance(raw, dict):
        data = raw
        digest = hashlib.sha256(json.dumps(raw, sort_keys=True).encode()).hexdigest()
    else:
        blob = raw.encode("utf-8") if isinstance(raw, str) else bytes(raw)
        digest = hashlib.sha256(blob).hexdigest()
        try:
            data = tomllib.loads(blob.decode("utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"spec {source}: not valid TOML: {exc}") from None

    errors = [] if conforms(data, _SCHEMA_FILE) else _schema_errors(data)
    if errors:
        import jsonschema  # imported already by _schema_errors

        err = jsonschema.exceptions.best_match(errors)
        where = _where(err.absolute_path)
        more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
        raise InputError(f"spec {source}: {where + ': ' if where else ''}{err.message}{more}")

    def fail(where: str, message: str):
        raise InputError(f"spec {source}: {where}: {message}")

    inp = data["input"]
    size = inp["size"]
    given = [k for k in ("width", "height", "long_side", "short_side") if k in size]
    if given not in (["width", "height"], ["long_side"], ["short_side"]):
        fail(
            "input.size",
            "give exactly one of width and height, long_side, short_side (got "
            f"{', '.join(given) or 'none'})",
        )
    lo, hi = inp.get("range", [0, 1])
    if not lo < hi:
        fail("input.range", f"expected [low, high] with low < high, got {[lo, hi]}")
    policy = InputPolicy(
        layout=inp.get("layout", "nchw"),
        channels=inp.get("channels", "rgb"),
        value_range=(float(lo), float(hi)),
        mean=tuple(float(v) for v in inp["mean"]) if "mean" in inp else None,
        std=tuple(float(v) for v in inp["std"]) if "std" in inp else None,
        mode=size.get("mode", "resize"),
        width=size.get("width"),
        height=size.get("height"),
        long_side=size.get("long_side"),
        short_side=size.get("short_side"),
        multiple_of=size.get("multiple_of", 1),
        interpolation=size.get("interpolation", "cubic"),
        pad_value=float(size.get("pad_value", 0.0)),
    )

    outputs = []
    seen: dict[str, int] = {}
    for k, out in enumerate(data["outputs"]):
        kind = out["kind"]
        role = "depth" if kind in DEPTH_OUTPUT_KINDS else kind
        allowed = {
            "depth": {"scale"},
            "normal": {"frame", "encoding"},
            "confidence": {"activation"},
        }[role]
        for key in ("scale", "frame", "encoding", "activation"):
            if key in out and key not in allowed:
                fail(f"outputs[{k}].{key}", f"not used by kind {kind!r} (only by {_users_of(key)})")
        if role in seen:
            fail(
                f"outputs[{k}].kind",
                f"a second {role} output ({kind!r}); outputs[{seen[role]}] is already the {role}",
            )
        seen[role] = k
        outputs.append(
            OutputSpec(
                kind=kind,
                names=tuple(out["names"]),
                ranks=tuple(out["ranks"]),
                scale=float(out.get("scale", 1.0)),
                frame=out.get("frame"),
                encoding=out.get("encoding", "signed"),
                activation=out.get("activation"),
            )
        )
    if "depth" not in seen and "normal" not in seen:
        fail(
            "outputs", "needs a depth (disparity, relative_depth, metric_depth) or a normal output"
        )
    return ModelSpec(
        name=data["name"],
        kind=data["kind"],
        description=data.get("description", ""),
        input_names=tuple(inp["names"]),
        policy=policy,
        outputs=tuple(outputs),
        source=source,
        sha256=digest,
    )


def _users_of(key: str) -> str:
    return {
        "scale": "disparity, relative_depth, metric_depth",
        "frame": "normal",
        "encoding": "normal",
        "activation": "confidence",
    }[key]


# --------------------------------------------------------------------------- the model


def _activate(x: np.ndarray, activation: str | None) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        if activation == "exp":
            return np.exp(x)
        if activation == "1+exp":
            return 1.0 + np.exp(x)
        if activation == "sigmoid":
            return 1.0 / (1.0 + np.exp(-x))
    return x


@dataclass
class SpecPass:
    """A spec model's record of one pass (``BatchResult.state``): what ``run`` hands ``finish``.

    ``outputs``: view index -> (the session's raw outputs, the view's input plan);
    ``finish`` consumes it (leaves it empty).
    """

    outputs: dict[int, tuple[dict[str, np.ndarray], InputPlan]] = field(default_factory=dict)


class SpecModel(PriorModel[SpecPass]):
    """A single-view ONNX model run from a :class:`ModelSpec`, one view per pass.

    Attributes:
        name, kind, depth_kind: as :class:`PriorModel` (from the spec).
        spec: the parsed spec.
        session: the :class:`OnnxModel`.
        roles: role (``image``, ``depth``, ``normal``, ``confidence``) -> ONNX name.
    """

    def __init__(self, spec: ModelSpec, session: OnnxModel):
        self.spec = spec
        self.session = session
        self.name = spec.name
        self.kind = spec.kind
        self.depth_kind = spec.depth_kind
        self.roles = check_contract(
            session,
            [TensorSpec("image", spec.input_names, (4,))],
            [TensorSpec(o.role, o.names, o.ranks) for o in spec.outputs],
            contract=f"{spec.name} spec ({spec.source})",
        )
        image = session.inputs[self.roles["image"]]
        extra = [n for n in session.inputs if n != image.name]
        if extra:
            raise InputError(
                f"{session.path} needs inputs the {spec.name} spec does not feed: "
                f"{describe_tensors({n: session.inputs[n] for n in extra})}; export it with one "
                "image input"
            )
        if spec.policy.layout == "nchw":
            batch, chans, h, w = image.shape
        else:
            batch, h, w, chans = image.shape
        if isinstance(chans, int) and chans != 3:
            raise InputError(
                f"{session.path}: input {image.describe()} has {chans} channels where the "
                f"{spec.name} "
                f"spec ({spec.policy.layout}) feeds 3; fix input.layout in the spec or the export"
            )
        if isinstance(batch, int) and batch != 1:
            raise InputError(
                f"{session.path}: input {image.describe()} has a static batch of {batch}; "
                f"export it with batch 1 or a dynamic batch axis"
            )
        self._onnx_hw = (h, w)

    @classmethod
    def load(
        cls,
        spec: str | Path | ModelSpec,
        weights: str | Path,
        device: str = "auto",
        *,
        threads: int | None = None,
    ) -> SpecModel:
        """Parse ``spec`` (built-in name, TOML path, or a :class:`ModelSpec`), open ``weights``."""
        parsed = spec if isinstance(spec, ModelSpec) else load_spec(spec)
        return cls(parsed, open_session(weights, device, threads=threads))

    @property
    def fallback_message(self) -> str | None:
        return self.session.fallback_message

    @property
    def static_input_size(self) -> tuple[int, int] | None:
        """(w, h) when the ONNX input is static, else None (it depends on the view)."""
        h, w = self._onnx_hw
        return (w, h) if isinstance(w, int) and isinstance(h, int) else None

    def input_plan(self, view_size: tuple[int, int]) -> InputPlan:
        """Network size and content box for a view of ``view_size`` (w, h)."""
        return plan_input(self.spec.policy, self._onnx_hw, view_size)

    @property
    def runs_on_cpu(self) -> bool:
        return self.session is None or self.session.provider == "CPUExecutionProvider"

    def attrs(self) -> dict:
        image = self.session.inputs[self.roles["image"]]
        static = self.static_input_size
        return {
            "model": self.name,
            "weights": weights_info(self.session.path),
            "runtime": self.session.runtime_attrs(),
            "preprocess": {
                **self.spec.policy.to_dict(),
                "input": image.name,
                "input_shape": [d if isinstance(d, int) else None for d in image.shape],
                "input_dtype": np.dtype(image.dtype).name,
                # static exports always get this size; dynamic ones get the
                # size the policy gives each view's own size
                "input_size": list(static) if static else None,
            },
            "options": {
                "spec": self.spec.source,
                "spec_sha256": self.spec.sha256,
                "outputs": {o.role: o.to_dict() for o in self.spec.outputs},
            },
            "outputs": {o.role: self.roles[o.role] for o in self.spec.outputs},
        }

    def predict(
        self, rgb: np.ndarray, K: np.ndarray, size: tuple[int, int] | None = None
    ) -> ViewPrediction:
        """Run one view.

        Args:
            rgb: (H, W, 3) float32 RGB in [0, 1].
            K: (3, 3) intrinsics at ``size``.
            size: (w, h) of the maps to return; the image's size by default.
        Returns:
            :class:`ViewPrediction` with maps at ``size``; normals in the OpenCV
            camera frame, unit, facing the camera.
        """
        tensor, plan = self._tensor(rgb)
        return self._prediction(self._infer(tensor), plan, K, size or plan_size(rgb))

    def _tensor(self, rgb: np.ndarray) -> tuple[np.ndarray, InputPlan]:
        rgb = np.asarray(rgb)
        plan = self.input_plan(plan_size(rgb))
        return make_tensor(rgb, self.spec.policy, plan), plan

    def _infer(self, tensor: np.ndarray) -> dict[str, np.ndarray]:
        names = [self.roles[o.role] for o in self.spec.outputs]
        return self.session.run({self.roles["image"]: tensor}, names)

    def _prediction(self, raw: dict, plan: InputPlan, K: np.ndarray, size) -> ViewPrediction:
        size = tuple(int(v) for v in size)
        pred = ViewPrediction()
        for out in self.spec.outputs:
            name = self.roles[out.role]
            if out.role == "depth":
                m = take_map(raw[name], name)
                if out.scale != 1.0:
                    m = m * np.float32(out.scale)
                pred.depth_model = crop_to_view(m, plan, size)
            elif out.role == "confidence":
                m = _activate(take_map(raw[name], name).astype(np.float32), out.activation)
                pred.confidence_raw = crop_to_view(m, plan, size)
            else:
                n = take_vectors(raw[name], name).astype(np.float32)
                if out.encoding == "unsigned":
                    n = n * np.float32(2.0) - np.float32(1.0)
                assert out.frame is not None  # the spec schema requires a normal output's frame
                n = n * frame_to_opencv(out.frame)
                pred.normal = _unit_facing(crop_to_view(n, plan, size), K)
        return pred

    # The bake loop calls prepare in its decode threads and finish in its
    # writer thread, so that only session.run stays on the model's path.

    def prepare(
        self, scene: Scene, batch: Batch, images: dict[int, LoadedImage]
    ) -> dict[int, tuple[np.ndarray, InputPlan]]:
        return {i: self._tensor(images[i].rgb) for i in batch.run}

    def run(
        self,
        scene: Scene,
        batch: Batch,
        images: dict[int, tuple[np.ndarray, InputPlan]] | dict[int, LoadedImage],
    ) -> BatchResult[SpecPass]:
        before = self.session.seconds_in_run
        state = SpecPass()
        for i in batch.run:
            item = images[i]
            tensor, plan = item if isinstance(item, tuple) else self._tensor(item.rgb)
            state.outputs[i] = (self._infer(tensor), plan)
        return BatchResult(
            predictions={}, seconds_in_model=self.session.seconds_in_run - before, state=state
        )

    def finish(
        self, scene: Scene, batch: Batch, result: BatchResult[SpecPass]
    ) -> BatchResult[SpecPass]:
        if result.state is None:
            return result
        outputs, result.state.outputs = result.state.outputs, {}
        for i, (raw, plan) in outputs.items():
            view = scene.views[i]
            result.predictions[i] = self._prediction(raw, plan, view.K, view.size)
        return result

    def close(self) -> None:
        self.session.close()


def plan_size(rgb: np.ndarray) -> tuple[int, int]:
    """(w, h) of an (H, W, 3) image."""
    return (int(rgb.shape[1]), int(rgb.shape[0])) if rgb.ndim == 3 else (0, 0)


def _unit_facing(normal: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> unit length (NaN where the vector vanishes), facing the camera."""
    n = np.ascontiguousarray(normal, dtype=np.float32)
    length = np.sqrt(np.einsum("hwc,hwc->hw", n, n))
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(length > 1e-12, np.float32(1.0) / length, np.float32(np.nan)).astype(
            np.float32
        )
    n = n * inv[..., None]
    return orient_normals(n, K)
