"""VGGT's pre-processing and its exact inverse, as pure functions.

The public export (``input_images`` [S, 3, 518, 518], RGB in [0, 1]) takes
VGGT's "pad" preprocessing; exports with a dynamic height take "crop"
preprocessing. Both are pure functions here, and so is their exact inverse:

Pad (:func:`pad_geometry`, :func:`preprocess_pad`, :func:`unpad`)
    Resize the view (alpha already composited on white) so that its long side
    is 518 and its short side ``round(s * 518 / long / 14) * 14`` (bicubic,
    ``cv2.INTER_CUBIC``, clipped to [0, 1]), then centre-pad with 1.0 to
    518 x 518. Undo: cut the resized content out of the 518 x 518 output and
    resample it to the view's own size (bilinear, exact pixel-centre mapping:
    view pixel ``j`` samples content coordinate ``(j + 0.5) * rw / w - 0.5``).
Crop (:func:`crop_geometry`, :func:`preprocess_crop`, :func:`uncrop`)
    Width 518 and height ``round(h * 518 / w / 14) * 14``; a view taller than
    that is centre-cropped to 518 rows. A view wider than tall always has a
    height below 518 and is never cropped. Views of one pass are padded with
    1.0 (centred) to the tallest view's height, as VGGT's own loader does.
    Undo: the crop maps back to its band of view rows; **rows outside the crop
    have no prediction: NaN in both depth and raw confidence** (the bake
    loop's min-max ignores them and stores normalised confidence 0 there).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from priorbake.checks import as_size, check_array, expected

__all__ = [
    "PATCH",
    "PREPROCESS_MODES",
    "VGGT_SIZE",
    "Placement",
    "crop_geometry",
    "pad_geometry",
    "place_batch",
    "preprocess_crop",
    "preprocess_pad",
    "uncrop",
    "unpad",
    "unplace",
]

#: VGGT's input size (pixels) and patch size.
VGGT_SIZE = 518
PATCH = 14
PREPROCESS_MODES = ("pad", "crop")


# --------------------------------------------------------------------------- geometry of pre-processing


def _scaled_side(side: int, other: int) -> int:
    """``round(side * 518 / other / 14) * 14``, VGGT's own expression and rounding."""
    return max(PATCH, round(side * (VGGT_SIZE / other) / PATCH) * PATCH)


def pad_geometry(size: tuple[int, int]) -> tuple[int, int, int, int]:
    """Where a view goes in the 518 x 518 "pad" input.

    Args:
        size: the view's (width, height).
    Returns:
        (resized_w, resized_h, offset_x, offset_y): the view is resized to
        resized_w x resized_h and its top-left pixel lands at column offset_x,
        row offset_y (centred; an odd remainder puts the extra pad row/column
        at the bottom/right, as VGGT does).
    """
    w, h = as_size("size", size)
    if w >= h:
        rw, rh = VGGT_SIZE, _scaled_side(h, w)
    else:
        rw, rh = _scaled_side(w, h), VGGT_SIZE
    rw, rh = min(rw, VGGT_SIZE), min(rh, VGGT_SIZE)
    return rw, rh, (VGGT_SIZE - rw) // 2, (VGGT_SIZE - rh) // 2


def crop_geometry(size: tuple[int, int]) -> tuple[int, int, int]:
    """Where a view goes in a "crop" input (width 518, height a multiple of 14).

    Args:
        size: the view's (width, height).
    Returns:
        (resized_h, crop_top, frame_h): the view is resized to 518 x resized_h;
        rows crop_top .. crop_top + frame_h - 1 of that are fed (frame_h =
        min(resized_h, 518); crop_top = 0 unless the view is cropped, which
        never happens to a view wider than tall).
    """
    w, h = as_size("size", size)
    rh = _scaled_side(h, w)
    if rh <= VGGT_SIZE:
        return rh, 0, rh
    return rh, (rh - VGGT_SIZE) // 2, VGGT_SIZE


@dataclass(frozen=True)
class Placement:
    """Where one view's pixels sit in the model's input frame.

    The view (w, h) is resized to ``resized`` (rw, rh) and its top-left
    resized pixel is put at frame column ``x0``, row ``y0`` (``y0 < 0`` when
    the top is cropped away). The frame is ``frame`` (W, H) pixels.
    """

    size: tuple[int, int]
    resized: tuple[int, int]
    x0: int
    y0: int
    frame: tuple[int, int]

    @property
    def visible(self) -> tuple[int, int, int, int]:
        """(x_lo, y_lo, x_hi, y_hi): the frame pixels that hold this view, end exclusive."""
        fw, fh = self.frame
        rw, rh = self.resized
        return max(self.x0, 0), max(self.y0, 0), min(self.x0 + rw, fw), min(self.y0 + rh, fh)

    def as_dict(self) -> dict:
        return {
            "size": list(self.size),
            "resized": list(self.resized),
            "x0": self.x0,
            "y0": self.y0,
            "frame": list(self.frame),
        }


def _pad_placement(size: tuple[int, int]) -> Placement:
    rw, rh, ox, oy = pad_geometry(size)
    return Placement(as_size("size", size), (rw, rh), ox, oy, (VGGT_SIZE, VGGT_SIZE))


def _crop_placement(size: tuple[int, int], frame_h: int | None = None) -> Placement:
    rh, top, fh = crop_geometry(size)
    frame_h = fh if frame_h is None else frame_h
    return Placement(
        as_size("size", size), (VGGT_SIZE, rh), 0, (frame_h - fh) // 2 - top, (VGGT_SIZE, frame_h)
    )


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = check_array("rgb", rgb, "H W 3", "floating")
    if rgb.size == 0:
        raise expected("rgb", "at least one pixel", rgb.shape)
    return rgb.astype(np.float32, copy=False)


def _place(rgb: np.ndarray, placement: Placement, out: np.ndarray) -> None:
    """Resize ``rgb`` (H, W, 3) into ``out`` (3, H_frame, W_frame): its visible part, 1.0 elsewhere."""
    rw, rh = placement.resized
    h, w = rgb.shape[:2]
    if (w, h) == (rw, rh):
        resized = rgb
    else:
        resized = cv2.resize(rgb, (rw, rh), interpolation=cv2.INTER_CUBIC)
    resized = np.clip(resized, 0.0, 1.0, out=None if resized is rgb else resized)
    x_lo, y_lo, x_hi, y_hi = placement.visible
    part = resized[
        y_lo - placement.y0 : y_hi - placement.y0, x_lo - placement.x0 : x_hi - placement.x0
    ]
    out[:, y_lo:y_hi, x_lo:x_hi] = np.moveaxis(part, 2, 0)
    # the pad (``out`` may be uninitialised: every pixel is written once)
    out[:, :y_lo] = 1.0
    out[:, y_hi:] = 1.0
    out[:, y_lo:y_hi, :x_lo] = 1.0
    out[:, y_lo:y_hi, x_hi:] = 1.0


def preprocess_pad(rgb: np.ndarray) -> np.ndarray:
    """One view as the "pad" input expects it.

    Args:
        rgb: (H, W, 3) float RGB in [0, 1], alpha composited on white.
    Returns:
        (3, 518, 518) float32: resized (bicubic, clipped) and centre-padded with 1.0.
    """
    rgb = _check_rgb(rgb)
    placement = _pad_placement((rgb.shape[1], rgb.shape[0]))
    out = np.empty((3, VGGT_SIZE, VGGT_SIZE), dtype=np.float32)
    _place(rgb, placement, out)
    return out


def preprocess_crop(rgb: np.ndarray) -> np.ndarray:
    """One view as the "crop" input expects it.

    Args:
        rgb: (H, W, 3) float RGB in [0, 1].
    Returns:
        (3, frame_h, 518) float32 with frame_h = :func:`crop_geometry`'s third value.
    """
    rgb = _check_rgb(rgb)
    placement = _crop_placement((rgb.shape[1], rgb.shape[0]))
    out = np.empty((3, placement.frame[1], VGGT_SIZE), dtype=np.float32)
    _place(rgb, placement, out)
    return out


def place_batch(rgbs: list[np.ndarray], mode: str) -> tuple[np.ndarray, list[Placement]]:
    """The model input of one pass.

    Args:
        rgbs: S views, each (H_i, W_i, 3) float RGB in [0, 1]; sizes may differ.
        mode: ``"pad"`` or ``"crop"`` (views padded with 1.0, centred, to the
            tallest view's height).
    Returns:
        (S, 3, H, W) float32 input and each view's :class:`Placement`.
    """
    if mode not in PREPROCESS_MODES:
        raise ValueError(f"mode: expected one of {PREPROCESS_MODES}, got {mode!r}")
    if not rgbs:
        raise expected("rgbs", "at least one view", "none")
    rgbs = [_check_rgb(r) for r in rgbs]
    sizes = [(r.shape[1], r.shape[0]) for r in rgbs]
    if mode == "pad":
        placements = [_pad_placement(s) for s in sizes]
    else:
        frame_h = max(crop_geometry(s)[2] for s in sizes)
        placements = [_crop_placement(s, frame_h) for s in sizes]
    fw, fh = placements[0].frame
    batch = np.empty((len(rgbs), 3, fh, fw), dtype=np.float32)
    for k, (rgb, placement) in enumerate(zip(rgbs, placements, strict=True)):
        _place(rgb, placement, batch[k])
    return batch, placements


# --------------------------------------------------------------------------- undoing it


def _axis(coords: np.ndarray, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear-interpolation taps along one axis, clamped to pixels lo..hi (inclusive)."""
    c = np.clip(coords, lo, hi)
    i0 = np.minimum(np.floor(c).astype(np.int64), hi)
    i1 = np.minimum(i0 + 1, hi)
    return i0, i1, c - i0


def unplace(values: np.ndarray, placement: Placement, fill: float = np.nan) -> np.ndarray:
    """Bring one output map back to its view: the exact inverse of the placement.

    The output may be at another resolution than the input frame (it is taken
    to cover the same field). View pixel (i, j) has its centre at frame
    coordinate ``(x0 + (j + 0.5) * rw / w, y0 + (i + 0.5) * rh / h)`` (pixel
    edges at integers); it is sampled bilinearly from the output, clamped to
    the pixels that hold this view (the pad never bleeds in). View pixels whose
    centre falls outside the visible part of the frame (cropped rows) get ``fill``.

    Args:
        values: (H_out, W_out) float output map of this view.
        placement: the view's :class:`Placement`.
        fill: value where the view has no prediction.
    Returns:
        (h, w) float32 at the view's size.
    """
    values = check_array("values", values, "H W")
    h_out, w_out = values.shape
    fw, fh = placement.frame
    sx, sy = w_out / fw, h_out / fh
    w, h = placement.size
    rw, rh = placement.resized
    x_lo, y_lo, x_hi, y_hi = placement.visible
    fx = placement.x0 + (np.arange(w) + 0.5) * (rw / w)
    fy = placement.y0 + (np.arange(h) + 0.5) * (rh / h)
    cx0, cx1, wx = _axis(fx * sx - 0.5, int(np.ceil(x_lo * sx)), int(np.floor(x_hi * sx)) - 1)
    cy0, cy1, wy = _axis(fy * sy - 0.5, int(np.ceil(y_lo * sy)), int(np.floor(y_hi * sy)) - 1)
    # Rows first, then float64: only the rows the view needs are converted.
    # a + w (b - a) returns a constant exactly (a == b), which (1 - w) a + w b does not.
    with np.errstate(invalid="ignore", over="ignore"):
        top, bottom = values[cy0].astype(np.float64), values[cy1].astype(np.float64)
        rows = top + wy[:, None] * (bottom - top)
        left, right = rows[:, cx0], rows[:, cx1]
        out = (left + wx[None, :] * (right - left)).astype(np.float32)
    outside_y = (fy < y_lo) | (fy >= y_hi)
    outside_x = (fx < x_lo) | (fx >= x_hi)
    if outside_y.any() or outside_x.any():
        out[outside_y, :] = fill
        out[:, outside_x] = fill
    return out


def unpad(values: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`preprocess_pad` for one output map.

    Args:
        values: (518, 518) float output map (or any resolution covering the same frame).
        size: the view's (width, height).
    Returns:
        (height, width) float32: the content region, resampled bilinearly to the view.
    """
    return unplace(values, _pad_placement(size))


def uncrop(values: np.ndarray, size: tuple[int, int], fill: float = np.nan) -> np.ndarray:
    """Inverse of :func:`preprocess_crop` for one output map.

    Args:
        values: (frame_h, 518) float output map.
        size: the view's (width, height).
        fill: value of view rows outside the crop (NaN: no prediction).
    Returns:
        (height, width) float32.
    """
    return unplace(values, _crop_placement(size), fill)
