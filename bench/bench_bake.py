"""`priorbake run` against the time spent inside session.run, and its peak memory.

1. Overhead: a compute-bound stand-in with the Depth-Anything V2 contract
   (dynamic input, long side 518; a few real 3x3 convolutions, so that the
   model dominates as it does with real weights) bakes a COLMAP scene of
   640x480 images. Wall time of the whole bake (decode, model, alignment,
   normals, zarr writes) is compared with the seconds inside session.run of
   the same bake. Target: <= 1.10.
2. Memory: the same bake, with a cheap model, of a 20-view and a 120-view
   scene, each in its own process; peak RSS is compared. Target: the larger
   scene peaks at most 1.10 x the smaller (memory does not grow with views).

    .venv/bin/python bench/bench_bake.py [--views 16]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout

from tests.onnx_builders import conv_standin, da2_model  # noqa: E402
from tests.scenes import write_colmap_scene  # noqa: E402

from priorbake.bake.pipeline import bake  # noqa: E402
from priorbake.models.registry import load_model  # noqa: E402
from priorbake.scene import load_scene  # noqa: E402


def overhead(tmp: Path, views: int) -> dict:
    write_colmap_scene(tmp / "scene", n_views=views, size=(640, 480), n_points=300)
    weights = tmp / "standin.onnx"
    conv_standin(weights)
    scene = load_scene(str(tmp / "scene"))
    model = load_model("depth-anything-v2", weights=weights)
    started = time.perf_counter()
    summary = bake(scene, model, tmp / "cache.zarr")
    wall = time.perf_counter() - started
    return {
        "views": views,
        "wall_s": wall,
        "session_run_s": summary.seconds_in_model,
        "ratio": wall / summary.seconds_in_model,
    }


def peak_child(views: int, tmp: Path) -> dict:
    code = f"""
import json, sys
sys.path.insert(0, {str(ROOT)!r})
from pathlib import Path
from priorbake.bake.pipeline import bake
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
tmp = Path({str(tmp)!r})
scene = load_scene(str(tmp / "scene{views}"))
s = bake(scene, load_model("depth-anything-v2", weights=tmp / "da2.onnx"), tmp / "c{views}.zarr")
# VmHWM is this process's own peak; ru_maxrss would include the parent's at fork.
hwm = [line for line in open("/proc/self/status") if line.startswith("VmHWM")][0]
print(json.dumps({{"views": {views}, "written": s.written, "peak_kib": int(hwm.split()[1])}}))
"""
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def memory(tmp: Path, small: int, large: int) -> dict:
    da2_model(tmp / "da2.onnx")
    for n in (small, large):
        write_colmap_scene(tmp / f"scene{n}", n_views=n, size=(640, 480), n_points=200)
    a, b = peak_child(small, tmp), peak_child(large, tmp)
    return {"small": a, "large": b, "ratio": b["peak_kib"] / a["peak_kib"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--small", type=int, default=20)
    parser.add_argument("--large", type=int, default=120)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        o = overhead(Path(tmp) / "o", args.views)
    print(
        f"bake overhead: {o['views']} views 640x480, wall {o['wall_s']:.2f} s, inside session.run "
        f"{o['session_run_s']:.2f} s, ratio {o['ratio']:.3f} (target <= 1.10)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "m").mkdir()
        m = memory(Path(tmp) / "m", args.small, args.large)
    print(
        f"bake peak RSS: {m['small']['views']} views {m['small']['peak_kib'] / 1024:.0f} MiB, "
        f"{m['large']['views']} views {m['large']['peak_kib'] / 1024:.0f} MiB, ratio {m['ratio']:.3f} "
        f"(target <= 1.10: memory does not grow with the number of views)"
    )


if __name__ == "__main__":
    main()
