"""Resampling maps between sizes: NaN-aware, edge-aware for depth, unit normals.

Pure numpy + OpenCV. Shapes use the letters of :mod:`priorbake.geometry`;
sizes are (w, h); pixel coordinates use the +0.5 pixel-centre convention.
"""

from __future__ import annotations

import cv2
import numpy as np

from priorbake.checks import as_K, as_size, check_dtype, check_shape
from priorbake.errors import InputError

__all__ = [
    "resize_depth_edge_aware",
    "resize_map",
    "resize_normals",
    "sample_bilinear",
    "scale_intrinsics",
]


_CV2_INTERPOLATION = {
    "linear": cv2.INTER_LINEAR,
    "cubic": cv2.INTER_CUBIC,
    "area": cv2.INTER_AREA,
}


def _nearest_index(n_in: int, n_out: int) -> np.ndarray:
    # Centre-aligned nearest: target pixel centre (k + 0.5) maps to source (k + 0.5) * n_in / n_out.
    idx = np.floor((np.arange(n_out) + 0.5) * (n_in / n_out)).astype(np.int64)
    return np.clip(idx, 0, n_in - 1)


def _cv2_resize(x: np.ndarray, size: tuple[int, int], flag: int) -> np.ndarray:
    out = cv2.resize(x, size, interpolation=flag)
    if x.ndim == 3 and out.ndim == 2:  # cv2 drops a single channel axis
        out = out[..., None]
    return out


def resize_map(x: np.ndarray, size: tuple[int, int], interpolation: str = "linear") -> np.ndarray:
    """Resize a map to ``size``, NaN-aware.

    "nearest" is centre-aligned and keeps any dtype (NaN stays where it was).
    "linear", "cubic" and "area" are validity-weighted: invalid (non-finite)
    pixels get zero weight, so NaN never bleeds into valid pixels; a target
    pixel whose footprint is less than half valid is NaN. For (H, W, C) maps a
    pixel is valid when all its channels are finite.

    Args:
        x: (H, W) or (H, W, C) map.
        size: (w, h) target size.
        interpolation: "linear", "nearest", "cubic" or "area".
    Returns:
        (h, w) or (h, w, C); float64 input stays float64, other floats become float32.
    """
    x = np.asarray(x)
    check_shape("x", x, "H W | H W C")
    w, h = as_size("size", size)
    if interpolation == "nearest":
        rows = _nearest_index(x.shape[0], h)
        cols = _nearest_index(x.shape[1], w)
        return x[rows[:, None], cols[None, :]]
    if interpolation not in _CV2_INTERPOLATION:
        raise InputError(
            f"interpolation: expected one of linear, nearest, cubic, area, got {interpolation!r}"
        )
    check_dtype("x", x, "floating")
    if (x.shape[1], x.shape[0]) == (w, h):
        return x.astype(np.float64 if x.dtype == np.float64 else np.float32, copy=True)
    dtype = np.float64 if x.dtype == np.float64 else np.float32
    x = x.astype(dtype, copy=False)
    flag = _CV2_INTERPOLATION[interpolation]
    valid = np.isfinite(x) if x.ndim == 2 else np.isfinite(x).all(axis=-1)
    if valid.all():
        return _cv2_resize(x, (w, h), flag).astype(dtype, copy=False)
    weight = valid.astype(dtype)
    filled = np.where(valid[..., None] if x.ndim == 3 else valid, x, 0).astype(dtype)
    num = _cv2_resize(filled, (w, h), flag)
    den = _cv2_resize(weight, (w, h), flag)
    keep = den >= 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / (den[..., None] if x.ndim == 3 else den)
    out[~keep] = np.nan
    return out.astype(dtype, copy=False)


def resize_depth_edge_aware(
    depth: np.ndarray, size: tuple[int, int], *, relative_jump: float = 0.05
) -> np.ndarray:
    """Resize a depth map without ever blending across depth edges.

    Where the source footprint of a target pixel is smooth (its depth range is
    below ``relative_jump`` times its smallest depth, and it has no NaN), the
    value is interpolated (bilinear upscaling, area downscaling); elsewhere the
    nearest source sample is taken, so edges keep real depths of one side or
    the other and NaN holes neither grow nor shrink.

    Args:
        depth: (H, W) float z-depth, NaN where invalid.
        size: (w, h) target size.
        relative_jump: depth range / depth above which a footprint is an edge.
    Returns:
        (h, w) float32.
    """
    depth = np.asarray(depth)
    check_shape("depth", depth, "H W")
    check_dtype("depth", depth, "floating")
    w, h = as_size("size", size)
    src = depth.astype(np.float32)
    nearest = resize_map(src, (w, h), "nearest")
    if (src.shape[1], src.shape[0]) == (w, h):
        return nearest.copy()
    downscale = w < src.shape[1] or h < src.shape[0]
    smooth = resize_map(src, (w, h), "area" if downscale else "linear")
    # Footprint of a target pixel in source pixels, plus the interpolation taps.
    ky = int(np.ceil(src.shape[0] / h)) + 2
    kx = int(np.ceil(src.shape[1] / w)) + 2
    kernel = np.ones((ky, kx), dtype=np.uint8)
    finite = np.isfinite(src)
    lo = cv2.erode(np.where(finite, src, np.inf).astype(np.float32), kernel)
    hi = cv2.dilate(np.where(finite, src, -np.inf).astype(np.float32), kernel)
    any_nan = cv2.dilate((~finite).astype(np.uint8), kernel) > 0
    lo_t = resize_map(lo, (w, h), "nearest")
    hi_t = resize_map(hi, (w, h), "nearest")
    nan_t = resize_map(any_nan, (w, h), "nearest")
    # windows without a finite value hold -+FLT_MAX (OpenCV's border for erode
    # and dilate) or -+inf: their difference overflows, and they are edges anyway
    with np.errstate(invalid="ignore", over="ignore"):
        edge = nan_t | ~((hi_t - lo_t) <= relative_jump * np.abs(lo_t))
    return np.where(edge | ~np.isfinite(smooth), nearest, smooth).astype(np.float32)


def resize_normals(normal: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a normal map (validity-weighted bilinear) and re-normalise it.

    Args:
        normal: (H, W, 3) float unit normals, NaN where invalid.
        size: (w, h) target size.
    Returns:
        (h, w, 3) float32 unit normals; NaN where invalid or where the
        interpolated vector vanishes.
    """
    normal = np.asarray(normal)
    check_shape("normal", normal, "H W 3")
    check_dtype("normal", normal, "floating")
    w, h = as_size("size", size)
    src = normal.astype(np.float32)
    downscale = w < src.shape[1] or h < src.shape[0]
    out = resize_map(src, (w, h), "area" if downscale else "linear").astype(np.float64)
    length = np.linalg.norm(out, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(length > 1e-6, out / length, np.nan)
    return out.astype(np.float32)


def scale_intrinsics(
    K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]
) -> np.ndarray:
    """Intrinsics of the same camera after resizing its image.

    With pixel centres at +0.5, image coordinates scale linearly with the image
    size, so fx, skew, cx scale by w'/w and fy, cy by h'/h.

    Args:
        K: (3, 3) intrinsics at ``from_size``.
        from_size: (w, h) of the image K describes.
        to_size: (w', h') of the resized image.
    Returns:
        (3, 3) float64 intrinsics at ``to_size``.
    """
    K = as_K(K)
    w0, h0 = as_size("from_size", from_size)
    w1, h1 = as_size("to_size", to_size)
    S = np.diag([w1 / w0, h1 / h0, 1.0])
    return S @ K


def sample_bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a map at continuous pixel coordinates.

    Coordinates follow the +0.5 convention (pixel (j, i) has its centre at
    (j + 0.5, i + 0.5)). Points inside the image but within half a pixel of
    its border take the edge value; points outside [0, W] x [0, H] (or NaN)
    are NaN. A NaN tap with non-zero weight makes the sample NaN.

    Args:
        img: (H, W) or (H, W, C) float map.
        xy: (P, 2) float pixel coordinates (x, y).
    Returns:
        (P,) or (P, C) float64.
    """
    img = np.asarray(img)
    check_shape("img", img, "H W | H W C")
    check_dtype("img", img, "floating")
    xy = np.asarray(xy, dtype=np.float64)
    check_shape("xy", xy, "P 2")
    h, w = img.shape[:2]
    x, y = xy[:, 0], xy[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (x >= 0) & (x <= w) & (y >= 0) & (y <= h)
    u = np.clip(np.nan_to_num(x) - 0.5, 0, w - 1)
    v = np.clip(np.nan_to_num(y) - 0.5, 0, h - 1)
    j0 = np.minimum(np.floor(u).astype(np.int64), max(w - 2, 0))
    i0 = np.minimum(np.floor(v).astype(np.int64), max(h - 2, 0))
    j1 = np.minimum(j0 + 1, w - 1)
    i1 = np.minimum(i0 + 1, h - 1)
    fu = u - j0
    fv = v - i0
    out = np.zeros(img.shape[2:], dtype=np.float64)
    for ii, jj, wt in (
        (i0, j0, (1 - fv) * (1 - fu)),
        (i0, j1, (1 - fv) * fu),
        (i1, j0, fv * (1 - fu)),
        (i1, j1, fv * fu),
    ):
        wt = wt if img.ndim == 2 else wt[:, None]
        tap = img[ii, jj].astype(np.float64)  # the taps only, not the whole map
        out = out + np.where(wt == 0, 0.0, wt * tap)
    out = np.asarray(out, dtype=np.float64)
    if img.ndim == 2:
        out = np.where(inside, out, np.nan)
    else:
        out = np.where(inside[:, None], out, np.nan)
    return out
