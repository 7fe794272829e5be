"""The geometric regularisation of ``priorbake.train`` in torch: differentiable, any device.

Same functions, arguments and formulas as the numpy versions (see
``priorbake.train.losses`` and ``priorbake.train.weights``), batched over
any leading axes, usually views V: normals (..., H, W, 3), depth and
confidence (..., H, W). NaN in the priors drops out without NaN gradients.
Needs the ``torch`` extra (``pip install priorbake[torch]``).
"""

from __future__ import annotations

import torch

from priorbake.checks import check_arrays, check_shape, expected
from priorbake.train.losses import LOSS_MAPS
from priorbake.train.weights import confidence_exponent

__all__ = [
    "align_depth",
    "confidence_weight",
    "geometric_loss",
    "image_edge_weight",
    "normals_from_depth",
]


def _require_tensors(arrays: dict) -> None:
    for name, a in arrays.items():
        if a is not None and not isinstance(a, torch.Tensor):
            raise expected(name, "a torch.Tensor", type(a).__name__)


def _weight(conf: torch.Tensor, exponent: float) -> tuple[torch.Tensor, torch.Tensor]:
    finite = torch.isfinite(conf)
    c = torch.where(finite, conf, torch.zeros((), dtype=conf.dtype, device=conf.device))
    return c.clamp(0.0, 1.0).pow(exponent), finite


def confidence_weight(
    conf: torch.Tensor,
    iteration: int,
    start: int = 3000,
    period: int = 3000,
    end: int | None = None,
) -> torch.Tensor:
    """Per-pixel weight ``C ** ((k - start) / period)``; zero before ``start`` (and after ``end``).

    Args:
        conf: (..., H, W) float normalised confidence; non-finite weighs 0.
        iteration, start, period, end: as in ``priorbake.train.confidence_weight``.
    Returns:
        (..., H, W) tensor, dtype and device of ``conf``.
    """
    _require_tensors({"conf": conf})
    check_arrays({"conf": (conf, "... H W", "floating")})
    exponent = confidence_exponent(iteration, start, period, end)
    if exponent is None:
        return torch.zeros_like(conf)
    weight, finite = _weight(conf, exponent)
    return torch.where(finite, weight, torch.zeros_like(weight))


def align_depth(
    prior: torch.Tensor, rendered: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closed-form fit ``scale = cov(Dp, Dgs) / var(Dp)``, ``shift = mean(Dgs) - scale mean(Dp)``.

    Fitted per view on pixels where ``mask`` holds and both depths are finite;
    fewer than 2 such pixels or a constant prior keep scale 1, shift 0.
    Gradients flow into ``rendered`` through the fit; pass
    ``rendered.detach()`` to treat the aligned prior as a fixed target.

    Args:
        prior: (..., H, W) float prior depth, NaN where invalid.
        rendered: (..., H, W) float rendered depth.
        mask: (..., H, W) bool.
    Returns:
        aligned (..., H, W), scale (...), shift (...).
    """
    arrays = {"prior": prior, "rendered": rendered, "mask": mask}
    _require_tensors(arrays)
    check_arrays(
        {
            "prior": (prior, "... H W", "floating"),
            "rendered": (rendered, "... H W", "floating"),
            "mask": (mask, "... H W", "bool"),
        }
    )
    dtype = torch.promote_types(prior.dtype, rendered.dtype)
    p = prior.to(dtype)
    r = rendered.to(dtype)
    zero = torch.zeros((), dtype=dtype, device=p.device)
    use = mask & torch.isfinite(p) & torch.isfinite(r)
    n = use.sum(dim=(-2, -1)).to(dtype)
    p0 = torch.where(use, p, zero)
    r0 = torch.where(use, r, zero)
    n1 = n.clamp_min(1.0)
    mean_p = p0.sum(dim=(-2, -1)) / n1
    mean_r = r0.sum(dim=(-2, -1)) / n1
    dp = torch.where(use, p0 - mean_p[..., None, None], zero)
    dr = torch.where(use, r0 - mean_r[..., None, None], zero)
    var = (dp * dp).sum(dim=(-2, -1))
    cov = (dp * dr).sum(dim=(-2, -1))
    ok = (n >= 2) & (var > 0)
    one = torch.ones((), dtype=dtype, device=p.device)
    scale = torch.where(ok, cov / torch.where(ok, var, one), one)
    shift = torch.where(ok, mean_r - scale * mean_p, zero)
    aligned = scale[..., None, None] * p + shift[..., None, None]
    return aligned, scale, shift


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Unit normals of depth maps, PGSR-style: cross product of central differences.

    Args:
        depth: (..., H, W) float z-depth, NaN where invalid.
        K: (3, 3) or (..., 3, 3) intrinsics (pixel centres at +0.5).
    Returns:
        (..., H, W, 3) camera-frame normals facing the camera, dtype of
        ``depth``; NaN on the border and where a neighbour is invalid.
    """
    _require_tensors({"depth": depth, "K": K})
    dims = check_arrays({"depth": (depth, "... H W", "floating")})
    check_shape("K", K, "3 3 | ... 3 3", dims)
    dtype, device = depth.dtype, depth.device
    h, w = depth.shape[-2:]
    K_inv = torch.linalg.inv(K.to(device=device, dtype=torch.float64)).to(dtype)
    u = torch.arange(w, dtype=dtype, device=device) + 0.5
    v = torch.arange(h, dtype=dtype, device=device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (H, W, 3)
    if K_inv.ndim == 2:
        rays = pix @ K_inv.T
    else:
        rays = torch.einsum("hwc,...rc->...hwr", pix, K_inv)
    rays = rays / rays[..., 2:3]
    finite = torch.isfinite(depth)
    # Zero-filled depth keeps every intermediate finite, so no NaN reaches the gradients.
    d = torch.where(finite, depth, torch.zeros((), dtype=dtype, device=device))
    points = rays * d[..., None]
    out_shape = depth.shape + (3,)
    if h < 3 or w < 3:
        return torch.full(out_shape, float("nan"), dtype=dtype, device=device)
    centre = points[..., 1:-1, 1:-1, :]
    dx = points[..., 1:-1, 2:, :] - points[..., 1:-1, :-2, :]
    dy = points[..., 2:, 1:-1, :] - points[..., :-2, 1:-1, :]
    n = torch.linalg.cross(dx, dy, dim=-1)
    length = torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    n = n / length.clamp_min(torch.finfo(dtype).tiny)
    facing = (n * centre).sum(dim=-1, keepdim=True)
    n = torch.where(facing > 0, -n, n)
    valid = (
        finite[..., 1:-1, 1:-1]
        & finite[..., 1:-1, 2:]
        & finite[..., 1:-1, :-2]
        & finite[..., 2:, 1:-1]
        & finite[..., :-2, 1:-1]
        & (length[..., 0] > 0)
    )
    n = torch.where(valid[..., None], n, torch.full((), float("nan"), dtype=dtype, device=device))
    return torch.nn.functional.pad(n, (0, 0, 1, 1, 1, 1), value=float("nan"))


def image_edge_weight(image: torch.Tensor, power: float = 4.0) -> torch.Tensor:
    """``(1 - g) ** power``, g the per-image min-max normalised colour gradient (border g = 1).

    Args:
        image: (..., H, W, 3) float RGB.
        power: exponent.
    Returns:
        (..., H, W) tensor, no gradient.
    """
    _require_tensors({"image": image})
    check_arrays({"image": (image, "... H W 3", "floating")})
    with torch.no_grad():
        gx = (image[..., 1:-1, 2:, :] - image[..., 1:-1, :-2, :]).abs().mean(dim=-1)
        gy = (image[..., :-2, 1:-1, :] - image[..., 2:, 1:-1, :]).abs().mean(dim=-1)
        g = torch.maximum(gx, gy)
        lo = g.amin(dim=(-2, -1), keepdim=True)
        hi = g.amax(dim=(-2, -1), keepdim=True)
        span = hi - lo
        g = torch.where(span > 0, (g - lo) / torch.where(span > 0, span, torch.ones_like(span)), 0)
        g = torch.nn.functional.pad(g, (1, 1, 1, 1), value=1.0)
        return (1.0 - g).clamp(0.0, 1.0).pow(power)


def geometric_loss(
    rendered_normal: torch.Tensor,
    depth_normal: torch.Tensor,
    rendered_depth: torch.Tensor,
    prior_normal: torch.Tensor,
    prior_depth: torch.Tensor,
    confidence: torch.Tensor | None,
    iteration: int,
    *,
    lambda_normal: float = 0.1,
    lambda_depth: float = 0.1,
    start: int = 3000,
    period: int = 3000,
    end: int | None = None,
    image: torch.Tensor | None = None,
    edge_power: float = 4.0,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The paper's L_geo, differentiable; see ``priorbake.train.geometric_loss``.

    Args:
        rendered_normal: (..., H, W, 3) N_gs.
        depth_normal: (..., H, W, 3) N_d (e.g. :func:`normals_from_depth` of D_gs).
        rendered_depth: (..., H, W) D_gs.
        prior_normal: (..., H, W, 3) N_p.
        prior_depth: (..., H, W) D_p, aligned.
        confidence: (..., H, W) C in [0, 1], or None (weight 1).
        iteration: training iteration k.
        lambda_normal, lambda_depth, start, period, end, image (..., H, W, 3),
        edge_power, mask (..., H, W) bool: as in the numpy version.
    Returns:
        0-d tensor; a constant 0 (no graph) before ``start``, after ``end``
        or when no pixel is valid.
    """
    maps = {
        "rendered_normal": rendered_normal,
        "depth_normal": depth_normal,
        "rendered_depth": rendered_depth,
        "prior_normal": prior_normal,
        "prior_depth": prior_depth,
        "confidence": confidence,
        "image": image,
        "mask": mask,
    }
    _require_tensors(maps)
    check_arrays({name: (maps[name], spec, dtype) for name, spec, dtype in LOSS_MAPS})
    exponent = confidence_exponent(iteration, start, period, end)
    zero = torch.zeros((), dtype=rendered_depth.dtype, device=rendered_depth.device)
    if exponent is None:
        return zero
    per_pixel = (
        lambda_normal
        * (
            (rendered_normal - prior_normal).abs().sum(dim=-1)
            + (depth_normal - prior_normal).abs().sum(dim=-1)
        )
        + lambda_depth * (rendered_depth - prior_depth).abs()
    )
    valid = torch.isfinite(per_pixel)
    if mask is not None:
        valid = valid & mask
    if confidence is not None:
        weight, finite = _weight(confidence, exponent)
        valid = valid & finite
        if image is not None:
            weight = weight * image_edge_weight(image, edge_power)
    elif image is not None:
        weight = image_edge_weight(image, edge_power)
    else:
        weight = None
    term = per_pixel if weight is None else weight * per_pixel
    n_valid = valid.sum()
    total = torch.where(valid, term, torch.zeros((), dtype=term.dtype, device=term.device)).sum()
    return torch.where(n_valid > 0, total / n_valid.clamp_min(1), zero.to(total.dtype))
