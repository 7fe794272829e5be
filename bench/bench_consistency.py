"""Consistency confidence: cost against the floor of the work, and memory against the view count.

    .venv/bin/python bench/bench_consistency.py [--views 50] [--width 1600] [--height 1200]

1. Time. A synthetic in-memory scene (analytic depth maps of a ground plane and
   an occluding plate, seen by a ring of cameras), 4 neighbours per view. The
   floor is the warp itself, done as cheaply as numpy and cv2 allow: for every
   (view, neighbour) pair, the remap coordinates from the view's depth (one
   folded 3x3 homography, preallocated float32 buffers) and one cv2.remap of the
   neighbour's depth. Measured side by side with consistency_confidence over all
   views (best of --repeat runs each). Also printed: cv2.remap alone, with the
   coordinates precomputed.
2. Memory. Small caches of 10 and 50 views: peak traced allocation
   (tracemalloc; numpy and zarr buffers included) of compute_consistency, which
   reads, scores and writes every view. It must not grow with the view count.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from priorbake.cache.writer import CacheWriter  # noqa: E402
from priorbake.derive.consistency import (  # noqa: E402
    _relative_homography,
    _remap_coords,
    _Workspace,
    compute_consistency,
)
from priorbake.derive.reprojection import consistency_confidence  # noqa: E402
from priorbake.geometry.cameras import look_at, view_neighbours  # noqa: E402
from priorbake.scene.types import Scene, View  # noqa: E402


def ring(n: int, width: int, height: int):
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    cams = np.stack([look_at((2.0 * np.cos(a), 2.0 * np.sin(a), 2.5)) for a in angles])
    return np.repeat(K[None], n, axis=0), cams


def analytic_depth(K, cam_from_world, width, height) -> np.ndarray:
    """z-depth of the ground z = 0 and a plate z = 0.6, |x|, |y| < 0.5 (float32, NaN missed)."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    centre = -R.T @ t
    u = (np.arange(width, dtype=np.float32) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float32) + 0.5 - K[1, 2]) / K[1, 1]
    # World-space ray per unit z-depth: R^T (u, v, 1); only its components are needed.
    dx = R[0, 0] * u[None, :] + R[1, 0] * v[:, None] + R[2, 0]
    dy = R[0, 1] * u[None, :] + R[1, 1] * v[:, None] + R[2, 1]
    dz = (R[0, 2] * u[None, :] + R[1, 2] * v[:, None] + R[2, 2]).astype(np.float32)
    ground = (-centre[2] / dz).astype(np.float32)
    plate = ((0.6 - centre[2]) / dz).astype(np.float32)
    inside = (np.abs(centre[0] + plate * dx) < 0.5) & (np.abs(centre[1] + plate * dy) < 0.5)
    depth = np.where(inside & (plate > 0), plate, ground)
    depth[~(depth > 0)] = np.nan
    return depth.astype(np.float32)


def floor_view(v, depths, Ks, cams, nbrs, ws) -> None:
    for n in nbrs[v]:
        G, q, _ = _relative_homography(Ks[v], cams[v], Ks[n], cams[n])
        _remap_coords(depths[v], G, q, ws)
        cv2.remap(
            depths[n],
            ws.map_x,
            ws.map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )


def remap_view(v, depths, maps, nbrs) -> None:
    for j, n in enumerate(nbrs[v]):
        mx, my = maps[j]
        cv2.remap(
            depths[n],
            mx,
            my,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )


def full_view(v, depths, Ks, cams, nbrs) -> None:
    consistency_confidence(v, depths, Ks, cams, nbrs)


def timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        gc.collect()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_time(n_views, width, height, k, repeat) -> None:
    Ks, cams = ring(n_views, width, height)
    t0 = time.perf_counter()
    depths = [analytic_depth(Ks[i], cams[i], width, height) for i in range(n_views)]
    nbrs = view_neighbours(cams, k)
    print(
        f"scene: {n_views} views {width}x{height}, {k} neighbours, "
        f"{n_views * k} warps (built in {time.perf_counter() - t0:.1f} s)"
    )
    # Per view, the floor, cv2.remap alone and the full score run back to back,
    # best of --repeat each: the machine's load hits all three alike.
    ws = _Workspace(height, width)
    t_floor = t_full = t_remap = 0.0
    for v in range(n_views):
        maps = []
        for n in nbrs[v]:
            G, q, _ = _relative_homography(Ks[v], cams[v], Ks[n], cams[n])
            _remap_coords(depths[v], G, q, ws)
            maps.append((ws.map_x.copy(), ws.map_y.copy()))
        best = [float("inf")] * 3
        for _ in range(repeat):
            best[0] = min(best[0], timed(floor_view, v, depths, Ks, cams, nbrs, ws))
            best[1] = min(best[1], timed(remap_view, v, depths, maps, nbrs))
            best[2] = min(best[2], timed(full_view, v, depths, Ks, cams, nbrs))
        t_floor, t_remap, t_full = t_floor + best[0], t_remap + best[1], t_full + best[2]
    print(
        f"floor (coords + cv2.remap per pair): {t_floor:7.3f} s  ({1e3 * t_floor / (n_views * k):.1f} ms/warp)"
    )
    print(
        f"cv2.remap alone (coords given):      {t_remap:7.3f} s  ({1e3 * t_remap / (n_views * k):.1f} ms/warp)"
    )
    print(
        f"consistency_confidence, all views:   {t_full:7.3f} s  ({1e3 * t_full / n_views:.1f} ms/view)"
    )
    print(f"ratio full / floor:       {t_full / t_floor:5.2f}  (target <= 3)")
    print(f"ratio full / remap alone: {t_full / t_remap:5.2f}  (for reference)")


ATTRS = {
    "model": "bench-mono",
    "kind": "monocular",
    "weights": None,
    "runtime": {},
    "preprocess": {},
    "options": {},
    "outputs": {},
    "depth": {"kind": "relative", "units": "scene", "aligned": "sparse"},
    "normal": {"frame": "opencv_camera", "source": "depth"},
    "confidence": {"normalization": "none"},
}


def make_cache(root: Path, n_views, width, height) -> Path:
    Ks, cams = ring(n_views, width, height)
    views = [
        View(
            name=f"{i:04d}.png",
            image_path=root / f"{i:04d}.png",
            size=(width, height),
            K=Ks[i],
            cam_from_world=cams[i],
        )
        for i in range(n_views)
    ]
    path = root / f"ring{n_views}.zarr"
    with CacheWriter(
        path,
        Scene(id=f"bench/ring{n_views}", layout="colmap", root=root, image_dir=root, views=views),
    ) as cw:
        pw = cw.prior("mono", ATTRS)
        for i in range(n_views):
            d = analytic_depth(Ks[i], cams[i], width, height)
            pw.write_view(i, depth=d, depth_model=d, alignment=(1.0, 0.0, 0.0))
        pw.finish()
        cw.finish()
    return path


def bench_memory(width, height, k) -> None:
    peaks = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (10, 50):
            path = make_cache(Path(tmp), n, width, height)
            gc.collect()
            tracemalloc.start()
            t0 = time.perf_counter()
            compute_consistency(path, "mono", neighbours=k)
            elapsed = time.perf_counter() - t0
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            peaks[n] = peak
            print(
                f"cache {n:2d} views {width}x{height}: peak traced {peak / 2**20:6.1f} MiB "
                f"({peak / (width * height * 4):.1f} depth maps), {elapsed:.1f} s"
            )
    print(f"ratio peak 50 / 10 views: {peaks[50] / peaks[10]:5.2f}  (target ~1: does not grow)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=50)
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1200)
    ap.add_argument("--neighbours", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cache-width", type=int, default=320)
    ap.add_argument("--cache-height", type=int, default=240)
    args = ap.parse_args()
    print(f"cv2 {cv2.__version__} threads {cv2.getNumThreads()}, numpy {np.__version__}")
    bench_time(args.views, args.width, args.height, args.neighbours, args.repeat)
    bench_memory(args.cache_width, args.cache_height, args.neighbours)


if __name__ == "__main__":
    main()
