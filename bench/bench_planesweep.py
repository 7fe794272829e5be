"""Plane sweep's time per view against the floor of its own work.

The floor is one ``cv2.warpPerspective`` of a grey neighbour image per plane
and neighbour, at the working size, with the same homographies: no sweep can
do less at full resolution. Both are timed side by side in one run on the
demo scene. The floor is the same whichever sweep is timed: the default
coarse-to-fine sweep warps every plane at half the working size and only a
band of planes per pixel at the full size (see the model's ``levels``
option), ``--single-level`` times every plane at the full size.

    .venv/bin/python bench/bench_planesweep.py [--views 4] [--repeat 5] [--single-level]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from priorbake.geometry.resample import scale_intrinsics  # noqa: E402
from priorbake.models.planesweep.cost import _Warper  # noqa: E402
from priorbake.models.planesweep.model import PlaneSweepModel, _grey, plane_homographies  # noqa: E402
from priorbake.scene.colmap import load_colmap  # noqa: E402
from priorbake.scene.images import load_image  # noqa: E402
from priorbake.scene.synthetic import generate_scene  # noqa: E402


def _floor(
    model: PlaneSweepModel, scene, ref: int, sources: list[int], images, safe: bool = False
) -> float:
    view = scene.views[ref]
    size = model._work_size(view)
    near, far = model.view_depth_range(scene, ref)
    depths = 1.0 / np.linspace(1.0 / near, 1.0 / far, model.num_planes)
    K_ref = scale_intrinsics(view.K, view.size, size)
    prepared = []
    for j in sources:
        g = _grey(images[j].rgb, model._work_size(scene.views[j]))
        K_src = scale_intrinsics(scene.views[j].K, scene.views[j].size, (g.shape[1], g.shape[0]))
        prepared.append(
            (
                g,
                plane_homographies(
                    K_ref, view.cam_from_world, K_src, scene.views[j].cam_from_world, depths
                ),
            )
        )
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    out = np.empty((size[1], size[0]), np.float32)
    warpers = [_Warper(size, (g.shape[1], g.shape[0])) for g, _ in prepared]
    start = time.perf_counter()
    for d in range(model.num_planes):
        for (g, Hs), warper in zip(prepared, warpers, strict=True):
            if safe:
                # what the sweep does instead (never a homography to warpPerspective)
                warper.homography(g, Hs[d], out)
            else:
                cv2.warpPerspective(
                    g, Hs[d], size, dst=out, flags=flags, borderMode=cv2.BORDER_CONSTANT
                )
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=4, help="reference views timed")
    parser.add_argument("--repeat", type=int, default=5, help="runs per view (min and median)")
    parser.add_argument("--size", type=int, nargs=2, default=(320, 240))
    parser.add_argument("--planes", type=int, default=64)
    parser.add_argument("--neighbours", type=int, default=4)
    parser.add_argument(
        "--single-level", action="store_true", help="time the sweep without its coarse level"
    )
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = generate_scene(Path(tmp) / "scene", n_views=24, size=tuple(args.size))
        scene = load_colmap(root, scene_id="bench/synthetic")
        model = PlaneSweepModel(
            num_planes=args.planes,
            neighbours=args.neighbours,
            coarse_to_fine=not args.single_level,
        )
        batches = model.plan(scene)[: args.views]
        images = {i: load_image(scene.views[i]) for b in batches for i in b.run}
        # per view, every repeat of both, interleaved so that load on the
        # machine falls on both alike
        sweep_t, floor_t, safe_t = [], [], []
        for batch in batches:
            ref, sources = batch.write[0], [j for j in batch.run if j != batch.write[0]]
            runs_sweep, runs_floor, runs_safe = [], [], []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                model.run(scene, batch, {i: images[i] for i in batch.run})
                runs_sweep.append(time.perf_counter() - t0)
                runs_floor.append(_floor(model, scene, ref, sources, images))
                runs_safe.append(_floor(model, scene, ref, sources, images, safe=True))
            sweep_t.append(runs_sweep)
            floor_t.append(runs_floor)
            safe_t.append(runs_safe)
    sweep_t, floor_t, safe_t = np.array(sweep_t), np.array(floor_t), np.array(safe_t)
    safe_min = float(safe_t.min(axis=1).mean())
    sweep_min, floor_min = float(sweep_t.min(axis=1).mean()), float(floor_t.min(axis=1).mean())
    sweep_med = float(np.median(sweep_t, axis=1).mean())
    floor_med = float(np.median(floor_t, axis=1).mean())
    print(
        f"planesweep {args.size[0]}x{args.size[1]}, {args.planes} planes x {args.neighbours} neighbours, "
        f"cv2 threads {cv2.getNumThreads()}, {args.views} views x {args.repeat} repeats"
    )
    print(f"  sweep: {model.options()['levels']}")
    print(f"  sweep per view      min {sweep_min * 1e3:7.1f} ms  median {sweep_med * 1e3:7.1f} ms")
    print(
        f"  warp floor per view min {floor_min * 1e3:7.1f} ms  median {floor_med * 1e3:7.1f} ms"
        f"  ({args.planes * args.neighbours} warps)"
    )
    print(
        f"  ratio               min {sweep_min / floor_min:7.2f} x   median {sweep_med / floor_med:7.2f} x"
        "  (target <= 3)"
    )
    print(
        f"  safe-warp floor     min {safe_min * 1e3:7.1f} ms  ({safe_min / floor_min:.2f} x the "
        f"warpPerspective floor); sweep / safe-warp floor {sweep_min / safe_min:.2f} x"
    )


if __name__ == "__main__":
    main()
