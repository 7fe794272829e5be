"""Depth from a model's map and a fitted affine map, kept where it is a depth.

Pure functions over one (H, W) map; the bake's alignment and the evaluation's
per-view fit to ground truth use the same ones.

Shapes use the same letters everywhere: V views, H, W image rows and columns,
P points, ``...`` any batch axes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["apply_scale_shift", "fitted_depth", "positive_depth"]


def apply_scale_shift(
    depth_model: np.ndarray, scale: float, shift: float, depth_kind: str
) -> np.ndarray:
    """Depth from a model map and its fitted affine map.

    Disparity is fitted in inverse depth (``1/z = scale * d + shift``), so it is
    inverted, NaN where the fit is not positive; depth is ``scale * d + shift``.

    Args:
        depth_model: (H, W) float. depth_kind: ``disparity`` or a depth kind.
    Returns:
        (H, W) float32 for a float32 map (computed in float32: a bake's maps are
        float32 and every step in float64 doubled the memory traffic), else float64.
    """
    depth_model = np.asarray(depth_model)
    dtype = np.float32 if depth_model.dtype == np.float32 else np.float64
    fitted = np.multiply(depth_model, dtype(scale), dtype=dtype)
    fitted += dtype(shift)
    if depth_kind != "disparity":
        return fitted
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inverse = np.divide(dtype(1.0), fitted)
    # where the fit is not positive (0 gives inf, a negative value a negative depth)
    inverse[~(fitted > 0)] = np.nan
    return inverse


def positive_depth(depth: np.ndarray) -> np.ndarray:
    """float32 depth, NaN where not positive or too large for float32 (a disparity near 0).

    Args:
        depth: (...) float.
    Returns:
        (...) float32, every value in (0, inf) or NaN.
    """
    depth = np.asarray(depth)
    with np.errstate(invalid="ignore", over="ignore"):
        if depth.dtype != np.float32:
            depth = np.where(depth < np.finfo(np.float32).max, depth, np.inf).astype(np.float32)
        ok = depth > 0
        ok &= depth < np.inf
        return np.where(ok, depth, np.float32(np.nan))


def fitted_depth(
    depth_model: np.ndarray, scale: float, shift: float, depth_kind: str
) -> np.ndarray:
    """``positive_depth(apply_scale_shift(...))`` of a float32 map in one buffer.

    The same numbers: a disparity whose fit is not positive inverts to a
    negative value, -inf, +inf (0) or 0 (inf), and all of them fail
    ``0 < depth < inf`` as they fail the fit's ``> 0`` test. Five passes over
    the map instead of eleven (a bake does this for every view).

    Args:
        depth_model: (H, W) float. scale, shift: the fit. depth_kind: as for
            :func:`apply_scale_shift`.
    Returns:
        (H, W) float32, every value in (0, inf) or NaN.
    """
    if depth_model.dtype != np.float32:
        return positive_depth(apply_scale_shift(depth_model, scale, shift, depth_kind))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        depth = np.multiply(depth_model, np.float32(scale))
        depth += np.float32(shift)
        if depth_kind == "disparity":
            np.divide(np.float32(1.0), depth, out=depth)
        bad = depth < np.inf
        np.logical_not(bad, out=bad)
        bad |= ~(depth > 0)
    depth[bad] = np.nan
    return depth
