"""The plane-sweep cost machinery: normalised images, pooled NCC volumes, winners.

Pure numpy + OpenCV functions behind :class:`priorbake.models.planesweep.model.PlaneSweepModel`
(its module docstring describes the method). Shapes: H, W the working size,
D planes, N neighbours.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "band_winner",
    "coarse_size",
    "coarse_window",
    "fill_holes",
    "neighbour_groups",
    "normalised_grey",
    "peak_values",
    "smooth_inverse_depth",
    "sweep_volume",
]

# the smallest grey-level variance a window may have (std 1 % of the range), so
# that flat regions (sky, saturated areas) correlate with nothing
_VAR_FLOOR = 1e-4
# the mean square of the normalised reference below which a window has no
# texture to match (the normalised image has unit variance where textured)
_TEXTURE_FLOOR = 1e-2
# the smallest log weight the smoothing uses: exp(-60) ~ 1e-26 is as good as 0
# next to any real weight and still a normal float32
_LOG_WEIGHT_FLOOR = -60.0
# planes on either side of the winner that belong to its peak
_PEAK_HALF_WIDTH = 2


def normalised_grey(grey: np.ndarray, win: tuple[int, int]) -> np.ndarray:
    """Grey image with its windowed mean removed and windowed std divided out.

    Normalising each image once, by its own local statistics, stands in for
    the per-window statistics of the exact NCC (two box filters and the
    normalisation per plane and neighbour). Flat windows (std under 1 % of
    the range) come out near 0, so they correlate with nothing, and so does
    the 0 a warp puts outside the source image.

    Args:
        grey: (H, W) float32.
        win: window (width, height).
    Returns:
        (H, W) float32.
    """
    mean = cv2.blur(grey, win)
    sq = cv2.blur(cv2.multiply(grey, grey), win)
    var = cv2.max(cv2.subtract(sq, cv2.multiply(mean, mean)), _VAR_FLOOR)
    return cv2.divide(cv2.subtract(grey, mean), cv2.sqrt(var))


class _Warper:
    """Resamples a source image at the points of a plane, never through cv2.warpPerspective.

    A homography whose denominator changes sign over the image (the plane's
    horizon crosses the view, as it does for cameras 90 degrees apart) sends
    warpPerspective to points near infinity; some OpenCV builds crash there,
    and its incremental coordinates depend on how the rows are split between
    threads. Here every pixel's source point is computed on its own
    (numerator / denominator, elementwise), points behind the source camera
    are moved outside the image, every coordinate is clamped to a band just
    outside the image, and cv2.remap samples: bounded inputs, and the same
    bits whatever the thread count.

    Args:
        size: (w, h) of the reference (output) image.
        src_size: (w, h) of the source images.
    """

    #: smallest denominator kept: below it a point is behind (or at the horizon of) the source
    _EPS = 1e-6

    def __init__(self, size: tuple[int, int], src_size: tuple[int, int]):
        w, h = size
        self.xs = np.broadcast_to(np.arange(w, dtype=np.float32)[None, :], (h, w)).copy()
        self.ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).copy()
        self.limit = (float(src_size[0] + 1), float(src_size[1] + 1))
        self.nx, self.ny, self.nz, self.behind = (np.empty((h, w), np.float32) for _ in range(4))

    def homography(self, g: np.ndarray, H: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out[y, x] = g(H (x, y, 1))`` bilinear, 0 outside ``g`` (H maps output to source pixels)."""
        xs, ys = self.xs, self.ys
        cv2.addWeighted(xs, float(H[0, 0]), ys, float(H[0, 1]), float(H[0, 2]), dst=self.nx)
        cv2.addWeighted(xs, float(H[1, 0]), ys, float(H[1, 1]), float(H[1, 2]), dst=self.ny)
        cv2.addWeighted(xs, float(H[2, 0]), ys, float(H[2, 1]), float(H[2, 2]), dst=self.nz)
        return self.points(g, self.nx, self.ny, self.nz, out)

    def points(
        self, g: np.ndarray, nx: np.ndarray, ny: np.ndarray, nz: np.ndarray, out: np.ndarray
    ) -> np.ndarray:
        """``out = g(nx / nz, ny / nz)`` bilinear, 0 outside ``g`` or where nz <= eps.

        ``nx``, ``ny`` and ``nz`` are overwritten.
        """
        # 1e4 where the point is behind the source camera, else 0
        cv2.threshold(nz, self._EPS, 1e4, cv2.THRESH_BINARY_INV, dst=self.behind)
        cv2.max(nz, self._EPS, dst=nz)
        cv2.divide(nx, nz, dst=nx)
        cv2.divide(ny, nz, dst=ny)
        cv2.subtract(nx, self.behind, dst=nx)
        for coord, limit in ((nx, self.limit[0]), (ny, self.limit[1])):
            cv2.max(coord, -2.0, dst=coord)
            cv2.min(coord, limit, dst=coord)
        return cv2.remap(g, nx, ny, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_CONSTANT)


def neighbour_groups(
    cam_from_world_ref: np.ndarray, centres: np.ndarray, k: int
) -> list[list[int]]:
    """The neighbours on either side of the reference camera, k per side.

    Occlusion is directional: a point the reference sees is hidden, if at
    all, from the neighbours on one side of it. The neighbours are ordered
    along the main direction of their baselines in the reference image plane
    and the k first and the k last make the two groups (one group when
    k >= N); a plane's cost is the better of the two groups' pooled NCC.

    Args:
        cam_from_world_ref: (3, 4) the reference camera.
        centres: (N, 3) world positions of the neighbour cameras.
        k: neighbours per group, 1 <= k.
    Returns:
        one or two lists of k indices into ``centres``.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    n = len(centres)
    if n == 0 or k < 1:
        raise ValueError(f"neighbour groups: need N >= 1 and k >= 1, got N = {n}, k = {k}")
    if k >= n:
        return [list(range(n))]
    local = centres @ cam_from_world_ref[:, :3].T + cam_from_world_ref[:, 3]
    baselines = local[:, :2]
    # the main axis of the baselines (the ring's tangent, a track's direction)
    _, _, vt = np.linalg.svd(baselines, full_matrices=False)
    order = [int(i) for i in np.argsort(baselines @ vt[0], kind="stable")]
    return [order[:k], order[n - k :]]


class _PooledNcc:
    """Buffers and window sums for one plane's pooled NCC (see sweep_volume).

    Args:
        ref_norm: (H, W) float32 normalised reference.
        groups: lists of neighbour indices, all of one size.
        window: window side (odd).
    """

    def __init__(self, ref_norm: np.ndarray, groups: list[list[int]], window: int):
        h, w = ref_norm.shape
        self.ref_norm, self.groups = ref_norm, groups
        self._ones = np.ones(window, dtype=np.float32)
        self_sum = self._box(cv2.multiply(ref_norm, ref_norm), np.empty((h, w), np.float32))
        textured = self_sum > _TEXTURE_FLOOR * window * window
        scale = np.where(textured, 1.0 / np.sqrt(np.maximum(self_sum * len(groups[0]), 1e-12)), 0)
        self.scale = scale.astype(np.float32)
        # the smallest window energy of the warped neighbours, so that flat or
        # unseen windows get a cost near 0
        self._energy_floor = float(_VAR_FLOOR * window * window)
        self._bufs = [np.empty((h, w), dtype=np.float32) for _ in range(4)]

    def _box(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        ones = self._ones
        return cv2.sepFilter2D(x, -1, ones, ones, dst=out, borderType=cv2.BORDER_CONSTANT)

    def plane(self, canvases: list[np.ndarray], out: np.ndarray) -> None:
        """The best group's pooled NCC (divided by ``scale``) of the warped neighbours into ``out``."""
        cross, energy, cross_sum, energy_sum = self._bufs
        for gi, group in enumerate(self.groups):
            for m, s in enumerate(group):
                if m:
                    cv2.accumulateProduct(self.ref_norm, canvases[s], cross)
                    cv2.accumulateSquare(canvases[s], energy)
                else:
                    cv2.multiply(self.ref_norm, canvases[s], dst=cross)
                    cv2.multiply(canvases[s], canvases[s], dst=energy)
            target = out if gi == 0 else cross_sum
            self._box(cross, target)
            self._box(energy, energy_sum)
            cv2.max(energy_sum, self._energy_floor, dst=energy_sum)
            cv2.sqrt(energy_sum, dst=energy_sum)
            cv2.divide(target, energy_sum, dst=target)
            if gi:
                cv2.max(out, cross_sum, dst=out)


def sweep_volume(
    ref_norm: np.ndarray,
    sources: list[tuple[np.ndarray, np.ndarray]],
    groups: list[list[int]],
    window: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-plane photo-consistency, the best of the groups' pooled windowed NCC.

    For plane d and group G the cost is
    ``sum_s box(r w_s) / sqrt(|G| box(r^2) sum_s box(w_s^2))`` with r the
    normalised reference, w_s neighbour s normalised then warped by H_s[d],
    box the window sum (zero outside the image) and the sums over s in G: the
    NCC of the reference window with the group's warped windows side by
    side, in [-1, 1] by Cauchy-Schwarz and 1 only when every neighbour
    matches. Each neighbour costs one warp and two multiply-adds per plane,
    each group two window sums. The volume holds the cost times
    ``sqrt(|G| box(r^2))``, a positive factor per pixel that changes neither
    the winner nor the parabola: ``scale`` multiplies it back.

    Args:
        ref_norm: (H, W) float32 normalised reference (see normalised_grey).
        sources: per neighbour, its normalised image and (D, 3, 3) homographies.
        groups: lists of indices into ``sources``, all of one size.
        window: window side (odd).
    Returns:
        volume (D, H, W) float32, the first best plane per pixel (H, W) int32,
        and scale (H, W) float32, 0 where the reference window has no texture.
    """
    h, w = ref_norm.shape
    n_planes = sources[0][1].shape[0]
    pool = _PooledNcc(ref_norm, groups, window)
    canvases = [np.empty((h, w), dtype=np.float32) for _ in sources]
    volume = np.empty((n_planes, h, w), dtype=np.float32)
    small = n_planes <= 255
    best = np.zeros((h, w), dtype=np.uint8 if small else np.float32)
    best_value = np.full((h, w), -np.inf, dtype=np.float32)
    better = np.empty((h, w), dtype=np.uint8)
    index = None if small else np.empty((h, w), dtype=np.float32)
    warpers = [_Warper((w, h), (g.shape[1], g.shape[0])) for g, _ in sources]
    for d in range(n_planes):
        plane = volume[d]
        for (g, Hs), canvas, warper in zip(sources, canvases, warpers, strict=True):
            warper.homography(g, Hs[d], canvas)
        pool.plane(canvases, plane)
        # planes come in order, so the strictly better ones keep the first maximum
        cv2.compare(plane, best_value, cv2.CMP_GT, dst=better)
        if index is None:  # small: uint8 indices, better (0 or 255) & d is d where better
            # A scalar operand: cv2 takes it, its type stubs list arrays only.
            cv2.bitwise_and(better, d, dst=better)  # type: ignore[call-overload]
            cv2.max(best, better, dst=best)
        else:
            index.fill(d)
            cv2.copyTo(index, better, best)
        cv2.max(plane, best_value, dst=best_value)
    return volume, best.astype(np.int32), pool.scale


def _parabola_offset(c_lo: np.ndarray, c1: np.ndarray, c_hi: np.ndarray) -> np.ndarray:
    """Sub-plane offset in [-0.5, 0.5] of a parabola's vertex through three costs (0 if not a peak)."""
    curvature = c_lo - 2.0 * c1 + c_hi
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(curvature < 0, 0.5 * (c_lo - c_hi) / curvature, 0.0)
    return np.clip(np.nan_to_num(offset), -0.5, 0.5).astype(np.float32)


def _peak_confidence(
    inv: np.ndarray, c1: np.ndarray, c2: np.ndarray, plane: np.ndarray, n_planes: int
) -> tuple[np.ndarray, np.ndarray]:
    """Peak NCC ``c1`` times its margin over ``c2``; NaN / 0 where the peak is not positive or on an end plane."""
    c1_pos = np.clip(c1, 0.0, 1.0)
    c2_pos = np.clip(c2, 0.0, 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        margin = np.where(c2_pos < 1.0, (c1_pos - c2_pos) / (1.0 - c2_pos), 0.0)
    conf = c1_pos * np.clip(margin, 0.0, 1.0)
    valid = (c1 > 0) & (plane > 0) & (plane < n_planes - 1) & (inv > 0)
    return np.where(valid, inv, np.nan).astype(np.float32), np.where(valid, conf, 0).astype(
        np.float32
    )


def peak_values(
    volume: np.ndarray, best: np.ndarray, scale: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """The winner's cost and the best cost outside its peak (planes farther than _PEAK_HALF_WIDTH).

    Args:
        volume: (D, H, W) float32 as sweep_volume gives it.
        best: (H, W) integer first best plane.
        scale: (H, W) float32 factor turning the volume into NCC, or None.
    Returns:
        c1, c2 (H, W) float32 (c2 -inf where every plane is in the peak).
    """
    n_planes, h, w = volume.shape
    flat = volume.reshape(n_planes, -1)
    c1 = flat[best.reshape(-1).astype(np.intp), np.arange(h * w)].reshape(h, w)
    c2 = np.full((h, w), -np.inf, dtype=np.float32)
    candidate = np.empty((h, w), dtype=np.float32)
    outside = np.empty((h, w), dtype=np.uint8)
    distance = np.empty((h, w), dtype=np.float32)
    best_f = best.astype(np.float32)
    half = float(_PEAK_HALF_WIDTH)
    for d in range(n_planes):
        # Scalar operands: cv2 takes them, its type stubs list arrays only.
        cv2.absdiff(best_f, float(d), dst=distance)  # type: ignore[call-overload]
        cv2.compare(distance, half, cv2.CMP_GT, dst=outside)  # type: ignore[call-overload]
        cv2.max(c2, volume[d], dst=candidate)
        cv2.copyTo(candidate, outside, c2)
    if scale is not None:
        c1, c2 = c1 * scale, c2 * scale
    return c1.astype(np.float32), c2.astype(np.float32)


def _winner(
    volume: np.ndarray,
    inv_depths: np.ndarray,
    *,
    best: np.ndarray | None = None,
    scale: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Winner-take-all with parabola refinement and peak-margin confidence.

    Args:
        volume: (D, H, W) float32 aggregated NCC per plane (divided by
            ``scale`` when given).
        inv_depths: (D,) plane inverse depths, uniformly spaced.
        best: (H, W) integer index of the first maximum over planes when the
            caller tracked it already.
        scale: (H, W) float32 factor >= 0 per pixel that turns the volume
            into NCC (0: nothing matches there).
    Returns:
        inverse depth (H, W) float32 (NaN where the peak is not positive or lies
        on the first or last plane), confidence (H, W) float32 in [0, 1].
    """
    n_planes, h, w = volume.shape
    if best is None:
        best = volume.argmax(axis=0)
    flat = volume.reshape(n_planes, -1)
    pixels = np.arange(h * w)
    best_flat = best.reshape(-1).astype(np.intp)
    c_lo = flat[np.maximum(best_flat - 1, 0), pixels].reshape(h, w)
    c_hi = flat[np.minimum(best_flat + 1, n_planes - 1), pixels].reshape(h, w)
    # the best plane outside the winner's peak: how unambiguous the peak is
    c1_raw = flat[best_flat, pixels].reshape(h, w)
    c1, c2 = peak_values(volume, best, scale)
    offset = _parabola_offset(c_lo, c1_raw, c_hi)
    step = (inv_depths[-1] - inv_depths[0]) / (n_planes - 1)
    inv = (inv_depths[0] + (best.astype(np.float32) + offset) * step).astype(np.float32)
    return _peak_confidence(inv, c1, c2, best, n_planes)


def smooth_inverse_depth(
    inv: np.ndarray, weight: np.ndarray, radius: int, *, relative: float, step: int = 1
) -> np.ndarray:
    """Confidence-weighted, depth-guided smoothing of an inverse-depth map.

    Each pixel becomes the average of the inverse depths in a disc of
    ``radius`` pixels, weighted by their confidence, a spatial Gaussian
    (sigma = radius / 2) and their similarity to the pixel's own value
    (Gaussian in the relative difference, sigma = ``relative``), so depth edges
    are kept and the matching noise, which central-difference normals would
    amplify, is averaged out. The three weights multiply as one exponential of
    the sum of their logarithms (log 0 = -inf gives weight 0).

    Args:
        inv: (H, W) float32 inverse depth, NaN where invalid.
        weight: (H, W) float32 confidence >= 0.
        radius: half width of the window in pixels.
        relative: sigma of the relative inverse-depth difference.
    Returns:
        (H, W) float32, NaN where ``inv`` is NaN.
    """
    h, w = inv.shape
    valid = np.isfinite(inv)
    value = np.where(valid, inv, 0.0).astype(np.float32)
    with np.errstate(divide="ignore"):
        log_wgt = np.log(np.where(valid, weight, 0.0)).astype(np.float32)
    pad = (radius, radius, radius, radius)
    pv = cv2.copyMakeBorder(value, *pad, cv2.BORDER_CONSTANT, value=0.0)
    plw = cv2.copyMakeBorder(log_wgt, *pad, cv2.BORDER_CONSTANT, value=-np.inf)
    scale = ((-0.5 / (relative * relative)) / np.maximum(value * value, 1e-12)).astype(np.float32)
    num = np.zeros((h, w), dtype=np.float32)
    den = np.zeros((h, w), dtype=np.float32)
    e = np.empty((h, w), dtype=np.float32)
    sigma_s = radius / 2.0
    for dy in range(-radius + (radius % step), radius + 1, step):
        for dx in range(-radius + (radius % step), radius + 1, step):
            r2 = dx * dx + dy * dy
            if r2 > radius * radius:
                continue
            rows = slice(radius + dy, radius + dy + h)
            cols = slice(radius + dx, radius + dx + w)
            vv = pv[rows, cols]
            cv2.subtract(vv, value, dst=e)
            cv2.multiply(e, e, dst=e)
            cv2.multiply(e, scale, dst=e)
            cv2.addWeighted(e, 1.0, plw[rows, cols], 1.0, -r2 / (2.0 * sigma_s * sigma_s), dst=e)
            # exp of a huge or infinite negative takes OpenCV's slow path
            cv2.max(e, _LOG_WEIGHT_FLOOR, dst=e)
            cv2.exp(e, dst=e)
            cv2.accumulate(e, den)
            cv2.accumulateProduct(e, vv, num)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(valid & (den > 1e-6), num / den, np.nan)
    return out.astype(np.float32)


def fill_holes(
    inv: np.ndarray,
    conf: np.ndarray,
    *,
    radius: int,
    max_area: int,
    tolerance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fill small NaN holes from the surface around them, with a low confidence.

    A NaN pixel is filled when its hole (8-connected NaN component) has at
    most ``max_area`` pixels and does not touch the image border, and the
    valid pixels of positive confidence within ``radius`` of it (at least 3 of
    them) all agree: (max - min) / min of their inverse depths <= ``tolerance``,
    i.e. one surface, not an edge between two. The value is their
    confidence-weighted mean inverse depth; the confidence is the smaller of
    their least confidence and half the view's largest, so a fill never
    outranks its support and, after the per-view min-max normalisation (whose
    minimum is >= 0), stays at or below 0.5: outside the confident set. (The
    bake normalises inside the view's mask; where the mask leaves out the
    view's most confident pixel, the bound is 0.5 x that pixel's confidence
    over the mask's largest.) Filled pixels get no evidence of their own, so
    they are marked by this low confidence rather than counted as matched.

    Args:
        inv: (H, W) float32 inverse depth, NaN where invalid.
        conf: (H, W) float32 confidence >= 0 (0 where ``inv`` is NaN).
        radius: support window half width in pixels, >= 1.
        max_area: largest hole in pixels that is filled.
        tolerance: largest relative spread of the support's inverse depths.
    Returns:
        inv (H, W) float32, conf (H, W) float32, filled (H, W) bool.
    """
    holes = ~np.isfinite(inv)
    filled = np.zeros(inv.shape, dtype=bool)
    if not holes.any() or holes.all():
        return inv, conf, filled
    n, labels, stats, _ = cv2.connectedComponentsWithStats(holes.astype(np.uint8), connectivity=8)
    h, w = inv.shape
    x0, y0 = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    x1 = x0 + stats[:, cv2.CC_STAT_WIDTH]
    y1 = y0 + stats[:, cv2.CC_STAT_HEIGHT]
    small = (stats[:, cv2.CC_STAT_AREA] <= max_area) & (x0 > 0) & (y0 > 0) & (x1 < w) & (y1 < h)
    small[0] = False  # label 0 is the valid pixels
    candidate = holes & small[labels]
    if not candidate.any():
        return inv, conf, filled
    support = np.isfinite(inv) & (conf > 0)
    side = 2 * radius + 1
    kernel = np.ones((side, side), np.uint8)
    weight = np.where(support, conf, 0.0).astype(np.float32)
    value = np.where(support, inv, 0.0).astype(np.float32)
    count = cv2.boxFilter(support.astype(np.float32), -1, (side, side), normalize=False)
    den = cv2.boxFilter(weight, -1, (side, side), normalize=False)
    num = cv2.boxFilter(weight * value, -1, (side, side), normalize=False)
    # finite stand-ins for "no support" (inverse depths are > 0), so that no
    # subtraction overflows; count >= 3 keeps such windows out
    far = np.float32(np.finfo(np.float32).max)
    hi = cv2.dilate(np.where(support, inv, 0.0).astype(np.float32), kernel)
    lo = cv2.erode(np.where(support, inv, far).astype(np.float32), kernel)
    least = cv2.erode(np.where(support, conf, far).astype(np.float32), kernel)
    agree = (hi - lo) <= tolerance * lo
    filled = candidate & (count >= 3) & (den > 0) & (lo > 0) & agree
    fill_value = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    cap = 0.5 * float(conf[support].max()) if support.any() else 0.0
    inv_out = np.where(filled, fill_value, inv).astype(np.float32)
    conf_out = np.where(filled, np.minimum(least, cap), conf).astype(np.float32)
    return inv_out, conf_out, filled


def coarse_window(window: int) -> int:
    """The coarse level's NCC window: the fine one halved, rounded up to an odd side (7 -> 5)."""
    return max(3, ((window + 1) // 2) | 1)


def coarse_size(size: tuple[int, int]) -> tuple[int, int] | None:
    """The coarse level's size, half the working size; None when that is under 16 pixels a side."""
    w, h = size
    coarse = (round(w / 2), round(h / 2))
    return coarse if min(coarse) >= 16 else None


def _plane_maps(homographies: np.ndarray, inv_depths: np.ndarray, size: tuple[int, int]):
    """Per-pixel source coordinates of the planes as ``P + rho e``: P (3, H, W) float32, e (3,).

    A fronto-parallel plane's homography is affine in the plane's inverse
    depth rho: ``H(rho) = A + rho e [0, 0, 1]`` (the reference rays have
    z = 1), so one pixel's source point for any rho is ``A x + rho e``.
    """
    w, h = size
    e = (homographies[1] - homographies[0])[:, 2] / (inv_depths[1] - inv_depths[0])
    A = homographies[0].copy()
    A[:, 2] -= inv_depths[0] * e
    xs = np.arange(w, dtype=np.float32)[None, :]
    ys = np.arange(h, dtype=np.float32)[:, None]
    P = np.stack([(float(A[i, 0]) * xs + float(A[i, 2])) + float(A[i, 1]) * ys for i in range(3)])
    return P, e


def band_winner(
    ref_norm: np.ndarray,
    sources: list[tuple[np.ndarray, np.ndarray]],
    groups: list[list[int]],
    window: int,
    inv_depths: np.ndarray,
    centre: np.ndarray,
    c2: np.ndarray,
    band: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The fine sweep: per pixel the planes ``centre - band .. centre + band``, at full resolution.

    The cost is sweep_volume's pooled NCC; each neighbour is resampled per
    band offset with a per-pixel map (cv2.remap) since the planes differ from
    pixel to pixel. The winner is refined by a parabola like _winner's, and
    its confidence is its NCC times the margin over ``c2``, the best NCC
    outside the coarse peak.

    Args:
        ref_norm: (H, W) float32 normalised reference.
        sources: per neighbour, its normalised image and (D, 3, 3) homographies.
        groups: lists of indices into ``sources``.
        window: NCC window side (odd).
        inv_depths: (D,) plane inverse depths, uniformly spaced.
        centre: (H, W) int32 plane index in [0, D) at the centre of each pixel's band.
        c2: (H, W) float32 best NCC outside the coarse peak.
        band: planes on either side of the centre.
    Returns:
        inverse depth (H, W) float32 (NaN where the peak is not positive or on
        the first or last plane), confidence (H, W) float32 in [0, 1].
    """
    h, w = ref_norm.shape
    n_planes = len(inv_depths)
    pool = _PooledNcc(ref_norm, groups, window)
    # the band's planes are the centre plane's inverse depth plus a whole
    # number of steps; each neighbour's map for the centre plane is computed
    # once, an offset then adds a constant (``e`` times the step)
    step = (inv_depths[-1] - inv_depths[0]) / (n_planes - 1)
    rho = np.take(inv_depths.astype(np.float32), np.clip(centre, 0, n_planes - 1))
    bases = []
    for _, Hs in sources:
        P, e = _plane_maps(Hs, inv_depths, (w, h))
        bases.append(([cv2.scaleAdd(rho, float(e[i]), P[i]) for i in range(3)], e))
    nx, ny, nz = (np.empty((h, w), dtype=np.float32) for _ in range(3))
    warpers = [_Warper((w, h), (g.shape[1], g.shape[0])) for g, _ in sources]
    canvases = [np.empty((h, w), dtype=np.float32) for _ in sources]
    planes = [np.empty((h, w), dtype=np.float32) for _ in range(2)]
    c1, c_lo, c_hi = (np.empty((h, w), dtype=np.float32) for _ in range(3))
    best = np.zeros((h, w), dtype=np.float32)
    after = np.empty((h, w), dtype=np.uint8)
    better = np.empty((h, w), dtype=np.uint8)
    n_band = 2 * band + 1
    for k in range(n_band):
        shift = (k - band) * step
        for (g, _), ((bx, by, bz), e), canvas, warper in zip(
            sources, bases, canvases, warpers, strict=True
        ):
            cv2.add(bz, float(shift * e[2]), dst=nz)
            cv2.add(bx, float(shift * e[0]), dst=nx)
            cv2.add(by, float(shift * e[1]), dst=ny)
            warper.points(g, nx, ny, nz, canvas)
        plane, previous = planes[k % 2], planes[(k + 1) % 2]
        pool.plane(canvases, plane)
        # the first maximum over the band and its two neighbours on the cost curve
        if k == 0:
            for x in (c1, c_lo, c_hi):
                x[:] = plane
            continue
        # A scalar operand: cv2 takes it, its type stubs list arrays only.
        cv2.compare(best, float(k - 1), cv2.CMP_EQ, dst=after)  # type: ignore[call-overload]
        cv2.copyTo(plane, after, c_hi)
        cv2.compare(plane, c1, cv2.CMP_GT, dst=better)
        cv2.copyTo(previous, better, c_lo)
        cv2.copyTo(plane, better, c1)
        # a winner on the band's last plane has no plane after it: its own value
        cv2.copyTo(plane, better, c_hi)
        best[better > 0] = k
    # a winner on either end of the band gets no sub-plane offset: its peak
    # may lie outside the band
    offset = _parabola_offset(c_lo, c1, c_hi)
    offset[(best == 0) | (best == n_band - 1)] = 0.0
    plane_index = centre + (best.astype(np.int32) - band)
    inv = (inv_depths[0] + (plane_index.astype(np.float32) + offset) * step).astype(np.float32)
    return _peak_confidence(inv, c1 * pool.scale, c2, plane_index, n_planes)
