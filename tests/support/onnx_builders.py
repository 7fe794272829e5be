"""Tiny ONNX graphs for tests, built with the ``onnx`` package.

They follow the public I/O contracts (names, ranks, dtypes) of the models
priorbake runs, with bodies simple enough that a test can compute the exact
output by hand: slices of the input's channels, scaled and shifted.

General helper: :func:`make_model`. Model-shaped helpers: :func:`channel_model`
(each output is ``scale * input[:, channels] + offset``), :func:`da2_model`
(Depth-Anything V2 I/O whose depth un-normalises one ImageNet channel),
:func:`stablenormal_model` (StableNormal I/O whose normal is the [-1,1] input),
:func:`constant_model` (outputs that ignore the input).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "OutputSlice",
    "channel_model",
    "constant_model",
    "conv_standin",
    "da2_model",
    "make_model",
    "stablenormal_model",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_DTYPES = {
    "float32": TensorProto.FLOAT,
    "float16": TensorProto.FLOAT16,
    "int64": TensorProto.INT64,
    np.float32: TensorProto.FLOAT,
    np.float16: TensorProto.FLOAT16,
}

Shape = Sequence[int | str | None]


def _elem(dtype) -> int:
    if isinstance(dtype, int):
        return dtype
    return _DTYPES[dtype if isinstance(dtype, str) else np.dtype(dtype).type]


def make_model(
    inputs: Sequence[tuple[str, object, Shape]],
    outputs: Sequence[tuple[str, object, Shape]],
    nodes: Sequence[onnx.NodeProto],
    opset: int = 17,
    path: str | Path | None = None,
    external_data: bool = False,
    fp16: bool = False,
    initializers: Sequence[onnx.TensorProto] = (),
    name: str = "tiny",
) -> onnx.ModelProto:
    """Build (and with ``path``, save) a checked ONNX model.

    ``inputs``/``outputs`` are ``(name, dtype, shape)`` with dtype
    ``"float32"``/``"float16"``/``"int64"`` and shape entries int (static) or
    str/None (dynamic). ``fp16=True`` declares every float32 graph input and
    output as float16 and inserts Casts at the boundary, so the body still
    computes in float32 (onnxruntime's CPU kernels for float16 are few) while
    the file's contract is float16. ``external_data=True`` stores every
    initializer in ``<stem>.onnx_data`` beside ``path``.
    """
    nodes = list(nodes)
    ins, outs = list(inputs), list(outputs)
    if fp16:
        nodes, ins, outs = _wrap_fp16(nodes, ins, outs)
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info(n, _elem(t), list(s)) for n, t, s in ins],
        [helper.make_tensor_value_info(n, _elem(t), list(s)) for n, t, s in outs],
        initializer=list(initializers),
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", opset)],
        ir_version=9 if opset <= 20 else 10,
        producer_name="priorbake-tests",
    )
    onnx.checker.check_model(model)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if external_data:
            onnx.save_model(
                model,
                str(path),
                save_as_external_data=True,
                all_tensors_to_one_file=True,
                location=f"{path.stem}.onnx_data",
                size_threshold=0,
            )
        else:
            onnx.save_model(model, str(path))
    return model


def _wrap_fp16(nodes, ins, outs):
    renamed_in = {}
    new_ins = []
    pre = []
    for n, t, s in ins:
        if _elem(t) == TensorProto.FLOAT:
            inner = f"{n}__f32"
            renamed_in[n] = inner
            pre.append(helper.make_node("Cast", [n], [inner], to=TensorProto.FLOAT))
            new_ins.append((n, "float16", s))
        else:
            new_ins.append((n, t, s))
    renamed_out = {}
    new_outs = []
    post = []
    for n, t, s in outs:
        if _elem(t) == TensorProto.FLOAT:
            inner = f"{n}__f32"
            renamed_out[n] = inner
            post.append(helper.make_node("Cast", [inner], [n], to=TensorProto.FLOAT16))
            new_outs.append((n, "float16", s))
        else:
            new_outs.append((n, t, s))
    body = []
    for node in nodes:
        node = onnx.NodeProto.FromString(node.SerializeToString())
        for k, name in enumerate(node.input):
            if name in renamed_in:
                node.input[k] = renamed_in[name]
        for k, name in enumerate(node.output):
            if name in renamed_out:
                node.output[k] = renamed_out[name]
        body.append(node)
    return pre + body + post, new_ins, new_outs


def _const_i64(name: str, values: list[int]) -> onnx.NodeProto:
    return helper.make_node(
        "Constant", [], [name], value=numpy_helper.from_array(np.array(values, np.int64), name)
    )


@dataclass(frozen=True)
class OutputSlice:
    """One output of :func:`channel_model`: ``scale * input[:, c0:c1] + offset``.

    ``layout``: ``"nchw"`` keeps ``[B, C, H, W]``; ``"nhwc"`` transposes to
    ``[B, H, W, C]``; ``squeeze=True`` (C must be 1) drops the channel axis
    (``[B, H, W]``).
    """

    name: str
    channels: tuple[int, int] = (0, 1)
    scale: float | Sequence[float] = 1.0
    offset: float | Sequence[float] = 0.0
    squeeze: bool = False
    layout: str = "nchw"


def channel_model(
    path: str | Path | None,
    *,
    input_name: str = "image",
    outputs: Sequence[OutputSlice],
    height: int | str | None = "height",
    width: int | str | None = "width",
    batch: int | str | None = 1,
    fp16: bool = False,
    external_data: bool = False,
    opset: int = 17,
    input_layout: str = "nchw",
) -> onnx.ModelProto:
    """An image model ``[B,3,H,W] -> outputs``, each a scaled slice of the input's channels.

    Static ``height``/``width`` (ints) give a static-shape model; str or None
    give dynamic axes. Per-channel ``scale``/``offset`` sequences broadcast
    over the channel axis. ``input_layout="nhwc"`` takes ``[B,H,W,3]`` instead
    (channel indices still count R, G, B of that last axis).
    """
    nodes, inits, outs = [], [], []
    source = input_name
    if input_layout == "nhwc":
        source = f"{input_name}__nchw"
        nodes.append(helper.make_node("Transpose", [input_name], [source], perm=[0, 3, 1, 2]))
    for k, out in enumerate(outputs):
        c0, c1 = out.channels
        nch = c1 - c0
        # index tensors are Constant nodes, not initializers: onnxruntime's shape
        # inference cannot read Slice/Squeeze indices from external data
        nodes += [
            _const_i64(f"s{k}_starts", [c0]),
            _const_i64(f"s{k}_ends", [c1]),
            _const_i64(f"s{k}_axes", [1]),
        ]
        inits += [
            numpy_helper.from_array(
                np.broadcast_to(np.asarray(out.scale, np.float32), (nch,))
                .reshape(1, nch, 1, 1)
                .copy(),
                f"s{k}_scale",
            ),
            numpy_helper.from_array(
                np.broadcast_to(np.asarray(out.offset, np.float32), (nch,))
                .reshape(1, nch, 1, 1)
                .copy(),
                f"s{k}_offset",
            ),
        ]
        nodes += [
            helper.make_node(
                "Slice", [source, f"s{k}_starts", f"s{k}_ends", f"s{k}_axes"], [f"s{k}_sl"]
            ),
            helper.make_node("Mul", [f"s{k}_sl", f"s{k}_scale"], [f"s{k}_mul"]),
        ]
        last = f"s{k}_add"
        nodes.append(helper.make_node("Add", [f"s{k}_mul", f"s{k}_offset"], [last]))
        shape: list = [batch, nch, height, width]
        if out.squeeze:
            if nch != 1:
                raise ValueError("squeeze needs a single channel")
            nodes.append(_const_i64(f"s{k}_sq", [1]))
            nodes.append(helper.make_node("Squeeze", [last, f"s{k}_sq"], [f"s{k}_out"]))
            last = f"s{k}_out"
            shape = [batch, height, width]
        elif out.layout == "nhwc":
            nodes.append(helper.make_node("Transpose", [last], [f"s{k}_out"], perm=[0, 2, 3, 1]))
            last = f"s{k}_out"
            shape = [batch, height, width, nch]
        nodes.append(helper.make_node("Identity", [last], [out.name]))
        outs.append((out.name, "float32", shape))
    in_shape = [batch, 3, height, width] if input_layout == "nchw" else [batch, height, width, 3]
    return make_model(
        [(input_name, "float32", in_shape)],
        outs,
        nodes,
        opset=opset,
        path=path,
        external_data=external_data,
        fp16=fp16,
        initializers=inits,
    )


def da2_model(
    path: str | Path | None,
    *,
    input_name: str = "image",
    output_name: str = "depth",
    static: tuple[int, int] | None = None,
    out_rank: int = 3,
    channel: int = 0,
    scale: float = 1.0,
    offset: float = 0.0,
    fp16: bool = False,
    external_data: bool = False,
) -> onnx.ModelProto:
    """Depth-Anything V2 I/O: ``[B,3,H,W]`` ImageNet-normalised in, ``[B,H,W]`` (or
    ``[B,1,H,W]`` with ``out_rank=4``) out.

    The output is ``scale * (x[:, channel] * std + mean) + offset``, i.e. an
    affine function of the *un-normalised* RGB channel, so a test knows it
    exactly. ``static=(width, height)`` makes the input static.
    """
    std, mean = IMAGENET_STD[channel], IMAGENET_MEAN[channel]
    w, h = static if static is not None else ("width", "height")
    return channel_model(
        path,
        input_name=input_name,
        outputs=[
            OutputSlice(
                output_name,
                (channel, channel + 1),
                scale=scale * std,
                offset=scale * mean + offset,
                squeeze=out_rank == 3,
            )
        ],
        height=h,
        width=w,
        batch=1 if static is not None else "batch",
        fp16=fp16,
        external_data=external_data,
    )


def stablenormal_model(
    path: str | Path | None,
    *,
    static: tuple[int, int] | None = None,
    fp16: bool = False,
) -> onnx.ModelProto:
    """StableNormal turbo I/O: ``image [1,3,H,W]`` in [-1,1] -> ``normal [1,3,H,W]``.

    The normal *is* the input, so an image whose RGB is ``(n + 1) / 2`` makes
    the model predict ``n`` (in StableNormal's frame) exactly.
    """
    w, h = static if static is not None else ("width", "height")
    return channel_model(
        path,
        input_name="image",
        outputs=[OutputSlice("normal", (0, 3))],
        height=h,
        width=w,
        batch=1,
        fp16=fp16,
    )


def constant_model(
    path: str | Path | None,
    *,
    input_name: str = "image",
    outputs: dict[str, np.ndarray],
    height: int | str | None = "height",
    width: int | str | None = "width",
) -> onnx.ModelProto:
    """An image model whose outputs are fixed tensors, whatever the input.

    (The input is still consumed, through a zero-weighted term, so that
    onnxruntime keeps it as a graph input.)
    """
    nodes, inits, outs = [], [], []
    nodes.append(helper.make_node("ReduceMean", [input_name], ["m"], keepdims=0))
    inits.append(numpy_helper.from_array(np.zeros((), np.float32), "zero"))
    nodes.append(helper.make_node("Mul", ["m", "zero"], ["z"]))
    for k, (name, value) in enumerate(outputs.items()):
        value = np.asarray(value, np.float32)
        inits.append(numpy_helper.from_array(value, f"c{k}"))
        nodes.append(helper.make_node("Add", [f"c{k}", "z"], [name]))
        outs.append((name, "float32", list(value.shape)))
    return make_model(
        [(input_name, "float32", [1, 3, height, width])],
        outs,
        nodes,
        path=path,
        initializers=inits,
    )


def conv_standin(path: str | Path, width: int = 24, layers: int = 3) -> None:
    """DA2 I/O (`image` [B,3,H,W] -> `depth` [B,H,W]) doing real convolution work."""
    rng = np.random.default_rng(0)
    nodes, inits = [], []
    prev, channels = "image", 3
    for k in range(layers):
        weight = (rng.standard_normal((width, channels, 3, 3)) * 0.1).astype(np.float32)
        inits.append(numpy_helper.from_array(weight, f"w{k}"))
        nodes.append(helper.make_node("Conv", [prev, f"w{k}"], [f"c{k}"], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("Relu", [f"c{k}"], [f"r{k}"]))
        prev, channels = f"r{k}", width
    inits.append(
        numpy_helper.from_array(
            (rng.standard_normal((1, width, 1, 1)) * 0.1).astype(np.float32), "head"
        )
    )
    inits.append(numpy_helper.from_array(np.array([1], np.int64), "axis"))
    nodes += [
        helper.make_node("Conv", [prev, "head"], ["h"]),
        helper.make_node("Softplus", ["h"], ["sp"]),
        helper.make_node("Squeeze", ["sp", "axis"], ["depth"]),
    ]
    graph = helper.make_graph(
        nodes,
        "conv_standin",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["b", 3, "h", "w"])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, ["b", "h", "w"])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, path)
