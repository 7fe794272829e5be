"""Model post-processing: bring a prediction to scene units, normals and confidence.

Pure functions over one view (or one forward pass): the bake loop calls them
for every model, so that alignment, normals and confidence are computed the
same way whatever produced the maps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from priorbake.errors import InputError
from priorbake.geometry.cameras import camera_centers
from priorbake.geometry.confidence import normalize_confidence
from priorbake.geometry.fitting import robust_fit_scale_shift, umeyama_sim3
from priorbake.geometry.normals import normals_from_depth, orient_normals
from priorbake.geometry.resample import sample_bilinear
from priorbake.models.base import ViewPrediction
from priorbake.scene.types import View

__all__ = [
    "MIN_SPARSE_POINTS",
    "AlignedView",
    "ViewFailed",
    "align_to_sparse",
    "apply_scale_shift",
    "check_prediction",
    "finish_view",
    "pass_similarity",
    "scene_depth",
]

#: Sparse points a per-view fit needs (after the confidence restriction).
MIN_SPARSE_POINTS = 8
#: The paper's confident-pixel threshold on normalised confidence.
CONFIDENT = 0.5


class ViewFailed(Exception):
    """A view's prediction cannot be used; the reason is the message."""


@dataclass
class AlignedView:
    """What the cache stores for one view (maps (H, W) or (H, W, 3), float32)."""

    depth: np.ndarray | None
    depth_model: np.ndarray | None
    confidence: np.ndarray | None
    confidence_raw: np.ndarray | None
    normal: np.ndarray
    alignment: np.ndarray  # (3,) scale, shift, rmse in scene units
    method: str  # sparse | sim3 | native | none


def check_prediction(pred: ViewPrediction, size: tuple[int, int], allows_nan: bool) -> None:
    """Raise :class:`ViewFailed` for maps of the wrong size or with NaN/Inf."""
    width, height = size
    for key in ("depth_model", "confidence_raw", "normal"):
        data = getattr(pred, key)
        if data is None:
            continue
        expected = (height, width, 3) if key == "normal" else (height, width)
        if data.shape != expected:
            raise ViewFailed(f"model {key} has shape {data.shape}, expected {expected}")
        finite = np.isfinite(data)
        if np.isinf(data).any():
            raise ViewFailed(f"model output {key} has Inf at {int(np.isinf(data).sum())} pixels")
        if not finite.all() and (not allows_nan or not finite.any()):
            bad = 100.0 * (1.0 - finite.mean())
            raise ViewFailed(f"model output {key} has NaN at {bad:.1f}% of pixels")


def pass_similarity(
    predicted_cam_from_world: dict[int, np.ndarray], scene_views: list[View]
) -> tuple[float, float] | str:
    """Scale of the similarity from a pass's predicted cameras to the scene's.

    Returns (scale, rmse of the camera centres in scene units), or a string
    saying why no similarity exists (fewer than three cameras, collinear).
    """
    indices = sorted(predicted_cam_from_world)
    if len(indices) < 3:
        return f"{len(indices)} cameras in the pass (a similarity needs 3 that are not collinear)"
    src = camera_centers(np.stack([predicted_cam_from_world[i] for i in indices]))
    dst = np.stack([scene_views[i].camera_center for i in indices])
    try:
        scale, R, t = umeyama_sim3(src, dst)
    except InputError as exc:
        return str(exc)
    residual = dst - (scale * (R @ src.T).T + t)
    return float(scale), float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def apply_scale_shift(
    depth_model: np.ndarray, scale: float, shift: float, depth_kind: str
) -> np.ndarray:
    """Depth from a model map and its fitted affine map.

    Disparity is fitted in inverse depth (``1/z = scale * d + shift``), so it is
    inverted, NaN where the fit is not positive; depth is ``scale * d + shift``.

    Args:
        depth_model: (H, W) float. depth_kind: ``disparity`` or a depth kind.
    Returns:
        (H, W) float64.
    """
    fitted = scale * np.asarray(depth_model, dtype=np.float64) + shift
    if depth_kind != "disparity":
        return fitted
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(fitted > 0, 1.0 / fitted, np.nan)


def align_to_sparse(
    depth_model: np.ndarray, depth_kind: str, view: View, confidence: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray] | str:
    """Robust per-view fit of the model's depth (or disparity) to the sparse depths.

    Disparity is fitted as ``1/z ~ scale * d + shift``; depth as ``z ~ scale * d + shift``.
    Points where the normalised confidence is <= 0.5 are left out.

    Args:
        depth_model: (H, W) float32.
        depth_kind: ``disparity``, ``relative`` or ``metric``.
        view: the view, with ``points2d`` (P, 2) and ``points_depth`` (P,).
        confidence: (H, W) normalised confidence or None.
    Returns:
        (depth (H, W) float32 in scene units, alignment (3,) = scale, shift, rmse
        in scene depth units over inliers), or a string saying why no fit exists.
    """
    if not view.has_sparse:
        return "no sparse points"
    xy = np.asarray(view.points2d, dtype=np.float64)
    z = np.asarray(view.points_depth, dtype=np.float64)
    height, width = depth_model.shape
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height) & (z > 0)
    xy, z = xy[inside], z[inside]
    if confidence is not None and len(z):
        cols = np.clip(xy[:, 0].astype(int), 0, width - 1)
        rows = np.clip(xy[:, 1].astype(int), 0, height - 1)
        keep = confidence[rows, cols] > CONFIDENT
        xy, z = xy[keep], z[keep]
    if len(z) < MIN_SPARSE_POINTS:
        return f"{len(z)} usable sparse points (needs {MIN_SPARSE_POINTS})"
    sampled = sample_bilinear(depth_model, xy)
    target = 1.0 / z if depth_kind == "disparity" else z
    try:
        scale, shift, _, inliers = robust_fit_scale_shift(sampled, target)
    except InputError as exc:
        return str(exc)
    depth = apply_scale_shift(depth_model, scale, shift, depth_kind)
    depth = np.where(depth > 0, depth, np.nan).astype(np.float32)
    at_points = sample_bilinear(depth, xy[inliers])
    ok = np.isfinite(at_points)
    rmse = (
        float(np.sqrt(np.mean((at_points[ok] - z[inliers][ok]) ** 2))) if ok.any() else float("nan")
    )
    return depth, np.array([scale, shift, rmse])


def scene_depth(
    view: View,
    depth_model: np.ndarray,
    depth_kind: str,
    confidence: np.ndarray | None,
    similarity: tuple[float, float] | str | None,
) -> tuple[np.ndarray, np.ndarray, str]:
    """The model's depth in scene units, by the first alignment that applies.

    Args:
        view: the view.
        depth_model: (H, W) float32 model depth or disparity.
        depth_kind: the model's depth kind.
        confidence: (H, W) normalised confidence or None.
        similarity: the pass's :func:`pass_similarity` result, or None.
    Returns:
        (depth (H, W) float32, NaN when not aligned; alignment (3,) scale,
        shift, rmse; method ``sparse``, ``sim3``, ``native`` or ``none``).
    """
    if depth_kind == "scene":
        return depth_model, np.array([1.0, 0.0, np.nan]), "native"
    fit = align_to_sparse(depth_model, depth_kind, view, confidence)
    if not isinstance(fit, str):
        return fit[0], fit[1], "sparse"
    if depth_kind == "relative" and isinstance(similarity, tuple):
        scale, rmse = similarity
        return (scale * depth_model).astype(np.float32), np.array([scale, 0.0, rmse]), "sim3"
    return np.full(depth_model.shape, np.nan, dtype=np.float32), np.full(3, np.nan), "none"


def finish_view(
    view: View,
    pred: ViewPrediction,
    depth_kind: str,
    mask: np.ndarray | None,
    similarity: tuple[float, float] | str | None,
) -> AlignedView:
    """Confidence, scene-unit depth and normals for one checked prediction.

    Alignment: the per-view sparse fit where the view has enough sparse points,
    else the pass's similarity (models that predict cameras), else none (depth
    NaN, the model's values kept in ``depth_model``). Scene-unit models
    (``depth_kind == "scene"``) are stored as they are.

    Args:
        view: the view (size (w, h)).
        pred: its prediction at (H, W).
        depth_kind: the model's :data:`~priorbake.models.base.DEPTH_KINDS` entry.
        mask: (H, W) bool object mask or None; outside it confidence is 0.
        similarity: :func:`pass_similarity`'s result for the view's pass, or None.
    """
    confidence = None
    if pred.confidence_raw is not None:
        confidence = normalize_confidence(pred.confidence_raw.astype(np.float32), mask)
    depth_model = None if pred.depth_model is None else pred.depth_model.astype(np.float32)
    depth, alignment, method = None, np.full(3, np.nan), "none"
    if depth_model is not None:
        depth, alignment, method = scene_depth(
            view, depth_model, depth_kind, confidence, similarity
        )
    if pred.normal is not None:
        normal = orient_normals(pred.normal.astype(np.float32), view.K)
    elif method != "none":
        normal = normals_from_depth(depth, view.K)
    elif depth_model is not None and depth_kind in ("relative", "metric"):
        # Depth up to scale still has the right normals; disparity does not.
        normal = normals_from_depth(depth_model, view.K)
    else:
        normal = np.full((*reversed(view.size), 3), np.nan, dtype=np.float32)
    return AlignedView(
        depth=depth,
        depth_model=depth_model,
        confidence=confidence,
        confidence_raw=None
        if pred.confidence_raw is None
        else pred.confidence_raw.astype(np.float32),
        normal=normal,
        alignment=alignment,
        method=method,
    )
