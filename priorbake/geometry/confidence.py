"""Confidence normalisation (per view, min-max).

Shapes use the same letters everywhere: V views, H, W image rows and columns,
P points, ``...`` any batch axes.
"""

from __future__ import annotations

import numpy as np

from priorbake.checks import check_dtype, check_shape

__all__ = ["normalize_confidence"]


def normalize_confidence(conf: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per-view min-max normalisation ``(c - min) / (max - min)``.

    Min and max are taken over finite pixels inside ``mask``; pixels outside
    the mask or non-finite are 0. A constant confidence maps to 1 everywhere
    valid (equally confident).

    Args:
        conf: (H, W) float raw confidence.
        mask: (H, W) bool or None (all pixels).
    Returns:
        (H, W) float32 in [0, 1].
    """
    conf = np.asarray(conf)
    dims = check_shape("conf", conf, "H W")
    check_dtype("conf", conf, "floating")
    valid = np.isfinite(conf)
    if mask is not None:
        mask = np.asarray(mask)
        check_shape("mask", mask, "H W", dims)
        check_dtype("mask", mask, "bool")
        valid &= mask
    out = np.zeros(conf.shape, dtype=np.float32)
    if not valid.any():
        return out
    c = conf.astype(np.float64)
    lo, hi = float(c[valid].min()), float(c[valid].max())
    if hi > lo:
        out[valid] = ((c[valid] - lo) / (hi - lo)).astype(np.float32)
    else:
        out[valid] = 1.0
    return np.clip(out, 0.0, 1.0)
