"""Normals: from depth as PGSR computes them, and oriented to face the camera.

Shapes use the same letters everywhere: V views, H, W image rows and columns,
P points, ``...`` any batch axes.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from priorbake.checks import as_K, check_dtype, check_shape, expected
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


def normals_from_depth(depth: np.ndarray, K: np.ndarray, dtype: Any = np.float32) -> np.ndarray:
    """Unit normals of a depth map, as PGSR computes them from rendered depth.

    Every pixel is back-projected with K; the normal is the normalised cross
    product of the central differences p[i, j+1] - p[i, j-1] and
    p[i+1, j] - p[i-1, j], oriented to face the camera. Border pixels, pixels
    with a NaN neighbour, pixels of depth 0 (the camera centre faces no way)
    and pixels with a degenerate cross product are NaN.

    Args:
        depth: (H, W) float z-depth, NaN where invalid.
        K: (3, 3) intrinsics of the map.
        dtype: float32, or float16 (what the cache stores: the float32 kernel
            rounds in its last pass, to the same bits as a cast of its result).
    Returns:
        (H, W, 3) camera-frame unit normals of ``dtype``.
    """
    depth = np.asarray(depth)
    check_shape("depth", depth, "H W")
    check_dtype("depth", depth, "floating")
    K = as_K(K)
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float16):
        raise expected("dtype", "float32 or float16", dtype)
    h, w = depth.shape
    if h < 3 or w < 3:
        return np.full((h, w, 3), np.nan, dtype=dtype)
    axes = separable_rays(K, (w, h))
    if axes is not None and depth.dtype == np.float32:
        out = np.empty((h, w, 3), dtype=dtype)
        out[[0, -1]] = np.nan  # the kernel writes every row but the first and the last
        _normals_separable(depth, K, axes, out)
        return out
    # The path below writes every interior pixel; only the border is NaN by definition.
    out = np.empty((h, w, 3), dtype=np.float32)
    out[[0, -1]] = np.nan
    out[:, [0, -1]] = np.nan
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
        centre = Z[1:-1, 1:-1]
        sign = np.where(np.isfinite(centre) & (centre != 0), sign, np.nan)
        out[1:-1, 1:-1, 0] = nx * sign
        out[1:-1, 1:-1, 1] = ny * sign
        out[1:-1, 1:-1, 2] = nz * sign
    return out.astype(dtype, copy=False)


#: Pixels per block of the separable kernel. Its five float32 scratch blocks
#: (2.5 MB) stay in the cache instead of streaming 4 MB temporaries through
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
    column), the cross product is fx fy sx sy (-u, -v, 1 + x_j u + y_i v) with
    u = fx gx / sx, v = fy gy / sy, and its dot product with the point is
    d fx fy sx sy; so the normal facing the camera is sign(d) (u, v, -1 - x_j u
    - y_i v) / |(u, v, 1 + x_j u + y_i v)|. A pixel whose depth is 0, or
    whose neighbours sum to 0 (depth changing sign: no z-depth does), is NaN.

    Computed in blocks of whole rows (:data:`_BLOCK_PIXELS`) on the flat map,
    so that every step runs over contiguous memory (strided rows and strided
    channel writes cost numpy 2-3 x as much); the neighbours of a border
    column wrap to the next row, and the border columns are set to NaN after.
    """
    k = K / K[2, 2]
    fx, fy = np.float32(k[0, 0]), np.float32(k[1, 1])
    h, w = depth.shape
    flat = np.ascontiguousarray(depth).reshape(-1)
    rows = max(1, min(h - 2, _BLOCK_PIXELS // w))
    neg_x = np.tile(-axes[0].astype(np.float32), rows)
    neg_y = -axes[1].astype(np.float32)
    scratch = np.empty((5, rows * w), dtype=np.float32)
    # float16 out: OpenCV multiplies and rounds in one pass per channel, which
    # saves the cast of the whole float32 result (~2 ms at 1 MP, measured).
    half = np.empty((3, rows * w), np.float16) if out.dtype == np.float16 else None
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for a in range(1, h - 1, rows):
            b = min(a + rows, h - 1)
            n, p, q = b - a, a * w, b * w
            u, v, z, length, s = (buf[: n * w] for buf in scratch)
            right, left = flat[p + 1 : q + 1], flat[p - 1 : q - 1]
            down, up = flat[p + w : q + w], flat[p - w : q - w]
            centre = flat[p:q]
            np.subtract(right, left, out=u)
            np.add(right, left, out=s)
            np.divide(u, s, out=u)
            u *= fx
            np.subtract(down, up, out=v)
            np.add(down, up, out=s)
            np.divide(v, s, out=v)
            v *= fy
            np.multiply(neg_x[: n * w], u, out=z)
            np.multiply(neg_y[a:b, None], v.reshape(n, w), out=s.reshape(n, w))
            z += s
            z -= np.float32(1.0)
            # OpenCV's magnitude is one vectorised pass where numpy takes three.
            _into(cv2.magnitude(u, v, magnitude=s), s)
            _into(cv2.magnitude(s, z, magnitude=length), length)
            # s = sign(d) / |n|: NaN where d is NaN or 0 (0 / 0), and, through
            # |n| * 0, where |n| is not finite (a neighbour sum of 0).
            np.abs(centre, out=s)
            s *= length
            np.divide(centre, s, out=s)
            length *= np.float32(0.0)
            s += length
            if half is None:
                u *= s
                v *= s
                z *= s
                parts = [u, v, z]
            else:
                parts = [c[: n * w] for c in half]
                for c, part in zip((u, v, z), parts, strict=True):
                    _into(cv2.multiply(c, s, dst=part, dtype=cv2.CV_16F), part)
            block = out[a:b]
            _into(cv2.merge([part.reshape(n, w) for part in parts], dst=block), block)
    out[:, [0, -1]] = np.nan


def _into(result: np.ndarray, dst: np.ndarray) -> None:
    """Make sure an OpenCV result with ``dst=`` is in ``dst`` (OpenCV reallocates
    a destination it cannot use instead of failing)."""
    if result is not dst and not np.shares_memory(result, dst):
        dst[...] = result.reshape(dst.shape)
