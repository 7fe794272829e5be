"""The models priorbake knows by name, and where their weights are expected."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from priorbake.errors import InputError
from priorbake.models.base import PriorModel

__all__ = ["MODELS", "ModelInfo", "check_weights", "default_weights", "load_model"]


@dataclass(frozen=True)
class ModelInfo:
    name: str
    kind: str
    needs_weights: bool
    summary: str


MODELS: dict[str, ModelInfo] = {
    info.name: info
    for info in (
        ModelInfo(
            "vggt", "multiview", True, "VGGT multi-view depth with confidence (public ONNX export)"
        ),
        ModelInfo(
            "depth-anything-v2", "monocular", True, "Depth-Anything V2, relative (disparity)"
        ),
        ModelInfo("depth-anything-v2-metric", "monocular", True, "Depth-Anything V2, metric depth"),
        ModelInfo(
            "stablenormal", "monocular", True, "StableNormal turbo, normals (one ONNX graph)"
        ),
        ModelInfo(
            "planesweep", "multiview", False, "plane-sweep stereo over the posed images, no weights"
        ),
    )
}


def default_weights(name: str, models_dir: str | Path | None = None) -> Path:
    """``<models-dir>/<name>.onnx``; the folder is PRIORBAKE_MODELS or ./models."""
    folder = Path(models_dir or os.environ.get("PRIORBAKE_MODELS") or "models")
    return folder / f"{name}.onnx"


def check_weights(
    name: str, weights: str | Path | None = None, spec: str | Path | None = None
) -> Path | None:
    """The weights a model would load, checked as loading checks them first (there, an
    ONNX file, its external data whole), without opening a session; None for plane sweep.

    A driver calls it before it hands a bake to workers, so that a missing or broken
    file is one line here rather than each worker's failure.
    """
    if name == "planesweep" and spec is None:
        return None
    from priorbake.models.onnx import external_data_files

    path = Path(weights) if weights else default_weights(name)
    external_data_files(path)
    return path


def load_model(
    name: str,
    *,
    weights: str | Path | None = None,
    device: str = "auto",
    spec: str | Path | None = None,
    options: dict | None = None,
    hash_ahead: bool = False,
) -> PriorModel:
    """A ready model: ``name`` is a known model or, with ``spec``, any name for a spec model.

    ``options`` holds model options (``max_frames``, ``context`` for VGGT;
    ``num_planes``, ``neighbours``, ``resolution`` for plane sweep). ``hash_ahead``: a
    caller that will record the weights' provenance starts their sha256 now, beside
    onnxruntime's loading of them.
    """
    options = {k: v for k, v in (options or {}).items() if v is not None}
    if spec is None and name not in MODELS:
        known = ", ".join(sorted(MODELS))
        raise InputError(
            f"--model: unknown model '{name}' (known: {known}); for another single-view model pass --spec FILE"
        )
    if name == "planesweep" and spec is None:
        from priorbake.models.planesweep.model import PlaneSweepModel

        return PlaneSweepModel(**options)
    path = Path(weights) if weights else default_weights(name)
    if hash_ahead:
        from priorbake.models.onnx import hash_weights_ahead

        hash_weights_ahead(path)
    if name == "vggt" and spec is None:
        from priorbake.models.vggt.model import VGGTModel

        return VGGTModel.load(path, device=device, **options)
    from priorbake.models.spec.model import SpecModel

    model = SpecModel.load(spec or name, path, device=device)
    if spec is not None:
        model.name = name
    return model
