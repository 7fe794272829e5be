"""The paper's geometric regularisation in numpy: depth alignment and L_geo.

    L_geo = lambda_n (W |N_gs - N_p| + W |N_d - N_p|) + lambda_d W |D_gs - D_p|,
    W = C ** f(k),  f(k) = (k - start) / period

Shapes: ``...`` any batch axes (views), H, W image rows and columns; normals
(..., H, W, 3), depth and confidence (..., H, W). ``priorbake.train.torch_losses``
has the same functions for torch tensors; both declare their checks with
``priorbake.checks``.
"""

from __future__ import annotations

import numpy as np

from priorbake.checks import check_arrays
from priorbake.geometry.normals import normals_from_depth
from priorbake.train.weights import confidence_exponent

__all__ = [
    "LOSS_MAPS",
    "align_depth",
    "geometric_loss",
    "image_edge_weight",
    "normals_from_depth",
]

#: The maps of :func:`geometric_loss` in checking order: (argument, shape, dtype).
LOSS_MAPS = (
    ("rendered_normal", "... H W 3", "floating"),
    ("depth_normal", "... H W 3", "floating"),
    ("rendered_depth", "... H W", "floating"),
    ("prior_normal", "... H W 3", "floating"),
    ("prior_depth", "... H W", "floating"),
    ("confidence", "... H W", "floating"),
    ("image", "... H W 3", "floating"),
    ("mask", "... H W", "bool"),
)


def align_depth(
    prior: np.ndarray, rendered: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray | np.floating, np.ndarray | np.floating]:
    """Align prior depth to rendered depth with the paper's closed-form fit.

    ``scale = cov(Dp, Dgs) / var(Dp)`` and ``shift = mean(Dgs) - scale * mean(Dp)``
    over the pixels where ``mask`` holds and both depths are finite (the
    paper's mask is C > 0.5); nothing else influences the fit. A view with
    fewer than 2 such pixels or a constant prior keeps scale 1, shift 0.

    Args:
        prior: (..., H, W) float prior depth Dp, NaN where invalid.
        rendered: (..., H, W) float rendered depth Dgs.
        mask: (..., H, W) bool pixels to fit on.
    Returns:
        aligned: (..., H, W) ``scale * prior + shift``, float32 (float64 if
        either input is float64); scale, shift: (...) float64 per view
        (numpy scalars for a single (H, W) view).
    """
    prior = np.asarray(prior)
    rendered = np.asarray(rendered)
    mask = np.asarray(mask)
    check_arrays(
        {
            "prior": (prior, "... H W", "floating"),
            "rendered": (rendered, "... H W", "floating"),
            "mask": (mask, "... H W", "bool"),
        }
    )
    dtype = np.result_type(prior.dtype, rendered.dtype, np.float32)
    p = prior.astype(np.float64)
    r = rendered.astype(np.float64)
    use = mask & np.isfinite(p) & np.isfinite(r)
    n = use.sum(axis=(-2, -1))
    p0 = np.where(use, p, 0.0)
    r0 = np.where(use, r, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = p0.sum(axis=(-2, -1)) / n
        mean_r = r0.sum(axis=(-2, -1)) / n
        dp = np.where(use, p - mean_p[..., None, None], 0.0)
        dr = np.where(use, r - mean_r[..., None, None], 0.0)
        var = (dp * dp).sum(axis=(-2, -1))
        cov = (dp * dr).sum(axis=(-2, -1))
        ok = (n >= 2) & (var > 0)
        scale = np.where(ok, cov / np.where(ok, var, 1.0), 1.0)
        shift = np.where(ok, mean_r - scale * mean_p, 0.0)
    aligned = (scale[..., None, None] * p + shift[..., None, None]).astype(dtype)
    return aligned, scale[()], shift[()]


def image_edge_weight(image: np.ndarray, power: float = 4.0) -> np.ndarray:
    """``(1 - g) ** power`` with g the normalised image gradient, as PGSR weights its normal loss.

    g is the larger of the horizontal and vertical central differences, each
    averaged over the colour channels, min-max normalised per image; border
    pixels get g = 1 (weight 0).

    Args:
        image: (..., H, W, 3) float RGB.
        power: exponent of the weight.
    Returns:
        (..., H, W) float in [0, 1], same float precision as ``image`` (at least float32).
    """
    image = np.asarray(image)
    check_arrays({"image": (image, "... H W 3", "floating")})
    img = image.astype(np.result_type(image.dtype, np.float32), copy=False)
    gx = np.abs(img[..., 1:-1, 2:, :] - img[..., 1:-1, :-2, :]).mean(axis=-1)
    gy = np.abs(img[..., :-2, 1:-1, :] - img[..., 2:, 1:-1, :]).mean(axis=-1)
    g = np.maximum(gx, gy)
    lo = g.min(axis=(-2, -1), keepdims=True)
    hi = g.max(axis=(-2, -1), keepdims=True)
    span = hi - lo
    g = np.where(span > 0, (g - lo) / np.where(span > 0, span, 1), 0)
    grad = np.ones(img.shape[:-1], dtype=img.dtype)
    grad[..., 1:-1, 1:-1] = g
    return np.clip(1.0 - grad, 0.0, 1.0) ** power


def geometric_loss(
    rendered_normal: np.ndarray,
    depth_normal: np.ndarray,
    rendered_depth: np.ndarray,
    prior_normal: np.ndarray,
    prior_depth: np.ndarray,
    confidence: np.ndarray | None,
    iteration: int,
    *,
    lambda_normal: float = 0.1,
    lambda_depth: float = 0.1,
    start: int = 3000,
    period: int = 3000,
    end: int | None = None,
    image: np.ndarray | None = None,
    edge_power: float = 4.0,
    mask: np.ndarray | None = None,
) -> float:
    """The paper's L_geo for one or more views.

    ``lambda_n mean(W |N_gs - N_p| + W |N_d - N_p|) + lambda_d mean(W |D_gs - D_p|)``
    with ``W = C ** ((k - start) / period)`` and ``|.|`` the L1 norm over the
    three normal components. The means run over the valid pixels: those where
    every input is finite (and ``mask`` holds), so NaN borders and holes of the
    priors drop out of all three terms together. ``confidence=None``
    (monocular priors) weighs every pixel 1. With ``image``, W is multiplied by
    :func:`image_edge_weight`. The loss is 0 before ``start`` (and after ``end``)
    and when no pixel is valid.

    Args:
        rendered_normal: (..., H, W, 3) N_gs, the rendered normal, camera frame.
        depth_normal: (..., H, W, 3) N_d, normals of the rendered depth.
        rendered_depth: (..., H, W) D_gs.
        prior_normal: (..., H, W, 3) N_p.
        prior_depth: (..., H, W) D_p, aligned to the rendered depth (:func:`align_depth`).
        confidence: (..., H, W) normalised confidence C in [0, 1], or None.
        iteration: the training iteration k.
        lambda_normal, lambda_depth: term weights.
        start, period, end: schedule of the priors (see ``confidence_weight``).
        image: (..., H, W, 3) RGB of the view, or None.
        edge_power: exponent of the edge weight.
        mask: (..., H, W) bool pixels to use, or None.
    Returns:
        The loss as a float.
    """
    required = {
        "rendered_normal": np.asarray(rendered_normal),
        "depth_normal": np.asarray(depth_normal),
        "rendered_depth": np.asarray(rendered_depth),
        "prior_normal": np.asarray(prior_normal),
        "prior_depth": np.asarray(prior_depth),
    }
    optional = {
        "confidence": None if confidence is None else np.asarray(confidence),
        "image": None if image is None else np.asarray(image),
        "mask": None if mask is None else np.asarray(mask),
    }
    maps = {**required, **optional}
    check_arrays({name: (maps[name], spec, dtype) for name, spec, dtype in LOSS_MAPS})
    exponent = confidence_exponent(iteration, start, period, end)
    if exponent is None:
        return 0.0
    dtype = np.result_type(
        *(a.dtype for k, a in maps.items() if a is not None and k != "mask"), np.float32
    )
    n_gs, n_d, n_p, d_gs, d_p = (
        required[k].astype(dtype, copy=False)
        for k in (
            "rendered_normal",
            "depth_normal",
            "prior_normal",
            "rendered_depth",
            "prior_depth",
        )
    )
    with np.errstate(invalid="ignore"):
        per_pixel = lambda_normal * (
            np.abs(n_gs - n_p).sum(axis=-1) + np.abs(n_d - n_p).sum(axis=-1)
        ) + lambda_depth * np.abs(d_gs - d_p)
    valid = np.isfinite(per_pixel)
    if (mask_map := optional["mask"]) is not None:
        valid &= mask_map
    weight = np.ones(per_pixel.shape, dtype=dtype)
    if (conf_map := optional["confidence"]) is not None:
        conf = conf_map.astype(dtype, copy=False)
        finite = np.isfinite(conf)
        valid &= finite
        weight = np.clip(np.where(finite, conf, 0), 0, 1) ** dtype.type(exponent)
    if (image_map := optional["image"]) is not None:
        weight = weight * image_edge_weight(image_map.astype(dtype, copy=False), edge_power)
    n_valid = int(valid.sum())
    if n_valid == 0:
        return 0.0
    return float(np.where(valid, weight * per_pixel, 0).sum() / n_valid)
