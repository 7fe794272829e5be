"""Tiny ONNX graphs with the exact I/O contract of the public VGGT export.

Input ``input_images`` [S, 3, 518, 518] (or dynamic height/width for the
"crop" variant); outputs in the export's order ``pose_enc`` [1, S, 9],
``depth`` [1, S, H, W, 1], ``depth_conf`` [1, S, H, W], ``world_points``
[1, S, H, W, 3], ``world_points_conf`` [1, S, H, W], ``images`` [1, S, 3, H, W].
The bodies are simple enough that a test knows every output value:

- depth = ``scale * f(in_scale * x[:, c] + in_offset) + offset`` with f the
  identity, 1/u (for scenes whose image encodes inverse depth) or sqrt (NaN
  where u < 0), plus optionally a multiple of the whole pass's mean, and
  optionally times ``1 + frames_scale * S`` (a scale that differs between
  passes of different sizes);
- depth_conf = ``1 + exp(scale * x[:, c] + offset)`` (VGGT's expp1 activation);
- pose_enc = a constant table (V, 9), or one constant row for every frame;
- optional real work (3x3 convolutions over every frame) that adds
  ``1e-6 * conv(x)`` to depth, for benchmarks that need a compute-bound model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

from tests.support.onnx_builders import make_model

__all__ = ["ConfFn", "DepthFn", "IDENTITY_POSE", "vggt_model"]

#: pose_enc of a camera at the origin looking down +z, 60 degree fields of view.
IDENTITY_POSE = np.array([0, 0, 0, 0, 0, 0, 1, np.pi / 3, np.pi / 3], dtype=np.float32)


@dataclass(frozen=True)
class DepthFn:
    """depth = scale * f(in_scale * x[:, channel] + in_offset) + offset.

    ``fn``: ``"linear"`` (f(u) = u), ``"reciprocal"`` (1 / u: images that encode
    inverse depth) or ``"sqrt"`` (NaN where u < 0: a model that fails on some views).
    ``pass_mean`` adds ``pass_mean * mean(x)`` over the whole pass (all frames), so
    the output depends on which views share a forward pass, as VGGT's does.
    ``frames_scale`` multiplies the depth by ``1 + frames_scale * S`` (S frames in
    the pass): one unknown scale per pass that differs between passes of
    different sizes, as VGGT's units differ between passes.
    """

    channel: int = 0
    scale: float = 1.0
    offset: float = 0.0
    fn: str = "linear"
    in_scale: float = 1.0
    in_offset: float = 0.0
    pass_mean: float = 0.0
    frames_scale: float = 0.0


@dataclass(frozen=True)
class ConfFn:
    """depth_conf = 1 + exp(scale * x[:, channel] + offset)."""

    channel: int = 1
    scale: float = 1.0
    offset: float = 0.0


def _i64(name: str, values) -> onnx.NodeProto:
    return helper.make_node(
        "Constant", [], [name], value=numpy_helper.from_array(np.array(values, np.int64), name)
    )


def _f32(name: str, value) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(value, np.float32), name)


def vggt_model(
    path: str | Path | None,
    *,
    height: int | str | None = 518,
    width: int | str | None = 518,
    frames: int | str | None = "num_images",
    channels: int | str | None = 3,
    depth: DepthFn = DepthFn(),
    conf: ConfFn | None = ConfFn(),
    pose_enc: np.ndarray | str | None = "identity",
    batch_axis: bool = True,
    pose_batch_axis: bool = True,
    depth_channel: bool = True,
    extras: bool = True,
    fp16: bool = False,
    external_data: bool = True,
    work_layers: int = 0,
    work_channels: int = 8,
    input_name: str = "input_images",
) -> onnx.ModelProto:
    """A VGGT-contract model (see the module docstring).

    Args:
        path: where to save it (with ``<stem>.onnx_data`` when ``external_data``).
        height, width, frames, channels: declared input axes; int = static.
        depth, conf: output bodies; ``conf=None`` leaves ``depth_conf`` out.
        pose_enc: ``"identity"`` (:data:`IDENTITY_POSE` for every frame), a
            (V, 9) table (the model then only runs with S = V), or None (no output).
        batch_axis: ``depth``/``depth_conf`` keep the leading batch axis.
        pose_batch_axis: ``pose_enc`` keeps it.
        depth_channel: ``depth`` keeps the trailing channel axis.
        extras: also output ``world_points``, ``world_points_conf``, ``images``.
        fp16: float16 inputs and outputs (the body computes in float32).
        work_layers: 3x3 convolutions of ``work_channels`` channels run on every frame.
    """
    x = input_name
    nodes: list[onnx.NodeProto] = []
    inits: list[onnx.TensorProto] = []
    outs: list[tuple[str, str, list]] = []
    s_dim, h_dim, w_dim = frames if frames is not None else "S", height, width

    def sl(tag: str, c: int) -> str:
        nodes.extend([_i64(f"{tag}_st", [c]), _i64(f"{tag}_en", [c + 1]), _i64(f"{tag}_ax", [1])])
        nodes.append(
            helper.make_node("Slice", [x, f"{tag}_st", f"{tag}_en", f"{tag}_ax"], [f"{tag}_sl"])
        )
        return f"{tag}_sl"

    def affine(tag: str, src: str, scale: float, offset: float) -> str:
        inits.extend([_f32(f"{tag}_a", scale), _f32(f"{tag}_b", offset)])
        nodes.append(helper.make_node("Mul", [src, f"{tag}_a"], [f"{tag}_m"]))
        nodes.append(helper.make_node("Add", [f"{tag}_m", f"{tag}_b"], [f"{tag}_y"]))
        return f"{tag}_y"

    def unsqueeze(src: str, axis: int, dst: str) -> str:
        nodes.append(_i64(f"{dst}_uax", [axis]))
        nodes.append(helper.make_node("Unsqueeze", [src, f"{dst}_uax"], [dst]))
        return dst

    # pose_enc first, as in the export
    if pose_enc is not None:
        table = (
            IDENTITY_POSE[None, :]
            if isinstance(pose_enc, str)
            else np.asarray(pose_enc, np.float32)
        )
        if table.ndim != 2 or table.shape[1] != 9:
            raise ValueError(f"pose_enc table: expected (V, 9), got {table.shape}")
        nodes.append(helper.make_node("ReduceMean", [x], ["p_mean"], axes=[1, 2, 3], keepdims=0))
        inits.extend([_f32("p_zero", 0.0), _f32("p_table", table)])
        nodes.append(helper.make_node("Mul", ["p_mean", "p_zero"], ["p_z"]))
        unsqueeze("p_z", 1, "p_z2")
        nodes.append(helper.make_node("Add", ["p_z2", "p_table"], ["p_core"]))
        if pose_batch_axis:
            unsqueeze("p_core", 0, "pose_enc")
            outs.append(("pose_enc", "float32", [1, s_dim, 9]))
        else:
            nodes.append(helper.make_node("Identity", ["p_core"], ["pose_enc"]))
            outs.append(("pose_enc", "float32", [s_dim, 9]))

    d_src = sl("d", depth.channel)
    pre = affine("dpre", d_src, depth.in_scale, depth.in_offset)
    ops = {"linear": "Identity", "reciprocal": "Reciprocal", "sqrt": "Sqrt"}
    if depth.fn not in ops:
        raise ValueError(f"DepthFn.fn: expected one of {sorted(ops)}, got {depth.fn!r}")
    nodes.append(helper.make_node(ops[depth.fn], [pre], ["d_fn"]))
    d_val = affine("dval", "d_fn", depth.scale, depth.offset)
    if depth.pass_mean:
        nodes.append(
            helper.make_node("ReduceMean", [x], ["d_pmean"], keepdims=0)
        )  # all axes: a scalar
        inits.append(_f32("d_pm_w", depth.pass_mean))
        nodes.append(helper.make_node("Mul", ["d_pmean", "d_pm_w"], ["d_pm"]))
        nodes.append(helper.make_node("Add", [d_val, "d_pm"], ["d_with_pm"]))
        d_val = "d_with_pm"
    if depth.frames_scale:
        nodes.append(helper.make_node("Shape", [x], ["d_shape"]))
        nodes.append(_i64("d_s_idx", 0))
        nodes.append(helper.make_node("Gather", ["d_shape", "d_s_idx"], ["d_s_i64"], axis=0))
        nodes.append(helper.make_node("Cast", ["d_s_i64"], ["d_s"], to=onnx.TensorProto.FLOAT))
        factor = affine("dfs", "d_s", depth.frames_scale, 1.0)
        nodes.append(helper.make_node("Mul", [d_val, factor], ["d_framed"]))
        d_val = "d_framed"
    if work_layers > 0:
        rng = np.random.default_rng(0)
        cur, cin = x, 3
        for k in range(work_layers):
            cout = 1 if k == work_layers - 1 else work_channels
            inits.append(_f32(f"w{k}", rng.normal(0, 0.3, (cout, cin, 3, 3))))
            inits.append(_f32(f"wb{k}", np.zeros(cout)))
            nodes.append(
                helper.make_node("Conv", [cur, f"w{k}", f"wb{k}"], [f"c{k}"], pads=[1, 1, 1, 1])
            )
            nodes.append(helper.make_node("Relu", [f"c{k}"], [f"r{k}"]))
            cur, cin = f"r{k}", cout
        inits.append(_f32("work_eps", 1e-6))
        nodes.append(helper.make_node("Mul", [cur, "work_eps"], ["work_small"]))
        nodes.append(helper.make_node("Add", [d_val, "work_small"], ["d_worked"]))
        d_val = "d_worked"
    nodes.append(helper.make_node("Transpose", [d_val], ["d_nhwc"], perm=[0, 2, 3, 1]))  # [S,H,W,1]
    d_core, d_shape = "d_nhwc", [s_dim, h_dim, w_dim, 1]
    if not depth_channel:
        nodes.append(_i64("d_sqax", [3]))
        nodes.append(helper.make_node("Squeeze", ["d_nhwc", "d_sqax"], ["d_nc"]))
        d_core, d_shape = "d_nc", [s_dim, h_dim, w_dim]
    if batch_axis:
        unsqueeze(d_core, 0, "depth")
        d_shape = [1, *d_shape]
    else:
        nodes.append(helper.make_node("Identity", [d_core], ["depth"]))
    outs.append(("depth", "float32", d_shape))

    if conf is not None:
        c_lin = affine("cf", sl("c", conf.channel), conf.scale, conf.offset)
        inits.append(_f32("one", 1.0))
        nodes.append(helper.make_node("Exp", [c_lin], ["c_exp"]))
        nodes.append(helper.make_node("Add", ["c_exp", "one"], ["c_p1"]))
        nodes.append(_i64("c_sqax", [1]))
        nodes.append(helper.make_node("Squeeze", ["c_p1", "c_sqax"], ["c_core"]))  # [S,H,W]
        if batch_axis:
            unsqueeze("c_core", 0, "depth_conf")
            outs.append(("depth_conf", "float32", [1, s_dim, h_dim, w_dim]))
        else:
            nodes.append(helper.make_node("Identity", ["c_core"], ["depth_conf"]))
            outs.append(("depth_conf", "float32", [s_dim, h_dim, w_dim]))

    if extras:
        nodes.append(helper.make_node("Transpose", [x], ["wp_nhwc"], perm=[0, 2, 3, 1]))
        unsqueeze("wp_nhwc", 0, "world_points")
        outs.append(("world_points", "float32", [1, s_dim, h_dim, w_dim, 3]))
        sl_wc = sl("wc", 2)
        nodes.append(_i64("wc_sqax", [1]))
        nodes.append(helper.make_node("Squeeze", [sl_wc, "wc_sqax"], ["wc_core"]))
        unsqueeze("wc_core", 0, "world_points_conf")
        outs.append(("world_points_conf", "float32", [1, s_dim, h_dim, w_dim]))
        unsqueeze(x, 0, "images")
        outs.append(("images", "float32", [1, s_dim, channels, h_dim, w_dim]))

    return make_model(
        [(x, "float32", [frames, channels, height, width])],
        outs,
        nodes,
        path=path,
        external_data=external_data,
        fp16=fp16,
        initializers=inits,
        name="vggt-contract",
    )
