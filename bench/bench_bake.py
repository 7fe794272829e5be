"""`priorbake run` of a monocular model, as a whole process, against a plain onnxruntime script.

1. Overhead. A compute-bound stand-in with the Depth-Anything V2 contract
   (dynamic input, short side 518; real 3x3 convolutions, 0.5-1 s a view
   here, so that the model dominates as it does with real weights) bakes a
   COLMAP scene of about 1 MP images with ``priorbake run`` in its own
   process. The floor is a plain script in its own process that opens the
   same ONNX file with onnxruntime and runs it once per view on inputs of the
   same shapes (bench/_process.py). They alternate; the medians of the
   per-pair wall and CPU ratios are printed. Target: <= 1.10.
   The model's own time inside the bake (the CLI's "s in the model") against
   the same runs alone (the floor script's time inside session.run): target
   <= 1.03. Two helper modes (PRIORBAKE_HELPERS): ``wait`` (the default on the
   CPU: the decode, post-process and store threads wait while a pass runs,
   priorbake/bake/gate.py) and ``overlap`` (they run beside it at nice +10).
2. CPU outside the model. The same scene with a trivial model (one affine
   map of a channel), as 8-bit JPEGs (as most captures are) and as 16-bit
   PNGs (whose decode alone is ~20 ms/MP). The headline is a view's CPU in an
   unprofiled bake in this process, every thread counted: (CPU of a bake of
   every view - CPU of a bake of the first 4) / the difference in views.
   Target: <= 40 ms per MP per view. Beside it, a per-step profile (cProfile
   with time.thread_time in the main, decode and writer threads; the profiler
   inflates small calls), and the whole-process CPU of ``priorbake run`` minus
   that of the floor script with the same trivial model (it also counts the
   fixed cost of imports and of opening the store).
3. Import time of ``load_model`` in a fresh process (``-X importtime``: the
   slowest top-level imports).
4. Memory: peak RSS of a 120-view and a 20-view bake (cheap model, 640x480),
   each in its own process. Target: <= 1.10 (memory does not grow with views).

    .venv/bin/python bench/bench_bake.py [--views 24] [--size 1152x864] [--pairs 3]
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import pstats
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout
sys.path.insert(0, str(ROOT / "bench"))

from _process import alternate, env_with, floor_command, json_line, run_timed  # noqa: E402

from priorbake.bake.pipeline import bake  # noqa: E402
from priorbake.models.onnx import providers_for  # noqa: E402
from priorbake.models.registry import load_model  # noqa: E402
from priorbake.scene import load_scene  # noqa: E402
from tests.support.onnx_builders import conv_standin, da2_model  # noqa: E402
from tests.support.scenes import write_colmap_scene  # noqa: E402


def input_shapes(scene_dir: Path, weights: Path) -> list[list[int]]:
    """The (1, 3, h, w) input the bake feeds each view, as the spec's size rule gives it."""
    scene = load_scene(str(scene_dir))
    model = load_model("depth-anything-v2", weights=weights)
    shapes = []
    for v in scene.views:
        w, h = model.input_plan(v.size).net_size
        shapes.append([1, 3, h, w])
    return shapes


def bake_command(scene: Path, weights: Path, cache: Path, device: str = "cpu") -> list[str]:
    return [
        sys.executable,
        "-m",
        "priorbake",
        "run",
        "--model",
        "depth-anything-v2",
        "--weights",
        str(weights),
        "--scene",
        str(scene),
        "--cache-dir",
        str(cache),
        "--device",
        device,
    ]


def in_model_seconds(stdout: str) -> float:
    import re

    found = re.search(r"([0-9.]+) s in the model", stdout)
    if not found:
        raise ValueError(f"no 's in the model' in the bake's output:\n{stdout}")
    return float(found.group(1))


def overhead(
    tmp: Path, scene: Path, weights: Path, pairs: int, modes: list[str], device: str = "cpu"
) -> dict:
    """Per helper mode (``wait``: helpers wait while a pass runs, the default on the CPU;
    ``overlap``: they run beside it at nice +10): the bake against the floor, interleaved,
    both on ``device``'s execution providers."""
    shapes = input_shapes(scene, weights)
    cache = tmp / "cache"
    providers = providers_for(device)

    def bake_with(mode: str):
        env = env_with(str(ROOT))
        env["PRIORBAKE_HELPERS"] = mode
        return lambda: run_timed(bake_command(scene, weights, cache, device), env=env)

    results = alternate(
        pairs,
        measured={mode: bake_with(mode) for mode in modes},
        floor=lambda: run_timed(
            floor_command(str(weights), "image", shapes, providers=providers),
            env=env_with(str(ROOT)),
        ),
        before=lambda: shutil.rmtree(cache, ignore_errors=True),
    )
    for res in results.values():
        inside = [in_model_seconds(m.stdout) for m in res["measured"]]
        alone = [json_line(f.stdout)["session_run_s"] for f in res["floor"]]
        res["model_ratios"] = [a / b for a, b in zip(inside, alone, strict=True)]
        res["per_view_s"] = [b / len(shapes) for b in alone]
        res["shape"] = shapes[0]
    return results


# --------------------------------------------------------------------------- CPU profile

#: step -> the functions whose inclusive CPU it is, (file suffix, function name)
_STEPS = {
    "decode (imdecode, to float)": [("scene/images.py", "load_image")],
    "pre-process (resize to 518, normalise)": [("models/preprocess.py", "make_tensor")],
    "session.run (main thread only)": [("models/onnx.py", "run")],
    "output to view size": [("models/preprocess.py", "crop_to_view")],
    "checks (NaN, Inf)": [("bake/align.py", "check_prediction")],
    "fit (sparse alignment)": [("bake/align.py", "align_to_sparse")],
    "confidence": [("geometry/confidence.py", "normalize_confidence")],
    "normals": [
        ("geometry/normals.py", "normals_from_depth"),
        ("geometry/normals.py", "orient_normals"),
    ],
    "cast + encode + crc32c + write chunks": [("cache/prior_writer.py", "write_view")],
}


_BLOCKING = (
    "'get' of '_queue",
    "'poll' of 'select",
    "'acquire' of '_thread",
    "sleep",
    "'join'",
    "'wait'",
    "onnxruntime_pybind11_state.run",
)


def _inclusive(stats: pstats.Stats, suffix: str, name: str) -> float:
    total = 0.0
    for (file, _, func), (_, _, _, ct, _) in stats.stats.items():
        if func == name and file.replace("\\", "/").endswith(suffix):
            total += ct
    return total


def profile_bake(scene_dir: Path, weights: Path, cache: Path) -> dict:
    """Bake in this process with every Python thread profiled on its own CPU clock."""
    profiles: list[cProfile.Profile] = []
    lock = threading.Lock()

    def start_thread_profile(*_):
        sys.setprofile(None)
        p = cProfile.Profile(time.thread_time)
        with lock:
            profiles.append(p)
        p.enable()

    scene = load_scene(str(scene_dir))
    model = load_model("depth-anything-v2", weights=weights, device="cpu")
    threading.setprofile(start_thread_profile)
    main = cProfile.Profile(time.thread_time)
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    main.enable()
    try:
        summary = bake(scene, model, cache)
    finally:
        main.disable()
        threading.setprofile(None)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    stats = pstats.Stats(main)
    for p in profiles:
        stats.add(p)
    steps = {k: sum(_inclusive(stats, s, f) for s, f in fs) for k, fs in _STEPS.items()}
    chunk_writes = _inclusive(stats, "cache/store.py", "write")
    # _replace: the checksum, and the file's open, write, close and rename
    files = _inclusive(stats, "cache/store.py", "_replace")
    steps["  of which Blosc encode"] = chunk_writes - files
    steps["  of which crc32c + files (open, write, rename)"] = files
    # Blocking calls (queue waits, the event loop's poll) are not work; with a
    # CPU clock they should be ~0 but the profiler's own bookkeeping is not.
    profiled = sum(
        tt
        for (_, _, func), (_, _, tt, _, _) in stats.stats.items()
        if not any(b in func for b in _BLOCKING)
    )
    return {
        "summary": summary,
        "steps": steps,
        "profiled_s": profiled,
        "cpu_s": cpu,
        "wall_s": wall,
        "views": len(scene.views),
        "mp": scene.views[0].size[0] * scene.views[0].size[1] / 1e6,
    }


def _marginal_cpu(scene_dir: Path, weights: Path, cache: Path, rounds: int) -> list[float]:
    """CPU seconds a view adds to a bake in this process, unprofiled: (CPU of a bake of
    every view - CPU of a bake of the first 4) / the difference in views, per round."""
    scene = load_scene(str(scene_dir))
    few = replace(scene, views=scene.views[:4])
    model = load_model("depth-anything-v2", weights=weights, device="cpu")
    per_view = []
    for k in range(rounds + 1):  # the first round warms the caches and is dropped
        cpu = {}
        for which in (("all", scene), ("few", few))[:: 1 if k % 2 else -1]:
            shutil.rmtree(cache, ignore_errors=True)
            c0 = time.process_time()
            bake(which[1], model, cache / "x.zarr")
            cpu[which[0]] = time.process_time() - c0
        if k:
            per_view.append((cpu["all"] - cpu["few"]) / (len(scene.views) - len(few.views)))
    return per_view


def _serial_view_cpu(scene_dir: Path, weights: Path, cache: Path, rounds: int) -> list[dict]:
    """A view's work done one step after another in one (non-main) thread, as the
    bake's helpers do it for the view, without them contending with each other:
    per round, the median over the views of each step's thread CPU in seconds."""
    from priorbake.bake.align import align_pass, check_prediction, finish_view
    from priorbake.bake.pipeline import _load, prior_attrs
    from priorbake.cache.writer import CacheWriter
    from priorbake.models.base import Batch

    scene = load_scene(str(scene_dir))
    model = load_model("depth-anything-v2", weights=weights, device="cpu")
    views = scene.views
    rounds_out: list[dict] = []

    def work() -> None:
        for k in range(rounds + 1):  # the first round warms the caches and is dropped
            shutil.rmtree(cache, ignore_errors=True)
            steps: dict[str, list[float]] = {}

            @contextlib.contextmanager
            def step(name: str, into: dict = steps):
                t0 = time.thread_time()
                yield
                into.setdefault(name, []).append(time.thread_time() - t0)

            with CacheWriter(cache / "x.zarr", scene, scene_attrs={}) as writer:
                prior = writer.prior("p", prior_attrs(model), has_depth=True, has_confidence=False)
                for i, view in enumerate(views):
                    batch = Batch(run=[i], write=[i])
                    with step("decode"):
                        images = {i: _load(view, view.size)}
                    with step("pre-process"):
                        prepared = model.prepare(scene, batch, images)
                    with step("session.run"):
                        result = model.run(scene, batch, prepared)
                    with step("output to view"):
                        result = model.finish(scene, batch, result)
                    offered = align_pass(views, batch, result, model.depth_kind, {i: None}, "view")
                    pred = result.predictions[i]
                    with step("checks"):
                        check_prediction(pred, view.size, False)
                    with step("align + normals"):
                        out = finish_view(view, pred, model.depth_kind, None, offered)
                    with step("write (cast, encode, crc32c, files, state)"):
                        prior.write_view(
                            i,
                            depth=out.depth,
                            depth_model=out.depth_model,
                            normal=out.normal,
                            alignment=out.alignment.as_array(),
                            alignment_method=out.alignment.code,
                            state={
                                "method": out.method,
                                "normal_source": "depth",
                                "image_sha256": np.zeros(32, np.uint8),
                                "unaligned_reason": out.alignment.reason or "",
                            },
                        )
            if k:
                rounds_out.append({name: statistics.median(v) for name, v in steps.items()})

    # Blosc runs single-threaded outside the main thread, as in the bake's store thread;
    # OpenCV without its pool, as in a bake (priorbake/bake/gate.py).
    from priorbake.bake.gate import opencv_in_callers

    with opencv_in_callers():
        thread = threading.Thread(target=work)
        thread.start()
        thread.join()
    return rounds_out


def cpu_outside(tmp: Path, scene: Path, pairs: int) -> dict:
    # The images encode inverse depth and the trivial model maps it back to a
    # disparity, so every view's sparse fit is accepted and every step (fit,
    # normals from the aligned depth, all arrays) runs as with a real model.
    trivial = tmp / "trivial.onnx"
    da2_model(trivial, scale=2.0, offset=0.3)
    marginal = _marginal_cpu(scene, trivial, tmp / f"marginal-{scene.name}", pairs)
    serial = _serial_view_cpu(scene, trivial, tmp / f"serial-{scene.name}", pairs)
    shapes = input_shapes(scene, trivial)
    cache = tmp / f"cache-trivial-{scene.name}"
    env = env_with(str(ROOT))
    res = alternate(
        pairs,
        measured=lambda: run_timed(bake_command(scene, trivial, cache), env=env),
        floor=lambda: run_timed(floor_command(str(trivial), "image", shapes), env=env),
        before=lambda: shutil.rmtree(cache, ignore_errors=True),
    )
    res["marginal"] = marginal
    res["serial"] = serial
    return res


def print_cpu_outside(c: dict, what: str) -> None:
    p = c["profile"]
    per = 1000.0 / p["views"]
    print(
        f"CPU outside the model, trivial model, {p['views']} views of {p['mp']:.2f} MP ({what}), "
        f"alignment {p['summary'].methods}:"
    )
    marginal = [m * 1000 for m in c["marginal"]]
    print(
        f"  a view's CPU in a bake, unprofiled (bake of every view - bake of 4, all threads): "
        f"median {statistics.median(marginal) / p['mp']:.1f} ms/MP (rounds "
        f"{_span([m / p['mp'] for m in marginal], '{:.1f}')}) (target <= 40)"
    )
    serial = c["serial"]
    totals = [sum(r.values()) * 1000 for r in serial]
    best = min(range(len(serial)), key=lambda k: totals[k])
    print(
        f"  a view's work, step after step in one thread (median over the views; rounds "
        f"{_span([t / p['mp'] for t in totals], '{:.1f}')} ms/MP, median "
        f"{statistics.median(totals) / p['mp']:.1f}, target <= 40); the quietest round: "
        + ", ".join(f"{step} {sec * 1000:.1f}" for step, sec in serial[best].items())
    )
    print("  profile (cProfile on each thread's CPU clock; the profiler adds its own cost):")
    outside = 0.0
    for step, seconds in p["steps"].items():
        print(f"    {step:42s} {seconds * per:7.1f} ms/view {seconds * per / p['mp']:7.1f} ms/MP")
        if not step.startswith(" ") and not step.startswith("session.run"):
            outside += seconds
    rest = p["profiled_s"] - outside
    print(f"    {'everything else (store, attrs, threads)':42s} {rest * per:7.1f} ms/view")
    extra = [
        (m.cpu_s - f.cpu_s) * 1000 / p["views"]
        for m, f in zip(c["measured"], c["floor"], strict=True)
    ]
    print(
        f"  whole process, `priorbake run` CPU - plain script CPU: {_span(extra, '{:.0f}')} "
        f"ms/view = {_span([e / p['mp'] for e in extra], '{:.0f}')} ms/MP (with imports and "
        f"store creation, {p['views']} views)"
    )


# --------------------------------------------------------------------------- imports

_IMPORT_SCRIPT = """
import json, sys, time
t0 = time.perf_counter()
from priorbake.models.registry import load_model
model = load_model("depth-anything-v2", weights=sys.argv[1], device="cpu")
t1 = time.perf_counter()
print(json.dumps({"load_model_s": t1 - t0, "heavy": sorted(
    m for m in ("zarr", "pycolmap", "rich", "jsonschema", "cv2", "onnx", "click", "scipy")
    if m in sys.modules)}))
"""


def import_time(weights: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", _IMPORT_SCRIPT, str(weights)],
        capture_output=True,
        text=True,
        check=True,
        env=env_with(str(ROOT)),
    )
    top: dict[str, int] = {}
    for line in out.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        parts = line.split("|")
        try:
            cumulative = int(parts[1])
        except ValueError:
            continue
        name = parts[2].rstrip()
        if not name.startswith("  ") and name.strip():  # a top-level import
            root = name.strip().split(".")[0]
            top[root] = top.get(root, 0) + cumulative
    result = json_line(out.stdout)
    result["top"] = sorted(top.items(), key=lambda kv: -kv[1])[:8]
    return result


# --------------------------------------------------------------------------- memory

_MEMORY_CHILD = """
import json, sys
sys.path.insert(0, {root!r})
from pathlib import Path
from priorbake.bake.pipeline import bake
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
tmp = Path({tmp!r})
scene = load_scene(str(tmp / "scene{views}"))
s = bake(scene, load_model("depth-anything-v2", weights=tmp / "da2.onnx"), tmp / "c{views}.zarr")
# VmHWM is this process's own peak; ru_maxrss would include the parent's at fork.
hwm = [line for line in open("/proc/self/status") if line.startswith("VmHWM")][0]
print(json.dumps({{"views": {views}, "written": s.written, "peak_kib": int(hwm.split()[1])}}))
"""


def memory(tmp: Path, small: int, large: int) -> dict:
    da2_model(tmp / "da2.onnx")
    peaks = []
    for n in (small, large):
        write_colmap_scene(tmp / f"scene{n}", n_views=n, size=(640, 480), n_points=200)
        code = _MEMORY_CHILD.format(root=str(ROOT), tmp=str(tmp), views=n)
        out = subprocess.run(
            [sys.executable, "-c", code], check=True, capture_output=True, text=True
        )
        peaks.append(json_line(out.stdout))
    return {
        "small": peaks[0],
        "large": peaks[1],
        "ratio": peaks[1]["peak_kib"] / peaks[0]["peak_kib"],
    }


def _span(values, fmt="{:.3f}") -> str:
    lo, hi = min(values), max(values)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)}-{fmt.format(hi)}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--size", default="1152x864")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--channels", type=int, default=64, help="stand-in hidden channels")
    parser.add_argument("--layers", type=int, default=10, help="stand-in convolutions")
    parser.add_argument(
        "--helpers",
        default="wait,overlap",
        help="helper modes to compare (PRIORBAKE_HELPERS: wait while a pass runs, or overlap it)",
    )
    parser.add_argument("--small", type=int, default=20)
    parser.add_argument("--large", type=int, default=120)
    parser.add_argument("--skip", default="", help="comma list of: overhead,cpu,imports,memory")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    modes = args.helpers.split(",")
    size = tuple(int(v) for v in args.size.split("x"))
    mp = size[0] * size[1] / 1e6
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = tmp / "scene"
        t0 = time.perf_counter()
        write_colmap_scene(scene, n_views=args.views, size=size, n_points=400)
        print(
            f"scene: {args.views} views {size[0]}x{size[1]} ({mp:.2f} MP), written in "
            f"{time.perf_counter() - t0:.1f} s"
        )
        if "overhead" not in skip:
            weights = tmp / "standin.onnx"
            conv_standin(weights, width=args.channels, layers=args.layers)
            results = overhead(tmp, scene, weights, args.pairs, modes)
            for mode, o in results.items():
                walls = [m.wall_s for m in o["measured"]]
                floors = [f.wall_s for f in o["floor"]]
                print(
                    f"bake (helpers: {mode}) / plain session-plus-runs script, "
                    f"{o['shape']} input, {_span(o['per_view_s'], '{:.2f}')} s a view alone, "
                    f"{args.pairs} rounds:\n"
                    f"  wall {_span(walls, '{:.1f}')} s vs {_span(floors, '{:.1f}')} s: ratio median "
                    f"{o['wall_ratio']:.3f} (pairs {_span(o['wall_ratios'])}) (target <= 1.10)\n"
                    f"  CPU ratio median {o['cpu_ratio']:.3f} (pairs {_span(o['cpu_ratios'])})\n"
                    f"  model's time inside the bake / the same runs alone: median "
                    f"{statistics.median(o['model_ratios']):.3f} "
                    f"(pairs {_span(o['model_ratios'])}) (target <= 1.03)"
                )
        if "cpu" not in skip:
            # JPEG as most captures are (COLMAP, Tanks and Temples), and 16-bit PNG,
            # whose decode alone costs ~20 ms/MP.
            measured = {}
            for fmt in ("jpg", "png"):
                aligned_scene = tmp / f"scene-inverse-depth-{fmt}"
                write_colmap_scene(
                    aligned_scene,
                    n_views=args.views,
                    size=size,
                    n_points=400,
                    image_mode="inverse_depth",
                    image_format=fmt,
                )
                measured[fmt] = cpu_outside(tmp, aligned_scene, args.pairs)
            # The profiled bakes last: a thread one starts that outlives it (zarr's
            # event loop) stays profiled, which put 10-15 ms a view on later bakes.
            trivial = tmp / "trivial.onnx"
            for fmt, what in (("jpg", "8-bit JPEGs"), ("png", "16-bit PNGs")):
                aligned_scene = tmp / f"scene-inverse-depth-{fmt}"
                measured[fmt]["profile"] = profile_bake(
                    aligned_scene, trivial, tmp / f"profiled-{fmt}"
                )
                print_cpu_outside(measured[fmt], what)
        if "imports" not in skip:
            trivial = tmp / "trivial.onnx"
            da2_model(trivial)
            runs = [import_time(trivial) for _ in range(3)]
            print(
                f"load_model in a fresh process: {_span([r['load_model_s'] for r in runs], '{:.2f}')} s; "
                f"heavy modules loaded: {', '.join(runs[0]['heavy']) or 'none'}; slowest imports: "
                + ", ".join(f"{k} {v / 1000:.0f} ms" for k, v in runs[0]["top"][:6])
            )
    if "memory" not in skip:
        with tempfile.TemporaryDirectory() as tmp:
            m = memory(Path(tmp), args.small, args.large)
        print(
            f"bake peak RSS: {m['small']['views']} views {m['small']['peak_kib'] / 1024:.0f} MiB, "
            f"{m['large']['views']} views {m['large']['peak_kib'] / 1024:.0f} MiB, ratio "
            f"{m['ratio']:.3f} (target <= 1.10: memory does not grow with the number of views)"
        )


if __name__ == "__main__":
    main()
