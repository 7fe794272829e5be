"""Model post-processing: bring a prediction to scene units, normals and confidence.

Pure functions over one view (or one forward pass): the bake loop calls them
for every model, so that alignment, normals and confidence are computed the
same way whatever produced the maps.

A fit is kept only when it is believable (:func:`accept_fit`): a positive
scale, most of the points inliers, and an inlier RMSE well below the spread
of the targets, i.e. the model explains the sparse depths clearly better
than a constant would. Otherwise the view is written unaligned (depth NaN,
the model's map kept in ``depth_model``) with a reason that gives the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from priorbake.cache.layout import ARRAY_DTYPES
from priorbake.errors import InputError
from priorbake.geometry.affine_depth import apply_scale_shift, fitted_depth, positive_depth
from priorbake.geometry.cameras import camera_centers
from priorbake.geometry.confidence import normalize_confidence
from priorbake.geometry.fitting import robust_fit_scale, robust_fit_scale_shift, umeyama_sim3
from priorbake.geometry.normals import normals_from_depth, orient_normals
from priorbake.geometry.resample import sample_bilinear
from priorbake.models.base import Batch, BatchResult, ViewPrediction
from priorbake.scene.types import View

__all__ = [
    "ALIGNMENT_MODES",
    "CONFIDENT",
    "MAX_RMSE_TO_SPREAD",
    "METHOD_CODES",
    "MIN_INLIER_FRACTION",
    "MIN_SPARSE_POINTS",
    "Alignment",
    "AlignedView",
    "FitRejected",
    "PassAlignment",
    "Similarity",
    "ViewFailed",
    "accept_fit",
    "acceptance_attrs",
    "align_pass",
    "align_to_sparse",
    "align_view",
    "apply_scale_shift",
    "check_prediction",
    "finish_view",
    "pass_similarity",
]

# Normals made from depth come out in the dtype the cache stores: the kernel
# rounds as it writes, instead of a cast of a float32 map by the store.
_NORMAL_DTYPE = np.dtype(ARRAY_DTYPES["normal"])

#: Sparse points a fit needs (after the confidence restriction).
MIN_SPARSE_POINTS = 8
#: The paper's confident-pixel threshold on normalised confidence.
CONFIDENT = 0.5
#: Share of the fitted points that must be inliers of the robust fit.
MIN_INLIER_FRACTION = 0.5
#: Largest inlier RMSE of a fit, as a multiple of the spread (standard deviation)
#: of its targets over the inliers: 0.5 means the fit explains at least 75 % of
#: the variance (R^2 >= 0.75) a constant leaves.
MAX_RMSE_TO_SPREAD = 0.5

#: ``alignment_method`` codes (uint8, one per view).
METHOD_CODES = {
    "none": 0,
    "sparse": 1,
    "sparse_weighted": 2,
    "pass": 3,
    "pass_weighted": 4,
    "sim3": 5,
    "native": 6,
}
#: How multi-view models with ``relative`` depth are aligned: one scale per
#: forward pass (``pass``, keeps the pass's views consistent with each other)
#: or an affine fit per view (``view``).
ALIGNMENT_MODES = ("pass", "view")


class ViewFailed(Exception):
    """A view's prediction cannot be used; the reason is the message."""


class FitRejected(Exception):
    """No believable fit exists; the message says why, with the numbers."""


@dataclass(frozen=True)
class Alignment:
    """How one view's depth was brought to scene units.

    ``method`` is a :data:`METHOD_CODES` key; ``reason`` says why a view is
    not aligned (``method == "none"``), else None.
    """

    method: str
    scale: float = float("nan")
    shift: float = float("nan")
    rmse: float = float("nan")
    points: int = 0
    inliers: int = 0
    reason: str | None = None

    @property
    def aligned(self) -> bool:
        return self.method != "none"

    @property
    def code(self) -> int:
        return METHOD_CODES[self.method]

    def as_array(self) -> np.ndarray:
        """(3,) float64 scale, shift, rmse (NaN where not aligned)."""
        if not self.aligned:
            return np.full(3, np.nan)
        return np.array([self.scale, self.shift, self.rmse], dtype=np.float64)


@dataclass(frozen=True)
class Similarity:
    """The scale of a pass's predicted cameras to the scene's, and the residual
    of the camera centres (scene units)."""

    scale: float
    rmse: float


@dataclass
class AlignedView:
    """What the cache stores for one view: maps (H, W) float32, normal (H, W, 3) float32
    or, made from depth, float16 (the dtype it is stored in)."""

    depth: np.ndarray | None
    depth_model: np.ndarray | None
    confidence: np.ndarray | None
    confidence_raw: np.ndarray | None
    normal: np.ndarray
    alignment: Alignment

    @property
    def method(self) -> str:
        return self.alignment.method


@dataclass
class PassAlignment:
    """What one forward pass offers its views: a shared scale and/or a similarity.

    ``scale`` is the pass's :class:`Alignment` from its sparse points (None when
    not attempted); ``similarity`` the predicted cameras' :class:`Similarity`;
    ``reasons`` why either is missing.
    """

    mode: str = "view"
    scale: Alignment | None = None
    similarity: Similarity | None = None
    reasons: list[str] = field(default_factory=list)


def acceptance_attrs() -> dict:
    """The acceptance thresholds, as recorded in the prior's attributes."""
    return {
        "min_points": MIN_SPARSE_POINTS,
        "confident": CONFIDENT,
        "min_inlier_fraction": MIN_INLIER_FRACTION,
        "max_rmse_to_spread": MAX_RMSE_TO_SPREAD,
        "spread": "standard deviation of the fitted targets over the inliers",
        "codes": {str(code): name for name, code in METHOD_CODES.items()},
    }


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
        if finite.all():  # the common case: one pass over the map
            continue
        if np.isinf(data).any():
            raise ViewFailed(f"model output {key} has Inf at {int(np.isinf(data).sum())} pixels")
        if not finite.all() and (not allows_nan or not finite.any()):
            bad = 100.0 * (1.0 - finite.mean())
            raise ViewFailed(f"model output {key} has NaN at {bad:.1f}% of pixels")


def accept_fit(
    scale: float,
    rmse: float,
    target: np.ndarray,
    inliers: np.ndarray,
    weights: np.ndarray | None = None,
    space: str = "depth",
) -> None:
    """Raise :class:`FitRejected` unless a fit is believable.

    Args:
        scale: the fitted scale (must be > 0).
        rmse: inlier RMSE of the fit, in the targets' units.
        target: (P,) the fitted targets.
        inliers: (P,) bool.
        weights: (P,) the fit's weights or None.
        space: the targets' space, for the message (``depth``, ``inverse depth``).
    """
    n, n_in = int(target.size), int(inliers.sum())
    spread = float("nan")
    if n_in >= 2:
        t = target[inliers]
        w = None if weights is None else weights[inliers]
        spread = float(np.sqrt(np.cov(t, aweights=w, bias=True)))
    ratio = rmse / spread if spread > 0 else float("inf")
    checks = [
        (np.isfinite(scale) and scale > 0, f"scale {scale:.4g}", "must be > 0"),
        (
            n_in >= max(MIN_INLIER_FRACTION * n, 2),
            f"{n_in}/{n} inliers",
            f"needs {MIN_INLIER_FRACTION:.0%}",
        ),
        (
            bool(np.isfinite(rmse) and ratio < MAX_RMSE_TO_SPREAD),
            f"inlier rmse {rmse:.3g} = {ratio:.2f} x the spread {spread:.3g} of the {space} targets",
            f"needs < {MAX_RMSE_TO_SPREAD}",
        ),
    ]
    if not all(ok for ok, _, _ in checks):
        parts = [text if ok else f"{text} ({need})" for ok, text, need in checks]
        raise FitRejected("fit rejected: " + ", ".join(parts))


def _points_in_view(view: View, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The view's sparse pixels (P, 2) and depths (P,) inside the image with z > 0.

    Raises :class:`FitRejected` with an exact reason when there are none.
    """
    if not view.has_sparse or view.points_depth is None or len(view.points_depth) == 0:
        raise FitRejected("no sparse points")
    xy = np.asarray(view.points2d, dtype=np.float64)
    z = np.asarray(view.points_depth, dtype=np.float64)
    height, width = shape
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height) & (z > 0)
    if not inside.any():
        raise FitRejected(
            f"none of the view's {len(z)} sparse points lies inside the image with positive depth"
        )
    return xy[inside], z[inside]


def _select(
    xy: np.ndarray, z: np.ndarray, confidence: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool]:
    """The paper's mask, with a fallback: points with normalised confidence
    above :data:`CONFIDENT`; when fewer than :data:`MIN_SPARSE_POINTS`, all the
    points weighted by their confidence. Returns (xy, z, weights or None, weighted)."""
    if confidence is None:
        return xy, z, None, False
    height, width = confidence.shape
    cols = np.clip(xy[:, 0].astype(int), 0, width - 1)
    rows = np.clip(xy[:, 1].astype(int), 0, height - 1)
    c = np.nan_to_num(confidence[rows, cols].astype(np.float64), nan=0.0)
    keep = c > CONFIDENT
    if keep.sum() >= MIN_SPARSE_POINTS:
        return xy[keep], z[keep], None, False
    some = c > 0
    return xy[some], z[some], c[some], True


def align_to_sparse(
    depth_model: np.ndarray, depth_kind: str, view: View, confidence: np.ndarray | None
) -> tuple[np.ndarray, Alignment]:
    """Robust per-view fit of the model's depth (or disparity) to the sparse depths.

    Disparity is fitted as ``1/z ~ scale * d + shift``; depth as ``z ~ scale * d + shift``.
    With a confidence, the points are chosen by :func:`_select` (confident
    first, else all weighted by confidence: method ``sparse_weighted``).

    Args:
        depth_model: (H, W) float32.
        depth_kind: ``disparity``, ``relative`` or ``metric``.
        view: the view, with ``points2d`` (P, 2) and ``points_depth`` (P,).
        confidence: (H, W) normalised confidence or None.
    Returns:
        (depth (H, W) float32 in scene units, NaN where the fit is not
        positive; the :class:`Alignment`, rmse in scene depth units over inliers).
    Raises:
        FitRejected: too few points, or the fit is not believable (the message
            gives the numbers).
    """
    xy, z = _points_in_view(view, depth_model.shape)
    xy, z, weights, weighted = _select(xy, z, confidence)
    if len(z) < MIN_SPARSE_POINTS:
        what = "with confidence > 0" if weighted else "usable"
        raise FitRejected(f"{len(z)} sparse points {what} (needs {MIN_SPARSE_POINTS})")
    sampled = sample_bilinear(depth_model, xy)
    space = "inverse depth" if depth_kind == "disparity" else "depth"
    target = 1.0 / z if depth_kind == "disparity" else z
    if np.ptp(sampled[np.isfinite(sampled)]) <= 1e-6 * max(np.abs(sampled).max(), 1e-30):
        raise FitRejected(
            f"the model's output is constant ({float(np.nanmedian(sampled)):.4g}) "
            f"at the {len(z)} sparse points"
        )
    try:
        scale, shift, rmse_fit, inliers = robust_fit_scale_shift(sampled, target, weights=weights)
    except InputError as exc:
        raise FitRejected(str(exc)) from None
    accept_fit(scale, rmse_fit, target, inliers, weights, space)
    depth = fitted_depth(depth_model, scale, shift, depth_kind)
    at_points = sample_bilinear(depth, xy[inliers])
    ok = np.isfinite(at_points)
    rmse = (
        float(np.sqrt(np.mean((at_points[ok] - z[inliers][ok]) ** 2))) if ok.any() else float("nan")
    )
    method = "sparse_weighted" if weighted else "sparse"
    return depth, Alignment(method, scale, shift, rmse, len(z), int(inliers.sum()))


def pass_similarity(
    predicted_cam_from_world: dict[int, np.ndarray], scene_views: list[View]
) -> Similarity:
    """Scale of the similarity from a pass's predicted cameras to the scene's.

    Kept only when the camera centres' residual is well below their spread
    (:data:`MAX_RMSE_TO_SPREAD`), i.e. the predicted cameras do match the scene's.

    Returns:
        :class:`Similarity` (scale, rmse of the camera centres in scene units).
    Raises:
        FitRejected: fewer than three cameras, collinear, or a poor match.
    """
    indices = sorted(predicted_cam_from_world)
    if len(indices) < 3:
        raise FitRejected(
            f"{len(indices)} cameras in the pass (a similarity needs 3 that are not collinear)"
        )
    src = camera_centers(np.stack([predicted_cam_from_world[i] for i in indices]))
    dst = np.stack([scene_views[i].camera_center for i in indices])
    try:
        scale, R, t = umeyama_sim3(src, dst)
    except InputError as exc:
        raise FitRejected(str(exc)) from None
    residual = dst - (scale * (R @ src.T).T + t)
    rmse = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    spread = float(np.sqrt(np.mean(np.sum((dst - dst.mean(axis=0)) ** 2, axis=1))))
    if not rmse < MAX_RMSE_TO_SPREAD * spread:
        raise FitRejected(
            f"similarity rejected: camera-centre rmse {rmse:.3g} = {rmse / spread:.2f} x their "
            f"spread {spread:.3g} (needs < {MAX_RMSE_TO_SPREAD})"
        )
    return Similarity(float(scale), rmse)


def _pass_scale(
    views: list[View],
    depth_models: dict[int, np.ndarray],
    confidences: dict[int, np.ndarray | None],
) -> Alignment:
    """One robust scale ``z ~ s * d`` over every sparse point of a pass's views.

    Points are chosen as for a view (:func:`_select`), over the pass pooled.
    """
    xs, zs, cs = [], [], []
    for i, d in depth_models.items():
        try:
            xy, z = _points_in_view(views[i], d.shape)
        except FitRejected:
            continue
        xs.append(sample_bilinear(d, xy))
        zs.append(z)
        conf = confidences.get(i)
        if conf is None:
            cs.append(np.ones_like(z))
            continue
        height, width = conf.shape
        cols = np.clip(xy[:, 0].astype(int), 0, width - 1)
        rows = np.clip(xy[:, 1].astype(int), 0, height - 1)
        cs.append(np.nan_to_num(conf[rows, cols].astype(np.float64), nan=0.0))
    if not zs:
        raise FitRejected("no sparse points in the pass")
    x, z, c = np.concatenate(xs), np.concatenate(zs), np.concatenate(cs)
    has_confidence = any(confidences.get(i) is not None for i in depth_models)
    weights, weighted = None, False
    if has_confidence and (c > CONFIDENT).sum() >= MIN_SPARSE_POINTS:
        keep = c > CONFIDENT
        x, z = x[keep], z[keep]
    elif has_confidence:
        keep = c > 0
        x, z, weights, weighted = x[keep], z[keep], c[keep], True
    if len(z) < MIN_SPARSE_POINTS:
        raise FitRejected(f"{len(z)} usable sparse points in the pass (needs {MIN_SPARSE_POINTS})")
    try:
        scale, rmse, inliers = robust_fit_scale(x, z, weights=weights)
    except InputError as exc:
        raise FitRejected(str(exc)) from None
    try:
        accept_fit(scale, rmse, z, inliers, weights, "depth")
    except FitRejected as exc:
        raise FitRejected(f"per-pass scale {exc}") from None
    method = "pass_weighted" if weighted else "pass"
    return Alignment(method, scale, 0.0, rmse, len(z), int(inliers.sum()))


def align_pass(
    views: list[View],
    batch: Batch,
    result: BatchResult,
    depth_kind: str,
    masks: dict[int, np.ndarray | None],
    mode: str = "view",
) -> PassAlignment:
    """What a forward pass offers its views before each is aligned.

    For ``relative`` depth in ``pass`` mode, one robust scale over the sparse
    points of every view the pass ran (confident points first, else all
    weighted by confidence); for models that predict cameras, the similarity
    of the predicted cameras to the scene's.

    Args:
        views: the scene's views.
        batch: the pass.
        result: its (finished) result.
        depth_kind: the model's depth kind.
        masks: (H, W) bool object masks per view, or None.
        mode: one of :data:`ALIGNMENT_MODES`.
    """
    if mode not in ALIGNMENT_MODES:
        raise InputError(f"alignment: expected one of {', '.join(ALIGNMENT_MODES)}, got {mode!r}")
    out = PassAlignment(mode=mode)
    if depth_kind == "relative" and mode == "pass":
        depths: dict[int, np.ndarray] = {}
        confs: dict[int, np.ndarray | None] = {}
        for i in batch.run:
            pred = result.predictions.get(i)
            if pred is None or pred.depth_model is None:
                continue
            depths[i] = pred.depth_model.astype(np.float32)
            confs[i] = None
            if pred.confidence_raw is not None:
                confs[i] = normalize_confidence(
                    pred.confidence_raw.astype(np.float32), masks.get(i)
                )
        try:
            out.scale = _pass_scale(views, depths, confs)
        except FitRejected as exc:
            out.reasons.append(str(exc))
    if result.cam_from_world:
        try:
            out.similarity = pass_similarity(result.cam_from_world, views)
        except FitRejected as exc:
            out.reasons.append(f"no similarity of the predicted cameras: {exc}")
    return out


def align_view(
    view: View,
    depth_model: np.ndarray,
    depth_kind: str,
    confidence: np.ndarray | None,
    offered: PassAlignment | None = None,
) -> tuple[np.ndarray, Alignment]:
    """The model's depth in scene units, by the first alignment that is believable.

    ``relative`` depth in ``pass`` mode: the pass's scale, else the similarity
    of the predicted cameras, else a per-view fit. Otherwise: the per-view
    fit, else (``relative``) the similarity. Scene-unit models are kept as
    they are.

    Args:
        view: the view.
        depth_model: (H, W) float32 model depth or disparity.
        depth_kind: the model's depth kind.
        confidence: (H, W) normalised confidence or None.
        offered: what the view's pass offers (:func:`align_pass`), or None.
    Returns:
        (depth (H, W) float32, NaN when not aligned; its :class:`Alignment`,
        with the reasons of every attempt when ``method == "none"``).
    """
    if depth_kind == "scene":
        return depth_model, Alignment("native", 1.0, 0.0, float("nan"))
    offered = offered or PassAlignment()
    reasons = list(offered.reasons)
    relative = depth_kind == "relative"

    def shared() -> tuple[np.ndarray, Alignment] | None:
        if not relative:
            return None
        if offered.scale is not None:
            a = offered.scale
            return positive_depth(np.float32(a.scale) * depth_model.astype(np.float32)), a
        if offered.similarity is not None:
            s = offered.similarity
            return positive_depth(np.float32(s.scale) * depth_model.astype(np.float32)), Alignment(
                "sim3", s.scale, 0.0, s.rmse
            )
        return None

    if offered.mode == "pass":
        found = shared()
        if found is not None:
            return found
    try:
        return align_to_sparse(depth_model, depth_kind, view, confidence)
    except FitRejected as exc:
        reasons.insert(0, str(exc))
    if offered.mode != "pass":
        found = shared()
        if found is not None:
            return found
    nan = np.full(depth_model.shape, np.nan, dtype=np.float32)
    return nan, Alignment("none", reason="; ".join(dict.fromkeys(reasons)))


def finish_view(
    view: View,
    pred: ViewPrediction,
    depth_kind: str,
    mask: np.ndarray | None,
    offered: PassAlignment | None,
) -> AlignedView:
    """Confidence, scene-unit depth and normals for one checked prediction.

    Alignment by :func:`align_view`. Scene-unit models (``depth_kind ==
    "scene"``) are stored as they are.

    Args:
        view: the view (size (w, h)).
        pred: its prediction at (H, W).
        depth_kind: the model's :class:`~priorbake.models.base.DepthKind`.
        mask: (H, W) bool object mask or None; outside it confidence is 0.
        offered: :func:`align_pass`'s result for the view's pass, or None.
    """
    confidence = None
    if pred.confidence_raw is not None:
        confidence = normalize_confidence(pred.confidence_raw.astype(np.float32), mask)
    # A float32 map is used as it is (a copy cost a pass over the map for every view).
    depth_model = (
        None if pred.depth_model is None else pred.depth_model.astype(np.float32, copy=False)
    )
    depth, alignment = None, Alignment("none", reason="the model predicts no depth")
    if depth_model is not None:
        depth, alignment = align_view(view, depth_model, depth_kind, confidence, offered)
    if pred.normal is not None:
        normal = orient_normals(pred.normal.astype(np.float32), view.K)
    elif alignment.aligned and depth is not None:
        normal = normals_from_depth(depth, view.K, dtype=_NORMAL_DTYPE)
    elif depth_model is not None and depth_kind in ("relative", "metric"):
        # Depth up to scale still has the right normals; disparity does not.
        normal = normals_from_depth(depth_model, view.K, dtype=_NORMAL_DTYPE)
    else:
        normal = np.full((*reversed(view.size), 3), np.nan, dtype=_NORMAL_DTYPE)
    return AlignedView(
        depth=depth,
        depth_model=depth_model,
        confidence=confidence,
        confidence_raw=None
        if pred.confidence_raw is None
        else pred.confidence_raw.astype(np.float32),
        normal=normal,
        alignment=alignment,
    )
