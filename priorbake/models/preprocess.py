"""Feeding single-view models: network input size, image -> tensor, output map -> view.

Pure functions, driven by a spec's input policy (:class:`InputPolicy`). The
size rule (in order):

1. both of the ONNX input's H and W are static: that is the network size;
2. the spec gives ``width`` and ``height``: that size (a static axis still wins);
3. otherwise the scale ``s`` that brings the image's long side (``long_side``)
   or short side (``short_side``) to L, or a static axis to its size; each
   side becomes ``round(side * s / m) * m`` (at least m) for ``mode = "resize"``.

``mode = "resize"`` stretches the image to the network size (any aspect change
is undone when the output is resized back). ``mode = "pad"`` keeps the aspect:
the image is resized to fit (``round(side * s)``), centred, and padded with
``pad_value`` up to the network size (for dynamic axes: up to the next
multiple of m); the pad is cropped off the outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from priorbake.checks import as_size, check_array
from priorbake.errors import InputError, ShapeError

__all__ = [
    "InputPlan",
    "InputPolicy",
    "crop_to_view",
    "make_tensor",
    "plan_input",
    "resize_linear",
    "take_map",
    "take_vectors",
]

_CV2 = {
    "nearest": cv2.INTER_NEAREST,
    "linear": cv2.INTER_LINEAR,
    "cubic": cv2.INTER_CUBIC,
    "area": cv2.INTER_AREA,
    "lanczos": cv2.INTER_LANCZOS4,
}


@dataclass(frozen=True)
class InputPolicy:
    """How a spec wants images fed (see the module docstring for the size rule)."""

    layout: str = "nchw"
    channels: str = "rgb"
    value_range: tuple[float, float] = (0.0, 1.0)
    #: Per-channel (R, G, B) normalisation, applied after value_range.
    mean: tuple[float, ...] | None = None
    std: tuple[float, ...] | None = None
    mode: str = "resize"
    width: int | None = None
    height: int | None = None
    long_side: int | None = None
    short_side: int | None = None
    multiple_of: int = 1
    interpolation: str = "cubic"
    pad_value: float = 0.0

    def to_dict(self) -> dict:
        return {
            "layout": self.layout,
            "channels": self.channels,
            "range": list(self.value_range),
            "mean": list(self.mean) if self.mean is not None else None,
            "std": list(self.std) if self.std is not None else None,
            "mode": self.mode,
            "width": self.width,
            "height": self.height,
            "long_side": self.long_side,
            "short_side": self.short_side,
            "multiple_of": self.multiple_of,
            "interpolation": self.interpolation,
            "pad_value": self.pad_value,
        }


@dataclass(frozen=True)
class InputPlan:
    """Where a view's image goes in the network input.

    ``net_size`` (w, h) is the tensor's spatial size; the image occupies the
    box ``content`` = (x0, y0, w, h) of it (the whole of it unless padded).
    """

    net_size: tuple[int, int]
    content: tuple[int, int, int, int]

    @property
    def padded(self) -> bool:
        return self.content != (0, 0, *self.net_size)


def _static(d) -> int | None:
    return d if isinstance(d, int) and d > 0 else None


def _round_to(x: float, m: int) -> int:
    return max(m, int(round(x / m)) * m)


def _ceil_to(x: int, m: int) -> int:
    return max(m, int(math.ceil(x / m)) * m)


def plan_input(policy: InputPolicy, onnx_hw: tuple, view_size: tuple[int, int]) -> InputPlan:
    """Network size and content box for one view.

    Args:
        policy: the spec's input policy.
        onnx_hw: (H, W) of the ONNX input, int where static, else str/None.
        view_size: (w, h) of the view's image.
    """
    w, h = as_size("view_size", view_size)
    hs, ws = _static(onnx_hw[0]), _static(onnx_hw[1])
    m = policy.multiple_of
    fixed = None
    if hs and ws:
        fixed = (ws, hs)
    elif policy.width is not None and policy.height is not None:
        fixed = (ws or policy.width, hs or policy.height)
    if fixed is not None:
        nw, nh = fixed
        if policy.mode == "resize":
            return InputPlan((nw, nh), (0, 0, nw, nh))
        s = min(nw / w, nh / h)
        cw, ch = min(nw, max(1, round(w * s))), min(nh, max(1, round(h * s)))
        return InputPlan((nw, nh), ((nw - cw) // 2, (nh - ch) // 2, cw, ch))
    if ws:
        s = ws / w
    elif hs:
        s = hs / h
    elif policy.long_side is not None:
        s = policy.long_side / max(w, h)
    elif policy.short_side is not None:
        s = policy.short_side / min(w, h)
    else:
        raise InputError("input policy: give width and height, long_side or short_side")
    if policy.mode == "resize":
        nw = ws or _round_to(w * s, m)
        nh = hs or _round_to(h * s, m)
        return InputPlan((nw, nh), (0, 0, nw, nh))
    cw, ch = max(1, round(w * s)), max(1, round(h * s))
    if ws:
        cw = min(cw, ws)
    if hs:
        ch = min(ch, hs)
    nw = ws or _ceil_to(cw, m)
    nh = hs or _ceil_to(ch, m)
    return InputPlan((nw, nh), ((nw - cw) // 2, (nh - ch) // 2, cw, ch))


def make_tensor(rgb: np.ndarray, policy: InputPolicy, plan: InputPlan) -> np.ndarray:
    """The network input for one image.

    Args:
        rgb: (H, W, 3) float32 RGB in [0, 1].
    Returns:
        (1, 3, h, w) float32 for ``nchw`` (``(1, h, w, 3)`` for ``nhwc``) at
        ``plan.net_size``.
    """
    rgb = check_array("rgb", rgb, "H W 3", "floating")
    rgb = rgb.astype(np.float32, copy=False)
    nw, nh = plan.net_size
    x0, y0, cw, ch = plan.content
    if (rgb.shape[1], rgb.shape[0]) != (cw, ch):
        rgb = cv2.resize(rgb, (cw, ch), interpolation=_CV2[policy.interpolation])
    if plan.padded:
        canvas = np.full((nh, nw, 3), policy.pad_value, np.float32)
        canvas[y0 : y0 + ch, x0 : x0 + cw] = rgb
        rgb = canvas
    lo, hi = policy.value_range
    if policy.layout == "nchw":
        # Channel by channel into the tensor: the same float32 operations as the
        # (H, W, 3) expression below, without its full-size temporaries.
        out = np.empty((1, 3, rgb.shape[0], rgb.shape[1]), np.float32)
        for c, source in enumerate((2, 1, 0) if policy.channels == "bgr" else (0, 1, 2)):
            plane = out[0, c]
            if (lo, hi) != (0.0, 1.0):
                np.multiply(rgb[..., source], np.float32(hi - lo), out=plane)
                plane += np.float32(lo)
            else:
                np.copyto(plane, rgb[..., source])
            if policy.mean is not None:
                plane -= np.float32(policy.mean[c])
                plane /= np.float32(policy.std[c])
        return out
    if policy.channels == "bgr":
        rgb = rgb[..., ::-1]
    x = rgb * np.float32(hi - lo) + np.float32(lo) if (lo, hi) != (0.0, 1.0) else rgb
    if policy.mean is not None:
        x = (x - np.asarray(policy.mean, np.float32)) / np.asarray(policy.std, np.float32)
    return np.ascontiguousarray(x, dtype=np.float32)[None]


def take_map(arr: np.ndarray, name: str) -> np.ndarray:
    """A single-channel output (rank 2, 3 or 4) as (H, W): first batch item, channel squeezed."""
    a = np.asarray(arr)
    if a.ndim >= 3:
        a = a[0]
    if a.ndim == 3:
        if a.shape[0] == 1:
            a = a[0]
        elif a.shape[-1] == 1:
            a = a[..., 0]
        else:
            raise ShapeError(f"output {name}: expected one channel, got shape {list(arr.shape)}")
    if a.ndim != 2:
        raise ShapeError(f"output {name}: expected a map of rank 2-4, got shape {list(arr.shape)}")
    return a


def take_vectors(arr: np.ndarray, name: str) -> np.ndarray:
    """A 3-channel output ([B,3,H,W], [B,H,W,3], [3,H,W] or [H,W,3]) as (H, W, 3)."""
    a = np.asarray(arr)
    if a.ndim == 4:
        a = a[0]
    if a.ndim == 3 and a.shape[0] == 3:
        return a.transpose(1, 2, 0)
    if a.ndim == 3 and a.shape[-1] == 3:
        return a
    raise ShapeError(f"output {name}: expected 3 channels, got shape {list(arr.shape)}")


def resize_linear(x: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """cv2 bilinear resize (pixel centres aligned) of (H, W) or (H, W, 3) to size (w, h).

    Non-finite values propagate (the bake loop treats them as a failed view).
    """
    if (x.shape[1], x.shape[0]) == tuple(size):
        return x
    return cv2.resize(x, tuple(int(v) for v in size), interpolation=cv2.INTER_LINEAR)


def crop_to_view(x: np.ndarray, plan: InputPlan, view_size: tuple[int, int]) -> np.ndarray:
    """Bring an output map from network space to the view: crop the pad, resize.

    Args:
        x: (h, w) or (h, w, C) float32 output map; its size may differ from
           the network input (it is first resized to it when padded).
        view_size: (w, h) of the view.
    Returns:
        (H, W) or (H, W, C) float32 at the view's size.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    if plan.padded:
        x = resize_linear(x, plan.net_size)
        x0, y0, cw, ch = plan.content
        x = np.ascontiguousarray(x[y0 : y0 + ch, x0 : x0 + cw])
    return resize_linear(x, view_size)
