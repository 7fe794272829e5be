"""Trainers' read path: the cache against per-view .npy and CMGS-style .pt files, side by side.

A scene's depth (float32), confidence and normals is written three ways: as a
priorbake cache (depth float32, confidence and normals float16, one chunk per
view, Blosc + crc32c), as per-view float32 ``.npy`` files (what trainers read
today) and as per-view ``torch.save`` files of (1, H, W) float32 tensors
(ConfidenceMattersGS's ``_depth.pt`` / ``_conf.pt``; normals as (3, H, W)).
Then every view's three maps are loaded, each way, alternating, each load in
a fresh process (imports done before its clock starts; what it loaded kept
until the clock stops, as a trainer that loads a scene up front), with the
files dropped from the page cache before each cold pass
(``posix_fadvise(DONTNEED)`` on every file: a trainer starting on a scene it
has not read since the bake) and kept for the warm passes.

The maps are what a model writes: fields computed at the model's resolution
(518 on the short side) with smooth surfaces and depth edges, upsampled
bilinearly to the view's size, as the bake does; depth from disparity,
normals from that depth, confidence lower at edges. One view in seven is
smaller (1600x1064), so the cache holds NaN padding between views of
different sizes.

Targets: the cache loads at least as fast as the .npy and .pt files, cold
and warm (time ratio <= 1.0), at no more than 0.55 x their bytes.
``--sweep`` also compares codecs and decode threads (what chose the default).

    .venv/bin/python bench/bench_reader.py [--views 49] [--repeats 3] [--sweep]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

import priorbake  # noqa: E402
import priorbake.cache.store as store_module  # noqa: E402
from priorbake.cache.writer import CacheWriter  # noqa: E402
from priorbake.geometry.normals import normals_from_depth  # noqa: E402
from priorbake.scene.types import Scene, View  # noqa: E402

try:
    import torch
except ImportError:  # the .pt comparison and load(device=) need the torch extra
    torch = None

W, H = 1600, 1200
SMALL = (1600, 1064)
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


def size_of(i: int) -> tuple[int, int]:
    return SMALL if i % 7 == 3 else (W, H)


def model_maps(i: int, size: tuple[int, int], K: np.ndarray):
    """Depth, confidence, normals as a bake writes them for view ``i``."""
    w, h = size
    mh = 518
    mw = int(round(w * mh / h / 14)) * 14
    rng = np.random.default_rng(i)
    yy, xx = np.mgrid[0:mh, 0:mw].astype(np.float32)
    # disparity of a tilted ground plane and a few objects in front of it
    disp = 0.25 + 0.35 * yy / mh + 0.03 * np.sin(xx / 37 + i) * np.cos(yy / 29)
    edge = np.zeros((mh, mw), np.float32)
    for _ in range(4):
        cx, cy = rng.uniform(0.1, 0.9) * mw, rng.uniform(0.2, 0.9) * mh
        rx, ry = rng.uniform(30, 120), rng.uniform(30, 120)
        inside = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1
        near = rng.uniform(0.7, 1.2) + 0.1 * np.cos((xx - cx) / rx * 1.5)
        disp = np.where(inside, near, disp)
        edge = np.maximum(edge, np.abs(cv2.Laplacian(inside.astype(np.float32), cv2.CV_32F)))
    disp = disp + rng.normal(0, 2e-3, disp.shape).astype(np.float32)  # a network's fine noise
    logit = 2.0 - 6.0 * cv2.GaussianBlur(edge, (9, 9), 3) + 0.5 * np.sin(xx / 50)
    disp = cv2.resize(disp.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    logit = cv2.resize(logit.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    depth = (1.0 / (0.8 * disp + 0.05)).astype(np.float32)
    conf = 1.0 / (1.0 + np.exp(-logit))
    conf = ((conf - conf.min()) / (conf.max() - conf.min())).astype(np.float32)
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


def bench_scene(tmp: Path, n: int) -> Scene:
    views = []
    for i in range(n):
        w, h = size_of(i)
        K = np.array([[1400.0 * w / W, 0, w / 2], [0, 1400.0 * w / W, h / 2], [0, 0, 1]])
        img = tmp / "images" / f"{i:04d}.png"
        img.parent.mkdir(parents=True, exist_ok=True)
        img.write_bytes(b"0")
        cfw = np.hstack([np.eye(3), [[0.1 * i], [0], [0]]])
        views.append(View(name=img.name, image_path=img, size=(w, h), K=K, cam_from_world=cfw))
    return Scene(
        id="bench/reader", layout="colmap", root=tmp, image_dir=tmp / "images", views=views
    )


def write_cache(path: Path, scene: Scene, all_maps, compressors=None) -> None:
    # The sweep swaps the codec chain in every module that imported it from
    # the store, wherever the writers live now.
    original = store_module.compressors
    patched = [
        module
        for name, module in list(sys.modules.items())
        if name.startswith("priorbake.") and getattr(module, "compressors", None) is original
    ]
    if compressors is not None:
        for module in patched:
            module.compressors = compressors
    try:
        with CacheWriter(path, scene) as cw:
            pw = cw.prior("bench", ATTRS, has_confidence=True)
            for i, (depth, conf, normal) in enumerate(all_maps):
                pw.write_view(
                    i, depth=depth, confidence=conf, normal=normal, alignment=(1.0, 0.0, 0.0)
                )
            pw.finish()
            cw.finish()
    finally:
        for module in patched:
            module.compressors = original


def write_files(npy: Path, pt: Path | None, all_maps) -> None:
    npy.mkdir()
    if pt is not None:
        pt.mkdir()
    for i, (depth, conf, normal) in enumerate(all_maps):
        np.save(npy / f"{i:04d}_depth.npy", depth)
        np.save(npy / f"{i:04d}_conf.npy", conf)
        np.save(npy / f"{i:04d}_normal.npy", normal)
        if pt is not None:
            torch.save(torch.from_numpy(depth[None].copy()), pt / f"{i:04d}_depth.pt")
            torch.save(torch.from_numpy(conf[None].copy()), pt / f"{i:04d}_conf.pt")
            normal_chw = np.ascontiguousarray(normal.transpose(2, 0, 1))
            torch.save(torch.from_numpy(normal_chw), pt / f"{i:04d}_normal.pt")


_KEYS = ("depth", "conf", "normal")


# Every way keeps what it loaded until the timing ends, as a trainer that loads a
# scene up front does: dropping each map at once would let the allocator hand the
# same pages back to the next one, which no trainer gets.


def read_npy(npy: Path, n: int) -> list:
    return [np.load(npy / f"{i:04d}_{k}.npy") for i in range(n) for k in _KEYS]


def read_pt(pt: Path, n: int) -> list:
    return [torch.load(pt / f"{i:04d}_{k}.pt") for i in range(n) for k in _KEYS]


def read_views(cache: Path, n: int) -> list:
    prior = priorbake.open_cache(cache).prior("bench")
    out = []
    for i in range(n):
        view = prior[i]
        out += [view.depth, view.confidence, view.normal]
    return out


def read_load(cache: Path, n: int, threads=None, device=None) -> list:
    prior = priorbake.open_cache(cache).prior("bench")
    loaded = prior.load(("depth", "confidence", "normal"), threads=threads, device=device)
    return [a for key in loaded for a in loaded[key]]


def count(loaded: list) -> int:
    return sum(int(np.prod(a.shape)) for a in loaded)


def timed(fn, *args, cold_files=None) -> float:
    if cold_files is not None:
        evict(cold_files)
    started = time.perf_counter()
    loaded = fn(*args)
    seconds = time.perf_counter() - started
    del loaded
    return seconds


_CHILD = """
import json, sys, time
sys.path[:0] = [{root!r}, {bench!r}]
import bench_reader as br
from pathlib import Path
args = json.loads(sys.argv[1])
fn = getattr(br, args.pop(0))
args[0] = Path(args[0])
started = time.perf_counter()
loaded = fn(*args)
print(json.dumps({{"seconds": time.perf_counter() - started}}))
"""


def timed_fresh(fn, *args, cold_files=None) -> float:
    """``fn(*args)`` timed in a fresh process (imports done before the clock starts),
    as a trainer starting on a scene: no memory freed by an earlier load to reuse."""
    import json
    import subprocess

    if cold_files is not None:
        evict(cold_files)
    here = Path(__file__).resolve().parent
    code = _CHILD.format(root=str(here.parent), bench=str(here))
    payload = json.dumps([fn.__name__, str(args[0]), *args[1:]])
    out = subprocess.run(
        [sys.executable, "-c", code, payload], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])["seconds"]


def blosc_chain(
    cname: str,
    clevel: int,
    shuffle: str,
    normal_shuffle: str | None = None,
    normal_clevel: int | None = None,
):
    """Compressors for every map (``normal_shuffle``, ``normal_clevel``: others for the normals)."""
    from zarr.codecs import BloscCodec, Crc32cCodec

    def compressors(dtype: str, *, channels: int = 1) -> list:
        if dtype == "bool":
            return [BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle"), Crc32cCodec()]
        chosen = normal_shuffle if channels > 1 and normal_shuffle else shuffle
        level = normal_clevel if channels > 1 and normal_clevel is not None else clevel
        return [BloscCodec(cname=cname, clevel=level, shuffle=chosen), Crc32cCodec()]

    return compressors


_CANDIDATES = {
    "lz4 shuffle, normals noshuffle (the default)": ("lz4", 5, "shuffle", "noshuffle", None),
    "lz4 shuffle, normals stored (clevel 0)": ("lz4", 5, "shuffle", "noshuffle", 0),
    "lz4 shuffle": ("lz4", 5, "shuffle", None, None),
    "lz4 bitshuffle": ("lz4", 5, "bitshuffle", None, None),
    "zstd-1 shuffle": ("zstd", 1, "shuffle", None, None),
    "zstd-1 bitshuffle": ("zstd", 1, "bitshuffle", None, None),
    "blosclz shuffle": ("blosclz", 5, "shuffle", None, None),
}


def prior_bytes(cache: Path) -> int:
    return sum(os.path.getsize(f) for f in files_under(cache) if "/priors/bench/" in f)


def unaligned_view_bytes(tmp: Path, chain) -> float:
    """Bytes of an unaligned view's depth and normals (all NaN, as a bake writes a
    view it cannot align) with these codecs, of their raw size: the benchmark's
    maps are dense, and a codec that stores dense maps well may store these whole."""
    import zarr

    stored = raw = 0
    for name, dtype, shape in (("depth", "float32", (H, W)), ("normal", "float16", (H, W, 3))):
        folder = tmp / f"nan-{name}.zarr"
        shutil.rmtree(folder, ignore_errors=True)
        array = zarr.create_array(
            str(folder), shape=(1, *shape), chunks=(1, *shape), dtype=dtype, fill_value=np.nan,
            compressors=chain(dtype, channels=shape[-1] if len(shape) == 3 else 1),
            config={"write_empty_chunks": True},
        )  # fmt: skip
        array[0] = np.full(shape, np.nan, dtype)
        stored += sum(os.path.getsize(f) for f in files_under(folder / "c"))
        raw += array.nbytes
    return stored / raw


def sweep(tmp: Path, scene: Scene, all_maps, n: int, npy_bytes: int, repeats: int) -> None:
    print("codec sweep (each with crc32c; prior.load(), 4 threads; median of", repeats, "):")
    for label, (cname, clevel, shuffle, normal_shuffle, normal_clevel) in _CANDIDATES.items():
        path = tmp / f"sweep-{cname}-{shuffle}-{normal_shuffle}-{normal_clevel}.zarr"
        chain = blosc_chain(cname, clevel, shuffle, normal_shuffle, normal_clevel)
        write_cache(path, scene, all_maps, chain)
        os.sync()
        files = files_under(path)
        cold = [timed(read_load, path, n, 4, cold_files=files) for _ in range(repeats)]
        warm = [timed(read_load, path, n, 4) for _ in range(repeats)]
        print(
            f"  {label:44s} bytes {prior_bytes(path) / npy_bytes:.3f} x npy | cold "
            f"{statistics.median(cold):.2f} s | warm {statistics.median(warm):.2f} s | an "
            f"unaligned view's depth + normals {unaligned_view_bytes(tmp, chain):.3f} x raw"
        )
    print("decode threads (the default codec; prior.load(); median of", repeats, "):")
    path = tmp / "cache.zarr"
    files = files_under(path)
    for threads in (1, 2, 4, 8):
        cold = [timed(read_load, path, n, threads, cold_files=files) for _ in range(repeats)]
        warm = [timed(read_load, path, n, threads) for _ in range(repeats)]
        print(
            f"  {threads} threads: cold {statistics.median(cold):.2f} s | warm "
            f"{statistics.median(warm):.2f} s"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sweep", action="store_true", help="also compare codecs and threads")
    args = parser.parse_args()
    n = args.views
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        tmp = Path(tmp)
        scene = bench_scene(tmp, n)
        all_maps = [model_maps(i, v.size, v.K) for i, v in enumerate(scene.views)]
        cache, npy = tmp / "cache.zarr", tmp / "npy"
        pt = tmp / "pt" if torch is not None else None
        write_cache(cache, scene, all_maps)
        write_files(npy, pt, all_maps)
        os.sync()
        group = priorbake.open_cache(cache).prior("bench").group
        codecs = {k: group[k].metadata.codecs for k in ("depth", "confidence", "normal")}
        cache_files, npy_files = files_under(cache), files_under(npy)
        pt_files = files_under(pt) if pt is not None else []
        cache_bytes = prior_bytes(cache)
        npy_bytes = sum(os.path.getsize(f) for f in npy_files)
        pt_bytes = sum(os.path.getsize(f) for f in pt_files)
        assert count(read_views(cache, n)) == count(read_npy(npy, n)) == count(read_load(cache, n))
        ways = {
            "npy": (read_npy, (npy, n), npy_files),
            "prior.load()": (read_load, (cache, n), cache_files),
            "prior[i]": (read_views, (cache, n), cache_files),
        }
        if torch is not None:
            ways["pt"] = (read_pt, (pt, n), pt_files)
            ways["load(device='cpu')"] = (read_load, (cache, n, None, "cpu"), cache_files)
        results = {(way, mode): [] for way in ways for mode in ("cold", "warm")}
        for _ in range(args.repeats):
            for mode in ("cold", "warm"):
                for way, (fn, fargs, files) in ways.items():
                    cold = files if mode == "cold" else None
                    results[(way, mode)].append(timed_fresh(fn, *fargs, cold_files=cold))
        print(
            f"{n} views {W}x{H} (1 in 7 {SMALL[0]}x{SMALL[1]}): depth + confidence + normals, "
            f"median of {args.repeats}, {os.cpu_count()} cores"
        )
        print(
            "cache codecs: "
            + "; ".join(
                f"{k} "
                + " + ".join(type(c).__name__ for c in chain)
                + f" ({chain[1].cname.value} {chain[1].clevel} {chain[1].shuffle.value})"
                for k, chain in codecs.items()
            )
        )
        line = (
            f"bytes: cache {cache_bytes / 2**20:.0f} MiB, npy {npy_bytes / 2**20:.0f} MiB "
            f"(ratio {cache_bytes / npy_bytes:.3f})"
        )
        if pt_bytes:
            line += f", pt {pt_bytes / 2**20:.0f} MiB (ratio {cache_bytes / pt_bytes:.3f})"
        print(line + " (target <= 0.55)")
        med = {k: statistics.median(v) for k, v in results.items()}
        for mode in ("cold", "warm"):
            floors = [f for f in ("npy", "pt") if (f, mode) in med]
            parts = [f"{f} {med[(f, mode)]:.2f} s" for f in floors]
            for way in ways:
                if way in floors:
                    continue
                ratios = ", ".join(f"{med[(way, mode)] / med[(f, mode)]:.2f} x {f}" for f in floors)
                parts.append(f"{way} {med[(way, mode)]:.2f} s ({ratios})")
            print(f"{mode}: " + " | ".join(parts) + " (target <= 1.0)")
        if args.sweep:
            sweep(tmp, scene, all_maps, n, npy_bytes, args.repeats)


if __name__ == "__main__":
    main()
