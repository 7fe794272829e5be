"""Confidence weights of the paper: W = C ** f(k), f(k) = (k - start) / period.

Shapes: ``...`` any batch axes (views), H, W image rows and columns.
"""

from __future__ import annotations

import numpy as np

from priorbake.checks import check_dtype, check_shape, expected

__all__ = ["confidence_exponent", "confidence_weight"]


def confidence_exponent(
    iteration: int, start: int = 3000, period: int = 3000, end: int | None = None
) -> float | None:
    """The exponent f(k) = (k - start) / period, or None where the priors are off.

    Priors are off before ``start`` and, when ``end`` is given, after ``end``.
    """
    if period <= 0:
        raise expected("period", "a positive number of iterations", period)
    if iteration < start or (end is not None and iteration > end):
        return None
    return (iteration - start) / period


def confidence_weight(
    conf: np.ndarray,
    iteration: int,
    start: int = 3000,
    period: int = 3000,
    end: int | None = None,
) -> np.ndarray:
    """Per-pixel weight ``C ** ((k - start) / period)``; zero before ``start`` (and after ``end``).

    At ``k == start`` every pixel weighs 1; as training goes on, low-confidence
    pixels fade out. Non-finite confidence (padding) weighs 0.

    Args:
        conf: (..., H, W) float normalised confidence in [0, 1].
        iteration: the training iteration k.
        start: first iteration that uses the priors.
        period: iterations over which the exponent grows by 1.
        end: last iteration that uses the priors, or None.
    Returns:
        (..., H, W) float32 (float64 for float64 input).
    """
    conf = np.asarray(conf)
    check_shape("conf", conf, "... H W")
    check_dtype("conf", conf, "floating")
    dtype = np.float64 if conf.dtype == np.float64 else np.float32
    exponent = confidence_exponent(iteration, start, period, end)
    if exponent is None:
        return np.zeros(conf.shape, dtype=dtype)
    c = conf.astype(dtype, copy=False)
    finite = np.isfinite(c)
    with np.errstate(invalid="ignore"):
        weight = np.power(np.clip(np.where(finite, c, 0), 0, 1), dtype(exponent))
    return np.where(finite, weight, 0).astype(dtype, copy=False)
