"""Pure metrics of a prior against ground truth: depth and normal errors, confidence quality.

Shapes are in the docstrings; nothing here reads files or a cache
(:mod:`priorbake.evaluate.ground_truth` reads the ground truth, :mod:`priorbake.evaluate.evaluation`
compares a cache with it).

Confidence quality follows the sparsification protocol: remove pixels in
order of increasing confidence and follow the mean error of those left; the
oracle removes the largest errors first; AUSE is the area between the two.
A random order keeps the mean error flat, so its AUSE is the area between the
mean error and the oracle; a useful confidence has an AUSE well below it.
"""

from __future__ import annotations

import math

import numpy as np

# One threshold for the whole method: the bake's affine fit keeps pixels with C > 0.5.
from priorbake.bake.align import CONFIDENT
from priorbake.checks import Dims, check_array, check_shape

__all__ = [
    "CONFIDENT",
    "SPARSIFICATION_STEPS",
    "ause",
    "curve_area",
    "depth_arrays",
    "depth_metrics",
    "depth_stats",
    "error_split",
    "normal_angular_error",
    "random_ause",
    "sparsification",
]

SPARSIFICATION_STEPS = 20


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """AbsRel, RMSE and delta < 1.25 of a depth map where both maps are valid.

    Args:
        pred: (H, W) float depth, NaN where invalid.
        gt: (H, W) float depth, NaN where invalid.
        mask: (H, W) bool pixels to evaluate, or None for all.
    Returns:
        {abs_rel, rmse, delta_1_25, pixels}; the metrics are NaN when no pixel qualifies.
    """
    dims: Dims = {}
    gt = check_array("gt", gt, "H W", "floating", dims)
    pred = check_array("pred", pred, "H W", "floating", dims)
    if mask is None:
        mask = np.ones(gt.shape, dtype=bool)
    else:
        mask = np.asarray(mask, dtype=bool)
        check_shape("mask", mask, "H W", dims)
    _, err, sq, ratio = depth_arrays(pred, gt, mask)
    return {**depth_stats(err, sq, ratio), "pixels": int(len(err))}


def depth_arrays(pred: np.ndarray, gt: np.ndarray, fg: np.ndarray):
    """Per-pixel depth errors where ``fg`` holds and both depths are valid.

    Returns (ok (H, W) bool, abs rel error (P,), squared error (P,),
    max(pred/gt, gt/pred) (P,)), float64, so that per-view and pooled metrics
    are computed from the same values.
    """
    ok = fg & np.isfinite(pred) & np.isfinite(gt) & (gt > 0)
    p = pred[ok].astype(np.float64)
    g = gt[ok].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(p / g, g / p)
    return ok, np.abs(p - g) / g, (p - g) ** 2, ratio


def depth_stats(err: np.ndarray, sq: np.ndarray, ratio: np.ndarray) -> dict:
    """{abs_rel, rmse, delta_1_25} of :func:`depth_arrays`' (P,) values; NaN when P = 0."""
    if len(err) == 0:
        return {"abs_rel": math.nan, "rmse": math.nan, "delta_1_25": math.nan}
    return {
        "abs_rel": float(err.mean()),
        "rmse": float(np.sqrt(sq.mean())),
        "delta_1_25": float(np.mean(ratio < 1.25)),
    }


def normal_angular_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Angle between two normal maps in degrees.

    Args:
        pred: (H, W, 3) float normals (need not be unit), NaN where invalid.
        gt: (H, W, 3) float normals, NaN where invalid.
    Returns:
        (H, W) float64 degrees in [0, 180]; NaN where either is invalid or zero.
    """
    dims: Dims = {}
    gt = check_array("gt", gt, "H W 3", "floating", dims)
    pred = check_array("pred", pred, "H W 3", "floating", dims)
    p = pred.astype(np.float64)
    g = gt.astype(np.float64)
    norm = np.linalg.norm(p, axis=-1) * np.linalg.norm(g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("hwc,hwc->hw", p, g) / norm
    cos = np.where(norm > 0, cos, np.nan)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _check_error(error: np.ndarray, dims: Dims | None = None) -> np.ndarray:
    error = np.asarray(error, dtype=np.float64)
    check_shape("error", error, "P", dims)
    return error


def _check_pair(error: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dims: Dims = {}
    error = _check_error(error, dims)
    confidence = np.asarray(confidence, dtype=np.float64)
    check_shape("confidence", confidence, "P", dims)
    return error, confidence


def _fractions(steps: int) -> np.ndarray:
    if steps < 2:
        raise ValueError(f"steps: expected at least 2, got {steps}")
    return np.arange(steps) / steps


def _remaining_means(
    sorted_error: np.ndarray, group_ends: np.ndarray, removed: np.ndarray
) -> np.ndarray:
    """Mean error left after removing the first ``removed`` of the sorted errors.

    ``group_ends`` (exclusive) delimit runs of tied keys; a cut inside a run
    removes the expected share of it (ties are in no order), so the result
    does not depend on how a sort happened to order equal keys.
    """
    n = len(sorted_error)
    suffix = np.concatenate([np.cumsum(sorted_error[::-1])[::-1], [0.0]])  # suffix[k] = sum of [k:]
    starts = np.concatenate([[0], group_ends[:-1]])
    out = np.empty(len(removed))
    for i, k in enumerate(removed):
        left = n - k
        if left <= 0:
            out[i] = math.nan
            continue
        g = int(np.searchsorted(group_ends, k, side="right"))
        if g >= len(group_ends):
            out[i] = math.nan
            continue
        start, end = int(starts[g]), int(group_ends[g])
        group_sum = suffix[start] - suffix[end]
        kept_in_group = end - k
        total = suffix[end] + group_sum * kept_in_group / (end - start)
        out[i] = total / left
    return out


def sparsification(
    error: np.ndarray, confidence: np.ndarray, steps: int = SPARSIFICATION_STEPS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparsification curve of a confidence and the oracle curve.

    Args:
        error: (P,) per-pixel error (e.g. absolute relative depth error), finite.
        confidence: (P,) confidence, higher = more trusted.
        steps: number of fractions 0, 1/steps, ..., (steps - 1)/steps removed.
    Returns:
        fractions (S,), curve (S,) mean error left after removing that fraction
        of least confident pixels, oracle (S,) the same removing the largest
        errors first; S = steps.
    """
    error, confidence = _check_pair(error, confidence)
    fractions = _fractions(steps)
    n = len(error)
    if n == 0:
        nan = np.full(steps, math.nan)
        return fractions, nan, nan.copy()
    removed = np.floor(fractions * n).astype(np.int64)
    order = np.argsort(confidence, kind="stable")
    keys = confidence[order]
    ends = np.concatenate([np.flatnonzero(np.diff(keys) != 0) + 1, [n]])
    curve = _remaining_means(error[order], ends, removed)
    worst_first = np.sort(error)[::-1]
    oracle = _remaining_means(worst_first, np.arange(1, n + 1), removed)
    return fractions, curve, oracle


def curve_area(fractions: np.ndarray, values: np.ndarray) -> float:
    if not np.all(np.isfinite(values)):
        return math.nan
    return float(np.trapezoid(values, fractions))


def ause(error: np.ndarray, confidence: np.ndarray, steps: int = SPARSIFICATION_STEPS) -> float:
    """Area under the sparsification error: area between the curve and the oracle.

    Args:
        error: (P,) per-pixel error. confidence: (P,).
    Returns:
        The area over the removed fraction [0, (steps - 1)/steps], in error units; 0 for the oracle.
    """
    fractions, curve, oracle = sparsification(error, confidence, steps)
    return curve_area(fractions, curve - oracle)


def random_ause(error: np.ndarray, steps: int = SPARSIFICATION_STEPS) -> float:
    """Expected AUSE of a random confidence: its curve stays at the mean error.

    Args:
        error: (P,) per-pixel error.
    Returns:
        The area between the mean error and the oracle curve.
    """
    error = _check_error(error)
    if len(error) == 0:
        return math.nan
    fractions, _, oracle = sparsification(error, np.zeros_like(error), steps)
    return curve_area(fractions, float(error.mean()) - oracle)


def error_split(error: np.ndarray, confidence: np.ndarray, threshold: float = CONFIDENT) -> dict:
    """Mean error of the pixels above and at-or-below a confidence threshold.

    Args:
        error: (P,) per-pixel error. confidence: (P,) in [0, 1].
    Returns:
        {above, below, fraction_above}; a mean is NaN when its side is empty.
    """
    error, confidence = _check_pair(error, confidence)
    above = confidence > threshold
    return {
        "above": float(error[above].mean()) if above.any() else math.nan,
        "below": float(error[~above].mean()) if (~above).any() else math.nan,
        "fraction_above": float(above.mean()) if len(error) else math.nan,
    }
