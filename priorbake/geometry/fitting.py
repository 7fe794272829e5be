"""Fits: scale and shift (least squares, robust) and Sim(3) (Umeyama).

Shapes use the same letters everywhere: V views, H, W image rows and columns,
P points, ``...`` any batch axes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from priorbake.checks import check_shape
from priorbake.errors import InputError

__all__ = ["fit_scale_shift", "robust_fit_scale", "robust_fit_scale_shift", "umeyama_sim3"]


def _paired(x, y, weights=None):
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    dims = check_shape("x", x, "N")
    check_shape("y", y, "N", dims)
    ok = np.isfinite(x) & np.isfinite(y)
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        check_shape("weights", w, "N", dims)
        ok &= np.isfinite(w) & (w > 0)
    return x, y, w, ok


def _lstsq_line(x: np.ndarray, y: np.ndarray, w: np.ndarray | None) -> tuple[float, float]:
    if w is None:
        w = np.ones_like(x)
    ws = w.sum()
    mx = (w * x).sum() / ws
    my = (w * y).sum() / ws
    var = (w * (x - mx) ** 2).sum()
    if not var > 1e-300:
        raise InputError(
            "scale/shift fit: x is constant over the points; need at least 2 distinct values"
        )
    scale = (w * (x - mx) * (y - my)).sum() / var
    return float(scale), float(my - scale * mx)


def fit_scale_shift(
    x: np.ndarray, y: np.ndarray, weights: np.ndarray | None = None
) -> tuple[float, float]:
    """Weighted least squares ``y ~ scale * x + shift``.

    Pairs with a non-finite value (or a weight <= 0) are ignored.

    Args:
        x: (P,) float.
        y: (P,) float.
        weights: (P,) float or None.
    Returns:
        (scale, shift) floats.
    Raises:
        InputError: fewer than 2 usable points, or x constant.
    """
    x, y, w, ok = _paired(x, y, weights)
    if ok.sum() < 2:
        raise InputError(f"scale/shift fit: need at least 2 finite points, got {int(ok.sum())}")
    return _lstsq_line(x[ok], y[ok], None if w is None else w[ok])


def _weighted_median(values: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """Median along the last axis; with (P,) ``weights`` the weighted median."""
    if weights is None:
        return np.median(values, axis=-1)
    order = np.argsort(values, axis=-1)
    cumulative = np.cumsum(weights[order], axis=-1)
    half = 0.5 * cumulative[..., -1:]
    k = np.minimum((cumulative < half).sum(axis=-1), values.shape[-1] - 1)
    return np.take_along_axis(values, np.take_along_axis(order, k[..., None], -1), -1)[..., 0]


def _weighted_lstsq_scale(x: np.ndarray, y: np.ndarray, w: np.ndarray | None) -> float:
    w = np.ones_like(x) if w is None else w
    denom = float((w * x * x).sum())
    if not denom > 1e-300:
        raise InputError("scale fit: x is 0 at every point; need a point with x != 0")
    return float((w * x * y).sum() / denom)


def _inlier_threshold(signed: np.ndarray, w: np.ndarray | None, span: float) -> float:
    """3 x 1.4826 x the (weighted) MAD of the residuals: 3 sigma for Gaussian noise."""
    centre = _weighted_median(signed, w)
    mad = float(_weighted_median(np.abs(signed - centre), w))
    return max(3.0 * 1.4826 * mad, 1e-9 * span)


def _weighted_rmse(r: np.ndarray, w: np.ndarray | None) -> float:
    if r.size == 0:
        return float("nan")
    if w is None:
        return float(np.sqrt(np.mean(r**2)))
    return float(np.sqrt((w * r**2).sum() / w.sum()))


#: Points a candidate line is scored on (least median of squares). The median of
#: 1,000 residuals ranks candidates as well as that of more, and scoring dominates
#: the fit: a view with 4,000 sparse points took 17.6 ms with 4,000, 6 ms with 1,000
#: (a COLMAP view often sees thousands of points; the fit runs for every view), and
#: a pass's scale over 50,000 points took 284 ms with all of them, 13.5 ms with 1,000.
_SCORE_POINTS = 1000


def _score_subset(rng, xs, ys, ws):
    """The points candidates are scored on: all, or :data:`_SCORE_POINTS` drawn at
    random. The result is refit by least squares on the inliers among all the
    points, so the subset only ranks candidates."""
    n = len(xs)
    if n <= _SCORE_POINTS:
        return xs, ys, ws
    idx = rng.choice(n, size=_SCORE_POINTS, replace=False)
    return xs[idx], ys[idx], None if ws is None else ws[idx]


#: Candidates scored at once: one (block, P) residual matrix at a time.
_BLOCK = 64


def _least_median(
    residuals: Callable[[slice], np.ndarray], n: int, weights: np.ndarray | None
) -> int | None:
    """The first of ``n`` candidates with the least (weighted) median residual, or None.

    ``residuals(block)`` gives the (B, P) absolute residuals of the candidates
    in ``block``. A candidate whose median is below the best so far has at
    least half its points (half the weight) below it, so after the first
    block only such rows are ranked: the same candidate as ranking every
    row, and the medians, which cost most of a fit, of a few rows per block.
    NaN medians rank last.
    """
    best, best_score = None, np.inf
    # sums of positive weights in another order differ by rounding only
    half = 0.0 if weights is None else 0.5 * float(weights.sum()) * (1.0 - 1e-9)
    for start in range(0, n, _BLOCK):
        r = residuals(slice(start, min(start + _BLOCK, n)))
        rows = np.arange(start, start + len(r))
        if best is not None:
            below = r < best_score
            keep = (
                below.sum(axis=1) >= (r.shape[1] + 1) // 2
                if weights is None
                else below @ weights >= half
            )
            if not keep.any():
                continue
            r, rows = r[keep], rows[keep]
        scores = _weighted_median(r, weights)
        scores = np.where(np.isnan(scores), np.inf, scores)
        k = int(np.argmin(scores))
        if scores[k] < best_score:
            best, best_score = int(rows[k]), float(scores[k])
    return best


def robust_fit_scale_shift(
    x: np.ndarray,
    y: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    threshold: float | None = None,
    iterations: int = 200,
    seed: int = 0,
) -> tuple[float, float, float, np.ndarray]:
    """Outlier-robust ``y ~ scale * x + shift``.

    Candidate lines through random pairs (a fixed seed, so the result is
    deterministic) are scored by the median absolute residual (least median of
    squares, which tolerates up to half outliers); with a ``threshold`` they
    are scored by inlier count instead. Without a threshold, the inlier
    threshold is 3 x 1.4826 x MAD of the best candidate's residuals. The result
    is the least-squares line over the inliers, refined twice. With
    ``weights`` the pairs are drawn in proportion to them, and the medians and
    least squares are weighted (points of weight <= 0 are left out).

    Args:
        x: (P,) float.
        y: (P,) float.
        weights: (P,) float >= 0 or None.
        threshold: inlier residual bound in units of y, or None.
        iterations: random pairs tried.
        seed: seed of the pair sampler.
    Returns:
        (scale, shift, (weighted) rmse over inliers, inliers (P,) bool).
    Raises:
        InputError: fewer than 2 finite points, or x constant.
    """
    x, y, w, ok = _paired(x, y, weights)
    n_ok = int(ok.sum())
    if n_ok < 2:
        raise InputError(f"scale/shift fit: need at least 2 finite points, got {n_ok}")
    idx = np.flatnonzero(ok)
    xs, ys = x[idx], y[idx]
    ws = None if w is None else w[idx]
    rng = np.random.default_rng(seed)
    sx, sy, sw = _score_subset(rng, xs, ys, ws)
    best, best_score = None, np.inf
    p = None if ws is None else ws / ws.sum()
    size = (max(int(iterations), 1), 2)
    pairs = rng.integers(0, n_ok, size=size) if p is None else rng.choice(n_ok, size=size, p=p)
    dx = xs[pairs[:, 1]] - xs[pairs[:, 0]]
    usable = (pairs[:, 0] != pairs[:, 1]) & (dx != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        slopes = (ys[pairs[:, 1]] - ys[pairs[:, 0]]) / dx
        shifts = ys[pairs[:, 0]] - slopes * xs[pairs[:, 0]]
    slopes, shifts = slopes[usable], shifts[usable]
    if threshold is None:
        k = _least_median(
            lambda b: np.abs(sy - (slopes[b, None] * sx + shifts[b, None])), len(slopes), sw
        )
        if k is not None:
            best = (float(slopes[k]), float(shifts[k]))
    else:
        # Candidates are scored in blocks: one (block, P) residual matrix at a time.
        for start in range(0, len(slopes), _BLOCK):
            sl = slice(start, start + _BLOCK)
            r = np.abs(sy[None, :] - (slopes[sl, None] * sx[None, :] + shifts[sl, None]))
            inside = r <= threshold
            count = inside.sum(axis=1) if sw is None else (inside * sw).sum(axis=1)
            scores = -count.astype(np.float64) + r.mean(axis=1) * 1e-12
            k = int(np.argmin(scores))
            if scores[k] < best_score:
                best, best_score = (float(slopes[sl][k]), float(shifts[sl][k])), float(scores[k])
    if best is None:
        best = _lstsq_line(xs, ys, ws)
    s, t = best
    y_span = float(np.ptp(ys)) or 1.0
    for _ in range(3):
        signed = ys - (s * xs + t)
        thr = _inlier_threshold(signed, ws, y_span) if threshold is None else float(threshold)
        inl = np.abs(signed) <= thr
        if inl.sum() < 2 or np.ptp(xs[inl]) == 0:
            break
        s, t = _lstsq_line(xs[inl], ys[inl], None if ws is None else ws[inl])
    r = ys - (s * xs + t)
    inl = np.abs(r) <= thr
    inliers = np.zeros(x.shape[0], dtype=bool)
    inliers[idx[inl]] = True
    rmse = _weighted_rmse(r[inl], None if ws is None else ws[inl])
    return float(s), float(t), rmse, inliers


def robust_fit_scale(
    x: np.ndarray,
    y: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    iterations: int = 200,
    seed: int = 0,
) -> tuple[float, float, np.ndarray]:
    """Outlier-robust ``y ~ scale * x`` (a scale, no shift).

    The candidates are the ratios ``y / x`` of random points (drawn in
    proportion to ``weights``), scored by the (weighted) median absolute
    residual; the result is the (weighted) least-squares scale over the
    inliers (3 x 1.4826 x MAD), refined twice.

    Args:
        x: (P,) float.
        y: (P,) float.
        weights: (P,) float >= 0 or None.
        iterations: candidate points tried.
        seed: seed of the sampler.
    Returns:
        (scale, (weighted) rmse over inliers, inliers (P,) bool).
    Raises:
        InputError: no finite point with x != 0.
    """
    x, y, w, ok = _paired(x, y, weights)
    ok &= x != 0
    n_ok = int(ok.sum())
    if n_ok < 1:
        raise InputError("scale fit: need at least 1 finite point with x != 0, got 0")
    idx = np.flatnonzero(ok)
    xs, ys = x[idx], y[idx]
    ws = None if w is None else w[idx]
    rng = np.random.default_rng(seed)
    p = None if ws is None else ws / ws.sum()
    picks = rng.choice(n_ok, size=min(max(int(iterations), 1), n_ok), replace=False, p=p)
    candidates = ys[picks] / xs[picks]
    sx, sy, sw = _score_subset(rng, xs, ys, ws)
    k = _least_median(lambda b: np.abs(sy - candidates[b, None] * sx), len(candidates), sw)
    s = float(candidates[0 if k is None else k])
    y_span = float(np.ptp(ys)) or 1.0
    for _ in range(3):
        signed = ys - s * xs
        thr = _inlier_threshold(signed, ws, y_span)
        inl = np.abs(signed) <= thr
        if not inl.any():
            break
        s = _weighted_lstsq_scale(xs[inl], ys[inl], None if ws is None else ws[inl])
    r = ys - s * xs
    inl = np.abs(r) <= thr
    inliers = np.zeros(x.shape[0], dtype=bool)
    inliers[idx[inl]] = True
    return s, _weighted_rmse(r[inl], None if ws is None else ws[inl]), inliers


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ scale * R @ src + t`` (Umeyama 1991).

    Args:
        src: (P, 3) float points, P >= 3, not collinear.
        dst: (P, 3) float corresponding points.
    Returns:
        scale: float > 0; R: (3, 3) float64 rotation (det +1); t: (3,) float64.
    Raises:
        InputError: fewer than 3 points, non-finite values, or collinear/coincident points.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    dims = check_shape("src", src, "N 3")
    check_shape("dst", dst, "N 3", dims)
    n = src.shape[0]
    if n < 3:
        raise InputError(f"Sim(3) fit: need at least 3 corresponding points, got {n}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise InputError("Sim(3) fit: points contain NaN or inf; drop them before fitting")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    sc, dc = src - mu_s, dst - mu_d
    var_s = float((sc**2).sum() / n)
    cov = dc.T @ sc / n
    U, D, Vt = np.linalg.svd(cov)
    sv_src = np.linalg.svd(sc, compute_uv=False)
    if var_s <= 0 or sv_src[1] <= 1e-9 * sv_src[0] or D[1] <= 1e-12 * max(D[0], 1e-300):
        raise InputError(
            "Sim(3) fit: the points are collinear or coincident; need 3 or more points spanning a "
            "plane"
        )
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_d - scale * R @ mu_s
    return scale, R, t
