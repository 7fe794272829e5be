"""Normals: from depth as PGSR computes them, and oriented to face the camera.

Shapes use the same letters everywhere: V views, H, W image rows and columns,
P points, ``...`` any batch axes.
"""

from __future__ import annotations

import numpy as np

from priorbake.checks import as_K, check_dtype, check_shape
from priorbake.geometry.cameras import pixel_rays, separable_rays

__all__ = ["normals_from_depth", "orient_normals"]


def orient_normals(normal: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Flip normals so that they face the camera (n . ray < 0).

    Args:
        normal: (H, W, 3) float camera-frame normals, NaN where invalid.
        K: (3, 3) intrinsics of the map.
    Returns:
        (H, W, 3) same dtype as ``normal``; NaN stays NaN.
    """
    normal = np.asarray(normal)
    check_shape("normal", normal, "H W 3")
    check_dtype("normal", normal, "floating")
    h, w = normal.shape[:2]
    axes = separable_rays(as_K(K), (w, h))
    if axes is None:
        facing = np.einsum("hwc,hwc->hw", normal.astype(np.float64), pixel_rays(K, (w, h)))
    else:
        x, y = (a.astype(normal.dtype) for a in axes)
        with np.errstate(invalid="ignore", over="ignore"):  # inf normals: NaN, no warning
            facing = normal[..., 0] * x[None, :] + normal[..., 1] * y[:, None] + normal[..., 2]
    return np.where((facing > 0)[..., None], -normal, normal).astype(normal.dtype, copy=False)


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit normals of a depth map, as PGSR computes them from rendered depth.

    Every pixel is back-projected with K; the normal is the normalised cross
    product of the central differences p[i, j+1] - p[i, j-1] and
    p[i+1, j] - p[i-1, j], oriented to face the camera. Border pixels and
    pixels with a NaN neighbour (or a degenerate cross product) are NaN.

    Args:
        depth: (H, W) float z-depth, NaN where invalid.
        K: (3, 3) intrinsics of the map.
    Returns:
        (H, W, 3) float32 camera-frame unit normals.
    """
    depth = np.asarray(depth)
    check_shape("depth", depth, "H W")
    check_dtype("depth", depth, "floating")
    K = as_K(K)
    h, w = depth.shape
    if h < 3 or w < 3:
        return np.full((h, w, 3), np.nan, dtype=np.float32)
    # Both paths below write every interior pixel; only the border is NaN by definition.
    out = np.empty((h, w, 3), dtype=np.float32)
    out[[0, -1]] = np.nan
    out[:, [0, -1]] = np.nan
    axes = separable_rays(K, (w, h))
    if axes is not None and depth.dtype == np.float32:
        _normals_separable(depth, K, axes, out)
        return out
    # Depth that overflowed to inf (a disparity near 0 inverted in float32)
    # makes 0 * inf on the principal ray and inf - inf in the differences:
    # those pixels come out NaN, which is what they should be, without a warning.
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if axes is None:
            rays = pixel_rays(K, (w, h))
            X, Y = rays[..., 0] * depth, rays[..., 1] * depth
        else:
            # float32 maps stay float32: the normal of a float32 depth is no better in float64.
            dt = np.dtype(np.float64 if depth.dtype == np.float64 else np.float32)
            d = depth.astype(dt, copy=False)
            X = axes[0].astype(dt)[None, :] * d
            Y = axes[1].astype(dt)[:, None] * d
    Z = depth
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        ax, ay, az = (c[1:-1, 2:] - c[1:-1, :-2] for c in (X, Y, Z))
        bx, by, bz = (c[2:, 1:-1] - c[:-2, 1:-1] for c in (X, Y, Z))
        nx = ay * bz - az * by
        ny = az * bx - ax * bz
        nz = ax * by - ay * bx
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        inv = np.where(length > 0, 1.0 / length, np.nan)
        # The point itself is the viewing ray (camera centre at the origin).
        facing = nx * X[1:-1, 1:-1] + ny * Y[1:-1, 1:-1] + nz * Z[1:-1, 1:-1]
        sign = np.where(facing > 0, -inv, inv)
        sign = np.where(np.isfinite(Z[1:-1, 1:-1]), sign, np.nan)
        out[1:-1, 1:-1, 0] = nx * sign
        out[1:-1, 1:-1, 1] = ny * sign
        out[1:-1, 1:-1, 2] = nz * sign
    return out


#: Pixels per block of the separable kernel. Its seven float32 scratch blocks
#: (3.5 MB) stay in the cache instead of streaming 4 MB temporaries through
#: memory for every step (2-3 x faster at 1 MP, measured); numpy hands the GIL
#: to the bake's other threads once per step and block, and in a bake on 2
#: cores fewer, larger blocks cost less (a view's CPU, medians of 6: 32k
#: pixels 47 ms, 64k 46, 128k 43, 256k 44).
_BLOCK_PIXELS = 1 << 17


def _normals_separable(depth: np.ndarray, K: np.ndarray, axes, out: np.ndarray) -> None:
    """The same cross product for a float32 map and a K without skew, in closed form.

    With rays (x_j, y_i, 1), x_j = (j + 0.5 - cx) / fx, the central differences
    of the back-projected points reduce to those of the depth: with
    gx = d[i, j+1] - d[i, j-1], sx = d[i, j+1] + d[i, j-1] (gy, sy along the
    column), fx * fy times the cross product is
    (-fx gx sy, -fy gy sx, sx sy - x_j n_x - y_i n_y), and its dot product with
    the point is d sx sy. Computed in blocks of rows (:data:`_BLOCK_PIXELS`)
    with scratch buffers reused from block to block.
    """
    k = K / K[2, 2]
    fx, fy = np.float32(k[0, 0]), np.float32(k[1, 1])
    h, w = depth.shape
    x = axes[0][1:-1].astype(np.float32)[None, :]
    y_all = axes[1].astype(np.float32)
    rows = max(1, min(h - 2, _BLOCK_PIXELS // (w - 2)))
    scratch = np.empty((7, rows, w - 2), dtype=np.float32)
    bad_scratch = np.empty((2, rows, w - 2), dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for a in range(1, h - 1, rows):
            b = min(a + rows, h - 1)
            n = b - a
            nx, ny, nz, sy, facing, length, tmp = (s[:n] for s in scratch)
            bad, flip = (s[:n] for s in bad_scratch)
            right, left = depth[a:b, 2:], depth[a:b, :-2]
            down, up = depth[a + 1 : b + 1, 1:-1], depth[a - 1 : b - 1, 1:-1]
            np.add(down, up, out=sy)
            np.subtract(right, left, out=nx)  # gx
            nx *= sy
            nx *= -fx
            np.add(right, left, out=nz)  # sx
            np.subtract(down, up, out=ny)  # gy
            ny *= nz
            ny *= -fy
            nz *= sy
            np.multiply(depth[a:b, 1:-1], nz, out=facing)
            np.multiply(x, nx, out=tmp)
            nz -= tmp
            np.multiply(y_all[a:b, None], ny, out=tmp)
            nz -= tmp
            np.multiply(nx, nx, out=length)
            np.multiply(ny, ny, out=tmp)
            length += tmp
            np.multiply(nz, nz, out=tmp)
            length += tmp
            np.sqrt(length, out=length)
            # 1 / length facing the camera (n . p < 0), NaN where degenerate or the centre is NaN
            np.greater(length, 0, out=bad)
            np.isfinite(facing, out=flip)
            bad &= flip
            np.logical_not(bad, out=bad)
            np.greater(facing, 0, out=flip)
            inv = np.divide(np.float32(1.0), length, out=length)
            inv[bad] = np.nan
            np.negative(inv, out=inv, where=flip)
            inner = out[a:b, 1:-1]
            np.multiply(nx, inv, out=inner[..., 0])
            np.multiply(ny, inv, out=inner[..., 1])
            np.multiply(nz, inv, out=inner[..., 2])
