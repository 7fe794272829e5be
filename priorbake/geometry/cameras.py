"""Cameras: centres, look-at poses, relative poses, neighbours, pixel rays, projection.

OpenCV axes; K uses COLMAP's pixel convention (the top-left pixel's centre is (0.5, 0.5)).

Shapes use the same letters everywhere: V views, H, W image rows and columns,
P points, ``...`` any batch axes.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from priorbake.checks import as_K, as_size, check_dtype, check_shape
from priorbake.errors import InputError

__all__ = [
    "backproject",
    "camera_centers",
    "look_at",
    "neighbour_baseline",
    "neighbour_scores",
    "optical_axes",
    "pixel_offset",
    "pixel_rays",
    "project",
    "relative_pose",
    "separable_rays",
    "view_neighbours",
]


def camera_centers(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centres ``-R^T t``.

    Args:
        cam_from_world: (V, 3, 4) float.
    Returns:
        (V, 3) float64.
    """
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    check_shape("cam_from_world", cam_from_world, "V 3 4")
    R = cam_from_world[:, :, :3]
    t = cam_from_world[:, :, 3]
    return -np.einsum("vji,vj->vi", R, t)


def look_at(
    centre: npt.ArrayLike,
    target: npt.ArrayLike = (0.0, 0.0, 0.0),
    up: npt.ArrayLike = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """The OpenCV ``cam_from_world`` of a camera at ``centre`` looking at ``target``.

    Image x is ``forward x up`` (right), image y is ``forward x right`` (down),
    so ``up`` points up in the image.

    Args:
        centre: (3,) camera centre. target: (3,) point on the optical axis.
        up: (3,) world direction that appears up; not parallel to the axis.
    Returns:
        (3, 4) float64 ``[R|t]``.
    """
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    forward = np.asarray(target, dtype=np.float64).reshape(3) - centre
    forward /= np.linalg.norm(forward)
    up_axis = np.asarray(up, dtype=np.float64).reshape(3)
    right = np.cross(forward, up_axis)
    norm = np.linalg.norm(right)
    if norm == 0:
        raise InputError(
            f"look_at: up {tuple(up_axis.tolist())} is parallel to the viewing direction"
        )
    right /= norm
    R = np.stack([right, np.cross(forward, right), forward])
    return np.concatenate([R, (-R @ centre)[:, None]], axis=1)


def relative_pose(
    src_cam_from_world: np.ndarray, dst_cam_from_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``dst_from_src``: the rigid map from one camera's frame to another's.

    Args:
        src_cam_from_world: (3, 4). dst_cam_from_world: (3, 4).
    Returns:
        R (3, 3) and t (3,) float64 with ``x_dst = R @ x_src + t``.
    """
    src = np.asarray(src_cam_from_world, dtype=np.float64)
    dst = np.asarray(dst_cam_from_world, dtype=np.float64)
    check_shape("src_cam_from_world", src, "3 4")
    check_shape("dst_cam_from_world", dst, "3 4")
    R = dst[:, :3] @ src[:, :3].T
    return R, dst[:, 3] - R @ src[:, 3]


#: Up to this many views the nearest centres are found by brute force: importing scipy's
#: k-d tree alone takes ~0.3 s; every pair of 1,024 views takes ~0.1 s (4,000: 1.6 s).
_BRUTE_FORCE_VIEWS = 1024


def _block_rows(n_views: int) -> int:
    """Rows of a block of pairs: about 2**17 pairs, a few MB, not the (V, V) matrix."""
    return max(1, 2**17 // n_views)


def neighbour_baseline(centres: np.ndarray) -> float:
    """The median distance from a camera centre to its nearest other centre (1.0 if degenerate).

    Args:
        centres: (V, 3) float64 camera centres.
    """
    centres = np.asarray(centres, dtype=np.float64)
    check_shape("centres", centres, "V 3")
    if centres.shape[0] < 2:
        return 1.0
    if centres.shape[0] <= _BRUTE_FORCE_VIEWS:
        nearest = np.empty(len(centres))
        step = _block_rows(len(centres))
        for start in range(0, len(centres), step):
            block = centres[start : start + step]
            dist = np.linalg.norm(block[:, None, :] - centres[None, :, :], axis=-1)
            dist[np.arange(len(block)), np.arange(start, start + len(block))] = np.inf
            nearest[start : start + len(block)] = dist.min(axis=1)
    else:
        from scipy.spatial import cKDTree

        _, idx = cKDTree(centres).query(centres, k=2)
        # The nearest other centre; with duplicate centres the query may list self second.
        other = np.where(idx[:, 0] == np.arange(len(centres)), idx[:, 1], idx[:, 0])
        nearest = np.linalg.norm(centres - centres[other], axis=-1)
    baseline = float(np.median(nearest))
    return baseline if np.isfinite(baseline) and baseline > 0 else 1.0


def neighbour_scores(
    centres: np.ndarray,
    axes: np.ndarray,
    baseline: float,
    rows: int | np.ndarray,
    cols: np.ndarray,
) -> np.ndarray:
    """The neighbour distance of :func:`view_neighbours` between views ``rows`` and ``cols``.

    Args:
        centres: (V, 3) camera centres. axes: (V, 3) unit optical axes.
        baseline: :func:`neighbour_baseline` of the centres.
        rows: (R,) or (R, 1) view indices. cols: (C,) or (R, C) view indices.
    Returns:
        (R, C) or broadcast float64: centre distance / baseline + 2 (1 - cos angle).
    """
    dist = np.linalg.norm(centres[rows] - centres[cols], axis=-1)
    cos = np.einsum("...i,...i->...", axes[rows], axes[cols])
    return dist / baseline + 2.0 * (1.0 - np.clip(cos, -1.0, 1.0))


def optical_axes(cam_from_world: np.ndarray) -> np.ndarray:
    """(V, 3) unit optical axes (R's third row) of (V, 3, 4) cameras."""
    axes = np.asarray(cam_from_world, dtype=np.float64)[:, 2, :3]
    return axes / np.linalg.norm(axes, axis=1, keepdims=True)


def view_neighbours(cam_from_world: np.ndarray, k: int, *, chunk: int = 4096) -> np.ndarray:
    """The ``k`` nearest views of every view, by camera centre and viewing direction.

    The distance adds the centre distance (in units of the median nearest-
    neighbour baseline, so it is scale-free) and the angle between optical axes
    (1 - cos, doubled), so that cameras side by side but looking away from each
    other are not neighbours. Ties break by index, so the result is deterministic.

    Up to 1,024 views every pair is scored, in blocks of rows. Above, a k-d
    tree of the centres gives each view its nearest centres; since the angle
    term is >= 0, a candidate list is complete once its k-th best distance is
    below the centre distance of the farthest candidate (else the list is
    doubled). Memory is O(V k), not V x V.

    Args:
        cam_from_world: (V, 3, 4) float.
        k: neighbours per view, clipped to V - 1.
        chunk: views per batch of queries (bounds the working memory).
    Returns:
        (V, min(k, V - 1)) int64 view indices, nearest first.
    """
    centres = camera_centers(cam_from_world)
    n_views = centres.shape[0]
    k = int(min(max(k, 0), n_views - 1))
    if k == 0:
        return np.zeros((n_views, 0), dtype=np.int64)
    baseline = neighbour_baseline(centres)
    axes = optical_axes(cam_from_world)
    out = np.empty((n_views, k), dtype=np.int64)
    if n_views <= _BRUTE_FORCE_VIEWS:
        # Every pair, scored as below, in blocks of rows (the same order: score, then index).
        cols = np.arange(n_views)
        step = _block_rows(n_views)
        for lo in range(0, n_views, step):
            rows = np.arange(lo, min(lo + step, n_views))
            score = neighbour_scores(centres, axes, baseline, rows[:, None], cols[None, :])
            score[np.arange(len(rows)), rows] = np.inf
            idx = np.broadcast_to(cols, score.shape)
            out[rows] = np.lexsort((idx, score), axis=1)[:, :k]
        return out
    from scipy.spatial import cKDTree

    tree = cKDTree(centres)
    for lo in range(0, n_views, chunk):
        rows = np.arange(lo, min(lo + chunk, n_views))
        m = min(n_views, max(2 * k + 1, k + 16))
        while rows.size:
            _, idx = tree.query(centres[rows], k=m)
            idx = idx.reshape(len(rows), m)
            score = neighbour_scores(centres, axes, baseline, rows[:, None], idx)
            score[idx == rows[:, None]] = np.inf
            order = np.lexsort((idx, score), axis=1)
            best = np.take_along_axis(idx, order[:, :k], axis=1)
            kth = np.take_along_axis(score, order[:, k - 1 : k], axis=1)[:, 0]
            # No view outside the m nearest centres can score below their farthest distance.
            bound = np.linalg.norm(centres[rows] - centres[idx[:, -1]], axis=-1) / baseline
            exact = (kth < bound) | (m == n_views)
            out[rows[exact]] = best[exact]
            rows = rows[~exact]
            m = min(n_views, 2 * m)
    return out


def pixel_offset(offset: float) -> np.ndarray:
    """(3, 3) homography that adds ``offset`` to both pixel coordinates.

    ``pixel_offset(0.5)`` takes integer pixel indices (cv2.remap's and
    warpPerspective's convention, pixel centre at (j, i)) to this package's +0.5
    convention; ``pixel_offset(-0.5)`` goes back. So ``pixel_offset(-0.5) @ K``
    is K for index coordinates.
    """
    return np.array([[1.0, 0.0, offset], [0.0, 1.0, offset], [0.0, 0.0, 1.0]])


def separable_rays(K: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-column x and per-row y of the z = 1 rays when K has no skew, else None.

    Without skew the rays are separable, so the hot paths (normals, orientation)
    work on (W,) and (H,) vectors instead of an (H, W, 3) ray grid.
    """
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] == 0:
        return None
    w, h = size
    k = K / K[2, 2]
    x = (np.arange(w, dtype=np.float64) + 0.5 - k[0, 2]) / k[0, 0]
    y = (np.arange(h, dtype=np.float64) + 0.5 - k[1, 2]) / k[1, 1]
    return x, y


def pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera-frame rays through the pixel centres, scaled so that z = 1.

    Pixel (col j, row i) has its centre at (j + 0.5, i + 0.5).

    Args:
        K: (3, 3) pinhole intrinsics.
        size: (w, h) image size.
    Returns:
        (H, W, 3) float64 rays (x, y, 1).
    """
    K = as_K(K)
    w, h = as_size("size", size)
    axes = separable_rays(K, (w, h))
    if axes is not None:
        rays = np.ones((h, w, 3), dtype=np.float64)
        rays[..., 0] = axes[0][None, :]
        rays[..., 1] = axes[1][:, None]
        return rays
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)
    rays = pix @ np.linalg.inv(K).T
    return rays / rays[..., 2:3]


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points of a z-depth map.

    Args:
        depth: (H, W) float z-depth, NaN where invalid.
        K: (3, 3) intrinsics of the map.
    Returns:
        (H, W, 3) float64 points; NaN where depth is NaN.
    """
    depth = np.asarray(depth)
    check_shape("depth", depth, "H W")
    check_dtype("depth", depth, "floating")
    h, w = depth.shape
    return pixel_rays(K, (w, h)) * depth.astype(np.float64)[..., None]


def project(
    points_world: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a camera.

    Args:
        points_world: (P, 3) float world points.
        K: (3, 3) intrinsics.
        cam_from_world: (3, 4) [R|t].
    Returns:
        xy: (P, 2) float64 pixel coordinates (+0.5 convention), NaN where z <= 0.
        z: (P,) float64 camera-frame depth.
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    check_shape("points_world", points_world, "P 3")
    K = as_K(K)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    check_shape("cam_from_world", cam_from_world, "3 4")
    cam = points_world @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    z = cam[:, 2].copy()
    uvw = cam @ K.T
    with np.errstate(invalid="ignore", divide="ignore"):
        xy = uvw[:, :2] / uvw[:, 2:3]
        xy[~(z > 0)] = np.nan
    return xy, z
