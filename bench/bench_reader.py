"""Trainers' read path: the cache against per-view .npy files, side by side.

A 49-view 1600x1200 scene's depth (float32), confidence and normals is
written twice: as a priorbake cache (depth float32, confidence and normals
float16, Blosc-compressed, one chunk per view) and as what trainers read
today, three float32 .npy files per view. Then every view's three maps are
loaded, both ways, alternating, with the files evicted from the page cache
before each cold pass (posix_fadvise DONTNEED: a trainer starting on a
scene it has not read since the bake) and kept for the warm passes.

Targets: the cache loads at least as fast as the .npy files (time ratio
<= 1.0) at no more than 0.55 x their bytes.

The maps are smooth fields with model-like noise in the low bits, NaN
outside a foreground mask, and normals from the depth, so compression sees
what a real prior gives it rather than constant or random data.

    .venv/bin/python bench/bench_reader.py [--views 49] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

import priorbake  # noqa: E402
from priorbake.cache.writer import CacheWriter  # noqa: E402
from priorbake.geometry.normals import normals_from_depth
from priorbake.scene.types import Scene, View  # noqa: E402

W, H = 1600, 1200
ATTRS = {
    "model": "bench",
    "kind": "multiview",
    "weights": None,
    "runtime": {},
    "preprocess": {},
    "options": {},
    "outputs": {},
    "depth": {"kind": "relative", "units": "scene", "aligned": "sparse"},
    "normal": {"frame": "opencv_camera", "source": "depth"},
    "confidence": {"normalization": "minmax"},
}


def maps(i: int, K: np.ndarray):
    rng = np.random.default_rng(i)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    phase = i * 0.37
    depth = 2.0 + 0.4 * np.sin(xx / 310 + phase) * np.cos(yy / 270) + 0.0002 * xx
    inside = np.hypot(xx - W / 2, yy - H / 2) < 0.45 * W
    depth = np.where(inside, depth * (1 + 2e-4 * rng.standard_normal((H, W))), np.nan).astype(
        np.float32
    )
    conf = np.where(
        inside, 1 / (1 + np.exp(-np.sin(xx / 90 + phase) - np.cos(yy / 120))), 0
    ).astype(np.float32)
    normal = normals_from_depth(depth, K)
    return depth, conf, normal


def evict(paths) -> None:
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def files_under(root: Path) -> list[str]:
    return [os.path.join(r, f) for r, _, fs in os.walk(root) for f in fs]


def build(tmp: Path, n: int) -> tuple[Path, Path]:
    K = np.array([[1400.0, 0, W / 2], [0, 1400.0, H / 2], [0, 0, 1]])
    views = []
    for i in range(n):
        img = tmp / "images" / f"{i:04d}.png"
        img.parent.mkdir(parents=True, exist_ok=True)
        img.write_bytes(b"0")
        cfw = np.hstack([np.eye(3), [[0.1 * i], [0], [0]]])
        views.append(View(name=img.name, image_path=img, size=(W, H), K=K, cam_from_world=cfw))
    scene = Scene(
        id="bench/reader", layout="colmap", root=tmp, image_dir=tmp / "images", views=views
    )
    cache, npy = tmp / "cache.zarr", tmp / "npy"
    npy.mkdir()
    with CacheWriter(cache, scene) as cw:
        pw = cw.prior("bench", ATTRS, has_confidence=True)
        for i in range(n):
            depth, conf, normal = maps(i, K)
            pw.write_view(
                i,
                depth=depth,
                depth_model=None,
                confidence=conf,
                normal=normal,
                alignment=(1.0, 0.0, 0.0),
            )
            np.save(npy / f"{i:04d}_depth.npy", depth)
            np.save(npy / f"{i:04d}_conf.npy", conf)
            np.save(npy / f"{i:04d}_normal.npy", normal)
        pw.finish()
        cw.finish()
    return cache, npy


def read_npy(npy: Path, n: int) -> int:
    total = 0
    for i in range(n):
        for key in ("depth", "conf", "normal"):
            total += np.load(npy / f"{i:04d}_{key}.npy").size
    return total


def read_cache(cache: Path, n: int) -> int:
    prior = priorbake.open_cache(cache).prior("bench")
    total = 0
    for i in range(n):
        view = prior[i]
        total += view.depth.size + view.confidence.size + view.normal.size
    return total


def read_cache_bulk(cache: Path, n: int, dtype=np.float32) -> int:
    prior = priorbake.open_cache(cache).prior("bench")
    loaded = prior.load(("depth", "confidence", "normal"), dtype=dtype)
    return sum(a.size for key in loaded for a in loaded[key])


def timed(fn, *args, cold_files=None) -> float:
    if cold_files is not None:
        evict(cold_files)
    started = time.perf_counter()
    fn(*args)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    n = args.views
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        cache, npy = build(Path(tmp), n)
        os.sync()
        cache_files, npy_files = files_under(cache), files_under(npy)
        cache_bytes = sum(os.path.getsize(f) for f in cache_files if "/priors/bench/" in f)
        npy_bytes = sum(os.path.getsize(f) for f in npy_files)
        assert read_cache(cache, n) == read_npy(npy, n)
        results = {
            k: []
            for k in (
                "npy cold",
                "cache cold",
                "bulk cold",
                "stored cold",
                "npy warm",
                "cache warm",
                "bulk warm",
                "stored warm",
            )
        }
        for _ in range(args.repeats):
            results["npy cold"].append(timed(read_npy, npy, n, cold_files=npy_files))
            results["cache cold"].append(timed(read_cache, cache, n, cold_files=cache_files))
            results["bulk cold"].append(timed(read_cache_bulk, cache, n, cold_files=cache_files))
            results["stored cold"].append(
                timed(read_cache_bulk, cache, n, None, cold_files=cache_files)
            )
            results["npy warm"].append(timed(read_npy, npy, n))
            results["cache warm"].append(timed(read_cache, cache, n))
            results["bulk warm"].append(timed(read_cache_bulk, cache, n))
            results["stored warm"].append(timed(read_cache_bulk, cache, n, None))
    med = {k: statistics.median(v) for k, v in results.items()}
    print(f"{n} views {W}x{H}: depth + confidence + normals, median of {args.repeats}")
    print(
        f"bytes: cache {cache_bytes / 2**20:.0f} MiB, npy {npy_bytes / 2**20:.0f} MiB, ratio {cache_bytes / npy_bytes:.3f} (target <= 0.55)"
    )
    for mode in ("cold", "warm"):
        base = med[f"npy {mode}"]
        print(
            f"{mode}: npy {base:.2f} s | cache prior[i] {med[f'cache {mode}']:.2f} s (ratio {med[f'cache {mode}'] / base:.2f}) "
            f"| prior.load() {med[f'bulk {mode}']:.2f} s (ratio {med[f'bulk {mode}'] / base:.2f}) "
            f"| prior.load(dtype=None) {med[f'stored {mode}']:.2f} s (ratio {med[f'stored {mode}'] / base:.2f}) (target <= 1.0)"
        )


if __name__ == "__main__":
    main()
