"""`priorbake run --model vggt`: time against session.run, and peak memory against the view count.

1. Overhead. A compute-bound stand-in with the public VGGT export's contract
   (``input_images`` [S,3,518,518] -> depth, depth_conf, pose_enc and the
   export's other outputs; real 3x3 convolutions over every frame, so that the
   model dominates as VGGT does) bakes a COLMAP scene with ``--max-frames``
   windows: ``priorbake run --model vggt`` as a whole process (decode, pad,
   model, un-pad, sparse alignment, normals, confidence, zarr writes) against
   the floor, a plain script in its own process that opens the same ONNX file
   with onnxruntime and runs it once per pass on inputs of the same shapes,
   asking for the same outputs (bench/_process.py). They alternate; the medians
   of the per-pair wall and CPU ratios are printed. Target: <= 1.10.
2. Memory. The same bake with a cheap model (no convolutions, same outputs) of
   a 50-view and a 500-view scene with ``--max-frames 16``, each in its own
   process; peak RSS (VmHWM) is compared, in total and above the process's
   RSS once everything is imported. Target: the 500-view scene peaks at most
   1.3 x the 50-view one (the window, not the scene, sets the peak).

    .venv/bin/python bench/bench_vggt.py [--views 48] [--max-frames 16] [--size 64x48]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout

sys.path.insert(0, str(ROOT / "bench"))

from _process import alternate, env_with, floor_command, json_line, run_timed  # noqa: E402

from priorbake.models.onnx import providers_for  # noqa: E402
from priorbake.models.vggt.model import VGGTModel  # noqa: E402
from priorbake.scene import load_scene  # noqa: E402
from priorbake.scene.images import load_image  # noqa: E402
from tests.support.scenes import write_colmap_scene  # noqa: E402
from tests.support.vggt_builders import vggt_model  # noqa: E402


def overhead(
    tmp: Path,
    views: int,
    size: tuple[int, int],
    max_frames: int,
    layers: int,
    channels: int,
    pairs: int,
    device: str = "cpu",
) -> dict:
    write_colmap_scene(tmp / "scene", n_views=views, size=size, n_points=20 * views)
    weights = tmp / "vggt.onnx"
    vggt_model(weights, work_layers=layers, work_channels=channels)
    scene = load_scene(str(tmp / "scene"))
    model = VGGTModel.load(weights, "cpu", max_frames=max_frames)  # the plan and shapes only
    batches = model.plan(scene)
    shapes = []
    for b in batches:
        prepared = model.prepare(scene, b, {i: load_image(scene.views[i]) for i in b.run})
        shapes.append(list(prepared.tensor.shape))
    wanted = [model.roles["depth"], model.roles["depth_conf"]]
    if "pose_enc" in model.roles:
        wanted.append(model.roles["pose_enc"])
    cache = tmp / "cache"
    command = [
        sys.executable, "-m", "priorbake", "run", "--model", "vggt", "--weights", str(weights),
        "--scene", str(tmp / "scene"), "--cache-dir", str(cache), "--device", device,
        "--max-frames", str(max_frames),
    ]  # fmt: skip
    providers = providers_for(device)
    env = env_with(str(ROOT))
    res = alternate(
        pairs,
        measured=lambda: run_timed(command, env=env),
        floor=lambda: run_timed(
            floor_command(str(weights), model.roles["images"], shapes, wanted, providers=providers),
            env=env,
        ),
        before=lambda: shutil.rmtree(cache, ignore_errors=True),
    )
    alone = [json_line(f.stdout)["session_run_s"] for f in res["floor"]]
    res.update(views=views, passes=len(batches), per_pass_s=statistics.median(alone) / len(batches))
    return res


_CHILD = """
import json, sys
sys.path.insert(0, {root!r})
from pathlib import Path
from priorbake.bake.pipeline import bake
from priorbake.models.vggt.model import VGGTModel
from priorbake.scene import load_scene
import priorbake.cache.writer, priorbake.bake.align, zarr  # everything imported before the baseline

def rss_kib(key):
    return int([line for line in open("/proc/self/status") if line.startswith(key)][0].split()[1])

tmp = Path({tmp!r})
scene = load_scene(str(tmp / "scene{views}"))
model = VGGTModel.load(tmp / "cheap.onnx", "cpu", max_frames={max_frames})
base = rss_kib("VmRSS")
s = bake(scene, model, tmp / "c{views}.zarr")
# VmHWM is this process's own peak; ru_maxrss would include the parent's at fork.
print(json.dumps({{"views": {views}, "written": s.written, "base_kib": base, "peak_kib": rss_kib("VmHWM"),
                  "passes": len(model.plan(scene)),
                  "frames_per_pass": max(len(b.run) for b in model.plan(scene))}}))
"""


def peak_child(views: int, tmp: Path, max_frames: int) -> dict:
    code = _CHILD.format(root=str(ROOT), tmp=str(tmp), views=views, max_frames=max_frames)
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def memory(tmp: Path, small: int, large: int, size: tuple[int, int], max_frames: int) -> dict:
    vggt_model(tmp / "cheap.onnx")
    for n in (small, large):
        # The same sparse points for both: on this 120-degree arc nearly every view sees
        # nearly every point, so points growing with the views would grow the scene itself
        # (V x P observations), which is not what this measures.
        write_colmap_scene(tmp / f"scene{n}", n_views=n, size=size, n_points=400)
    a, b = peak_child(small, tmp, max_frames), peak_child(large, tmp, max_frames)
    return {
        "small": a,
        "large": b,
        "ratio": b["peak_kib"] / a["peak_kib"],
        "ratio_above_base": (b["peak_kib"] - b["base_kib"]) / max(1, a["peak_kib"] - a["base_kib"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=96)
    parser.add_argument("--max-frames", type=int, default=16)
    parser.add_argument("--size", default="64x48")
    # About 1.4 s a 16-frame pass here: real VGGT takes seconds a pass on a GPU and
    # minutes on this CPU. A bake also costs a fixed ~0.35 s (creating the store, the
    # first decode, writing the last pass), which --layers 2 --channels 4 (0.3 s passes) shows.
    parser.add_argument("--layers", type=int, default=4, help="stand-in convolutions per frame")
    parser.add_argument("--channels", type=int, default=24, help="stand-in hidden channels")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--small", type=int, default=50)
    parser.add_argument("--large", type=int, default=500)
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--skip-overhead", action="store_true")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    if not args.skip_overhead:
        with tempfile.TemporaryDirectory() as tmp:
            o = overhead(
                Path(tmp), args.views, size, args.max_frames, args.layers, args.channels, args.pairs
            )
        walls = ", ".join(f"{r:.3f}" for r in o["wall_ratios"])
        cpus = ", ".join(f"{r:.3f}" for r in o["cpu_ratios"])
        print(
            f"vggt bake / plain session-plus-runs script: {o['views']} views {size[0]}x{size[1]}, "
            f"{o['passes']} passes of <= {args.max_frames} frames "
            f"({o['per_pass_s'] * 1000:.0f} ms each alone), {args.pairs} alternating pairs: wall "
            f"median {o['wall_ratio']:.3f} ({walls}), CPU median {o['cpu_ratio']:.3f} ({cpus}) "
            f"(target <= 1.10)"
        )
    if args.skip_memory:
        return
    with tempfile.TemporaryDirectory() as tmp:
        m = memory(Path(tmp), args.small, args.large, size, args.max_frames)
    s, b = m["small"], m["large"]
    # Windows are balanced, so 50 views run in passes of 13 frames and 500 in passes of 16:
    # the pass's frame count, which sets the peak, differs; --small 48 compares equal passes.
    print(
        f"vggt bake peak RSS, --max-frames {args.max_frames}: {s['views']} views ({s['passes']} passes of "
        f"<= {s['frames_per_pass']} frames) "
        f"{s['peak_kib'] / 1024:.0f} MiB (+{(s['peak_kib'] - s['base_kib']) / 1024:.0f} over imports), "
        f"{b['views']} views ({b['passes']} passes of <= {b['frames_per_pass']} frames) {b['peak_kib'] / 1024:.0f} MiB "
        f"(+{(b['peak_kib'] - b['base_kib']) / 1024:.0f}), ratio {m['ratio']:.3f} "
        f"(above imports {m['ratio_above_base']:.3f}; target <= 1.3)"
    )


if __name__ == "__main__":
    main()
