"""VGGT: multi-view depth with confidence and cameras from an ONNX export.

The public export (``input_images`` [S, 3, 518, 518], RGB in [0, 1]) takes
VGGT's "pad" preprocessing; exports with a dynamic height take "crop"
preprocessing (both, and their exact inverse, in
:mod:`priorbake.models.vggt.preprocess`).

Outputs are found by name: ``depth`` [1, S, H, W, 1], ``depth_conf``
[1, S, H, W] (raw ``1 + exp(x)``), ``pose_enc`` [1, S, 9]; a missing leading
batch axis or trailing channel is accepted. ``pose_enc`` = (t, quaternion
xyzw, fov_h, fov_w) of an OpenCV ``cam_from_world`` [R(q) | t]
(:func:`decode_pose_enc`); the bake loop fits one Sim(3) per pass from those
camera centres to the scene's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from priorbake.bake.align import ALIGNMENT_MODES
from priorbake.checks import check_shape
from priorbake.errors import InputError, ShapeError
from priorbake.models.base import Batch, BatchResult, DepthKind, PriorModel, ViewPrediction
from priorbake.models.onnx import OnnxModel, TensorSpec, check_contract, open_session, weights_info
from priorbake.models.vggt.preprocess import (
    PATCH,
    PREPROCESS_MODES,
    VGGT_SIZE,
    Placement,
    place_batch,
    unplace,
)
from priorbake.models.vggt.windows import plan_windows
from priorbake.scene.images import LoadedImage
from priorbake.scene.types import Scene

__all__ = [
    "DEFAULT_MAX_FRAMES",
    "PassLayout",
    "VGGTModel",
    "VggtPass",
    "decode_pose_enc",
    "frames_first",
    "input_layout",
    "quat_to_rotation",
]

#: Frames per forward pass when ``--max-frames`` is not given: about 7 GB on
#: an H100 by the ~21 GB-per-100-frames figure, so it fits 12 GB cards.
DEFAULT_MAX_FRAMES = 32

_INPUT = TensorSpec("images", ("input_images",), (4,))
_OUTPUTS = (
    TensorSpec("depth", ("depth",), (5, 4, 3)),
    TensorSpec("depth_conf", ("depth_conf",), (4, 3)),
)
_POSE = TensorSpec("pose_enc", ("pose_enc",), (3, 2))


# --------------------------------------------------------------------------- outputs


def quat_to_rotation(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions in (x, y, z, w) order (scalar last), as VGGT writes them.

    Args:
        quat: (..., 4) float, any norm > 0 (normalised here).
    Returns:
        (..., 3, 3) float64.
    """
    q = np.asarray(quat, dtype=np.float64)
    check_shape("quat", q, "... 4")
    x, y, z, w = np.moveaxis(q, -1, 0)
    two_s = 2.0 / np.sum(q * q, axis=-1)
    rot = np.stack(
        [
            1 - two_s * (y * y + z * z),
            two_s * (x * y - z * w),
            two_s * (x * z + y * w),
            two_s * (x * y + z * w),
            1 - two_s * (x * x + z * z),
            two_s * (y * z - x * w),
            two_s * (x * z - y * w),
            two_s * (y * z + x * w),
            1 - two_s * (x * x + y * y),
        ],
        axis=-1,
    )
    return rot.reshape(q.shape[:-1] + (3, 3))


def decode_pose_enc(pose_enc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """VGGT's ``absT_quaR_FoV`` pose encoding to cameras.

    Args:
        pose_enc: (S, 9) float: translation t (3), quaternion xyzw (4), fov_h, fov_w (radians).
    Returns:
        cam_from_world (S, 3, 4) float64 ``[R(q) | t]`` in OpenCV axes (camera
        centre ``-R^T t``), and fov (S, 2) float64 (fov_h, fov_w) of the input frame.
    """
    p = np.asarray(pose_enc, dtype=np.float64)
    check_shape("pose_enc", p, "S 9")
    rot = quat_to_rotation(p[:, 3:7])
    return np.concatenate([rot, p[:, :3, None]], axis=2), p[:, 7:9].copy()


def frames_first(values: np.ndarray, n_frames: int, role: str) -> np.ndarray:
    """An output with its optional leading batch axis and trailing channel removed.

    ``depth`` [1,S,H,W,1] | [S,H,W,1] | [1,S,H,W] | [S,H,W] -> (S, H, W);
    ``depth_conf`` [1,S,H,W] | [S,H,W] -> (S, H, W); ``pose_enc`` [1,S,9] | [S,9] -> (S, 9).

    Args:
        values: the output array.
        n_frames: S, the frames fed.
        role: ``"depth"``, ``"depth_conf"`` or ``"pose_enc"``.
    """
    a = np.asarray(values)
    core = 2 if role == "pose_enc" else 3
    shape = a.shape
    if (
        role == "depth"
        and a.ndim in (4, 5)
        and a.shape[-1] == 1
        and (a.ndim == 5 or a.shape[0] == n_frames)
    ):
        a = a[..., 0]
    if a.ndim == core + 1 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != core or a.shape[0] != n_frames or (role == "pose_enc" and a.shape[1] != 9):
        want = {"depth": "[1,S,H,W,1]", "depth_conf": "[1,S,H,W]", "pose_enc": "[1,S,9]"}[role]
        raise ShapeError(
            f"VGGT output {role}: expected {want} with S={n_frames}, got {list(shape)}"
        )
    return a


def _static(dim) -> int | None:
    return dim if isinstance(dim, int) and not isinstance(dim, bool) and dim > 0 else None


def input_layout(
    shape: tuple, path: Path | str, preprocess: str | None = None
) -> tuple[str, int | None]:
    """The preprocessing an export takes, from its declared ``input_images`` shape.

    Static 518 x 518 -> ``"pad"``; a dynamic height -> ``"crop"`` (the width
    must be 518 or dynamic); a dynamic width with a static 518 height -> ``"pad"``.
    A static height or width other than 518, or channels other than 3, is an
    :class:`InputError` naming the file, the shape and the expected one.

    Args:
        shape: the input's declared shape, ints for static axes.
        path: the model file (for the message).
        preprocess: ``"pad"``, ``"crop"`` or None (choose from the shape).
    Returns:
        (mode, static frame count or None).
    """
    dims = "[" + ",".join("?" if _static(d) is None else str(d) for d in shape) + "]"
    if len(shape) != 4:
        raise InputError(
            f"{path}: input_images has shape {dims}; the VGGT contract is [S,3,518,518]"
        )
    frames, channels, height, width = (_static(d) for d in shape)
    if channels not in (None, 3):
        raise InputError(
            f"{path}: input_images has shape {dims}; the VGGT contract is [S,3,518,518] (RGB)"
        )
    if (height is not None and height != VGGT_SIZE) or (width is not None and width != VGGT_SIZE):
        raise InputError(
            f"{path}: input_images has shape {dims}, but VGGT takes 518-pixel inputs: expected "
            f"[S,3,518,518] (pad) or [S,3,?,518] (crop); export it again at 518"
        )
    auto = "pad" if height is not None else "crop"
    if preprocess is None:
        return auto, frames
    if preprocess not in PREPROCESS_MODES:
        raise InputError(f"preprocess {preprocess!r} is not one of {', '.join(PREPROCESS_MODES)}")
    if preprocess == "crop" and height is not None:
        raise InputError(
            f"preprocess 'crop' needs an export with a dynamic height; {path} has input_images "
            f"{dims}: "
            f"use 'pad'"
        )
    return preprocess, frames


# --------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class PassLayout:
    """Where one pass's views sit in its input.

    ``indices``: the view indices fed, in order; ``placements``: each one's
    :class:`Placement`; ``frames``: the frames fed (more than the views when a
    fixed-frame export gets the last view repeated).
    """

    indices: list[int]
    placements: list[Placement]
    frames: int


@dataclass
class VggtPass:
    """VGGT's record of one pass (``BatchResult.state``).

    ``run`` fills ``outputs`` (the session's raw outputs) and ``layout`` (where
    the views sit in the input frame); ``finish`` consumes ``outputs`` (sets it
    to None) and reports ``placements`` (view index -> :meth:`Placement.as_dict`),
    ``nonfinite`` (views whose prediction had NaN/Inf, blanked so that they fail)
    and ``fov`` (view index -> (fov_h, fov_w) radians of the input frame, when the
    export predicts cameras).
    """

    outputs: dict[str, np.ndarray] | None
    layout: PassLayout
    placements: dict[int, dict[str, Any]] = field(default_factory=dict)
    nonfinite: list[int] = field(default_factory=list)
    fov: dict[int, np.ndarray] = field(default_factory=dict)


class VGGTModel(PriorModel[VggtPass]):
    """VGGT from an ONNX export, run in windows of neighbouring views.

    Attributes:
        session: the open :class:`~priorbake.models.onnx.OnnxModel`.
        preprocess: ``"pad"`` or ``"crop"``.
        max_frames: frames per pass (clipped to a static frame count of the export).
        context: extra neighbouring views per pass, run but not written.
        roles: contract role -> tensor name (``images``, ``depth``, ``depth_conf``, ``pose_enc``).
    """

    name = "vggt"
    kind = "multiview"
    depth_kind = DepthKind.RELATIVE
    has_confidence = True
    allows_nan = False

    def __init__(
        self,
        session: OnnxModel | None,
        roles: dict[str, str],
        *,
        preprocess: str,
        max_frames: int,
        context: int,
        static_frames: int | None,
        alignment: str = "pass",
    ):
        if alignment not in ALIGNMENT_MODES:
            raise InputError(
                f"--alignment: expected one of {', '.join(ALIGNMENT_MODES)}, got {alignment!r}"
            )
        #: ``pass``: one scale per forward pass (the pass's depths agree up to
        #: one scale); ``view``: an affine fit per view (see bake.align).
        self.alignment = alignment
        #: None for a :meth:`planner`, which plans windows and runs nothing.
        self.session = session
        self.roles = dict(roles)
        self.preprocess = preprocess
        self.static_frames = static_frames
        self.max_frames = min(max_frames, static_frames) if static_frames else max_frames
        self.context = min(context, self.max_frames - 1)
        # Cropped rows carry NaN ("no prediction"); a real NaN from the model
        # is still caught: run() then blanks the whole view, which fails it.
        self.allows_nan = preprocess == "crop"

    @classmethod
    def load(
        cls,
        weights: Path | str,
        device: str = "auto",
        *,
        max_frames: int = DEFAULT_MAX_FRAMES,
        context: int = 0,
        preprocess: str | None = None,
        threads: int | None = None,
        alignment: str = "pass",
    ) -> VGGTModel:
        """Open an export and check it against the VGGT contract.

        Args:
            weights: the ``.onnx`` file (its ``.onnx_data`` beside it).
            device: ``--device``.
            max_frames: frames per forward pass (``--max-frames``), >= 1.
            context: extra neighbouring frames per pass (``--context``), >= 0.
            preprocess: ``"pad"``, ``"crop"`` or None (from the export's input shape).
            threads: onnxruntime intra-op threads, or None (its default).
            alignment: ``pass`` (one scale per forward pass) or ``view`` (affine per view).
        """
        if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
            raise InputError(f"--max-frames must be a whole number >= 1, got {max_frames!r}")
        if isinstance(context, bool) or not isinstance(context, int) or context < 0:
            raise InputError(f"--context must be a whole number >= 0, got {context!r}")
        session = open_session(weights, device, threads=threads)
        outputs = list(_OUTPUTS) + ([_POSE] if _POSE.names[0] in session.outputs else [])
        roles = check_contract(session, [_INPUT], outputs, contract="VGGT")
        mode, frames = input_layout(session.inputs[roles["images"]].shape, session.path, preprocess)
        return cls(
            session,
            roles,
            preprocess=mode,
            max_frames=max_frames,
            context=context,
            static_frames=frames,
            alignment=alignment,
        )

    @classmethod
    def planner(
        cls,
        weights: Path | str | None = None,
        *,
        max_frames: int = DEFAULT_MAX_FRAMES,
        context: int = 0,
        preprocess: str | None = None,
    ) -> VGGTModel:
        """A VGGT that plans windows and nothing else: no ONNX session is opened.

        When ``weights`` exists, only its graph (not its weights) is read, for the
        declared frame count that clips ``max_frames`` as :meth:`load` does.
        """
        if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
            raise InputError(f"--max-frames must be a whole number >= 1, got {max_frames!r}")
        if isinstance(context, bool) or not isinstance(context, int) or context < 0:
            raise InputError(f"--context must be a whole number >= 0, got {context!r}")
        frames = None
        if weights is not None and Path(weights).is_file():
            from priorbake.models.onnx import _load_proto

            # The graph without its weights; a file that is not ONNX is one line, as in load.
            graph = _load_proto(Path(weights)).graph
            inputs = [i for i in graph.input if i.name == _INPUT.names[0]] or list(graph.input)[:1]
            if inputs:
                dims = inputs[0].type.tensor_type.shape.dim
                frames = (
                    _static(dims[0].dim_value) if dims and dims[0].HasField("dim_value") else None
                )
        return cls(
            None,
            {},
            preprocess=preprocess or "pad",
            max_frames=max_frames,
            context=context,
            static_frames=frames,
        )

    # ---- provenance

    def _onnx(self) -> OnnxModel:
        if self.session is None:
            raise RuntimeError("this VGGT is a planner (no ONNX session): load it to run it")
        return self.session

    @property
    def runs_on_cpu(self) -> bool:
        return self.session is None or self.session.provider == "CPUExecutionProvider"

    def attrs(self) -> dict:
        session = self._onnx()
        info = session.inputs[self.roles["images"]]
        if self.preprocess == "pad":
            pre = {"mode": "pad", "size": VGGT_SIZE, "patch": PATCH, "pad_value": 1.0}
        else:
            pre = {
                "mode": "crop",
                "width": VGGT_SIZE,
                "max_height": VGGT_SIZE,
                "patch": PATCH,
                "pad_value": 1.0,
                "outside_crop": "nan",
            }
        pre.update(
            {
                "input": self.roles["images"],
                "dtype": np.dtype(info.dtype).name,
                "resize": "bicubic (cv2.INTER_CUBIC), clipped to [0, 1]",
                "alpha": "composited on white",
                "postprocess": "bilinear to view size",
            }
        )
        return {
            "model": "vggt",
            "weights": weights_info(session.path),
            "runtime": session.runtime_attrs(),
            "preprocess": pre,
            "options": {
                "max_frames": self.max_frames,
                "context": self.context,
                "alignment": self.alignment,
            },
            "outputs": {role: name for role, name in self.roles.items() if role != "images"},
        }

    # ---- passes

    def plan(self, scene: Scene) -> list[Batch]:
        cams = np.stack([v.cam_from_world for v in scene.views])
        return plan_windows(cams, self.max_frames, self.context, [v.name for v in scene.views])

    # The bake loop calls prepare in its decode threads and finish in its writer
    # thread; run alone stays on the model's path. Called directly, run
    # prepares and finishes itself.

    def prepare(self, scene: Scene, batch: Batch, images: dict[int, LoadedImage]) -> _Prepared:
        indices = list(batch.run)
        rgbs = []
        for i in indices:
            rgb = images[i].rgb
            if (rgb.shape[1], rgb.shape[0]) != tuple(scene.views[i].size):
                raise ShapeError(
                    f"{scene.views[i].name}: image is {rgb.shape[1]}x{rgb.shape[0]}, "
                    f"the view is {scene.views[i].size[0]}x{scene.views[i].size[1]}"
                )
            rgbs.append(rgb)
        x, placements = place_batch(rgbs, self.preprocess)
        n = len(indices)
        if self.static_frames and n < self.static_frames:
            # A fixed-frame export gets the last view repeated; its copies are dropped.
            x = np.concatenate([x, np.repeat(x[-1:], self.static_frames - n, axis=0)])
        return _Prepared(x, PassLayout(indices, placements, int(x.shape[0])))

    def run(
        self, scene: Scene, batch: Batch, images: _Prepared | dict[int, LoadedImage]
    ) -> BatchResult[VggtPass]:
        prepared = images if isinstance(images, _Prepared) else self.prepare(scene, batch, images)
        wanted = [self.roles["depth"], self.roles["depth_conf"]]
        if "pose_enc" in self.roles:
            wanted.append(self.roles["pose_enc"])
        session = self._onnx()
        before = session.seconds_in_run
        out = session.run({self.roles["images"]: prepared.tensor}, wanted)
        seconds = session.seconds_in_run - before
        # finish needs where the views sit, not the input tensor: the state keeps
        # only the layout, so a pass waiting for the writer holds only its outputs.
        result = BatchResult(
            predictions={},
            seconds_in_model=seconds,
            state=VggtPass(outputs=out, layout=prepared.layout),
        )
        return result if isinstance(images, _Prepared) else self.finish(scene, batch, result)

    def finish(
        self, scene: Scene, batch: Batch, result: BatchResult[VggtPass]
    ) -> BatchResult[VggtPass]:
        state = result.state
        if state is None or state.outputs is None:
            return result
        out, state.outputs = state.outputs, None
        layout = state.layout
        indices, placements = layout.indices, layout.placements
        n = len(indices)
        frames = layout.frames
        depth = frames_first(out[self.roles["depth"]], frames, "depth")[:n]
        conf = frames_first(out[self.roles["depth_conf"]], frames, "depth_conf")[:n]
        if depth.shape != conf.shape:
            raise ShapeError(
                f"VGGT outputs: depth {list(depth.shape)} and depth_conf {list(conf.shape)} differ"
            )

        predictions: dict[int, ViewPrediction] = {}
        nonfinite = []
        for k, (i, placement) in enumerate(zip(indices, placements, strict=True)):
            d = unplace(depth[k], placement)
            c = unplace(conf[k], placement)
            if not (_finite_in_view(depth[k], placement) and _finite_in_view(conf[k], placement)):
                # Blank the view so that the bake loop fails it whatever allows_nan says.
                d[:] = np.nan
                c[:] = np.nan
                nonfinite.append(i)
            predictions[i] = ViewPrediction(depth_model=d, confidence_raw=c)

        cams = None
        state.placements = {i: p.as_dict() for i, p in zip(indices, placements, strict=True)}
        state.nonfinite = nonfinite
        if "pose_enc" in self.roles:
            pose = frames_first(out[self.roles["pose_enc"]], frames, "pose_enc")[:n]
            if np.isfinite(pose).all():
                cam_from_world, fov = decode_pose_enc(pose)
                cams = {i: cam_from_world[k] for k, i in enumerate(indices)}
                state.fov = {i: fov[k] for k, i in enumerate(indices)}
        result.predictions = predictions
        result.cam_from_world = cams
        return result

    def close(self) -> None:
        self._onnx().close()


@dataclass
class _Prepared:
    """A pass's input tensor, (frames, 3, H, W), and where its views sit in it."""

    tensor: np.ndarray
    layout: PassLayout


def _finite_in_view(values: np.ndarray, placement: Placement) -> bool:
    """Whether the output pixels that hold this view are all finite."""
    h_out, w_out = values.shape
    fw, fh = placement.frame
    x_lo, y_lo, x_hi, y_hi = placement.visible
    region = values[
        int(np.floor(y_lo * h_out / fh)) : int(np.ceil(y_hi * h_out / fh)),
        int(np.floor(x_lo * w_out / fw)) : int(np.ceil(x_hi * w_out / fw)),
    ]
    return bool(np.isfinite(region).all())
