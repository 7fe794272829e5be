"""Large scenes: window planning of 50,000 cameras, and a bake's memory against its view count.

    .venv/bin/python bench/bench_planning.py [--cameras 50000] [--max-frames 32] [--context 4]

1. Planning. A synthetic capture of --cameras cameras (a long, wandering
   trajectory of forward-looking cameras with jitter, as a walk through a
   building gives), planned into VGGT windows (plan_windows) with
   --context views. Measured in a fresh process each: wall time and peak
   memory (the process's peak RSS, and tracemalloc's peak of traced
   allocations, numpy included). Targets: at most 60 s and 500 MB.
   Side by side at --compare cameras: the same plan with the former V x V
   planning (a neighbour order of every view for every view), whose memory
   is what made 5,000 views cost about 1 GB.
2. A bake's peak memory for 5,000 views against 500 (target: at most 1.3 x).
   Each bake runs in a fresh process, with a trivial model (depth 1 at the
   view's size, no ONNX: the pipeline's own memory is what is measured) on
   16 x 12 PNG images, into a real store.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from priorbake.geometry.cameras import camera_centers, look_at  # noqa: E402


def trajectory(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3, 4) cameras along a random walk (0.1 units a step), looking ahead, with jitter."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 0.05, n))
    steps = 0.1 * np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], axis=1)
    centres = np.cumsum(steps, axis=0) + rng.normal(0, 0.02, (n, 3))
    centres[:, 2] = 1.5
    ahead = centres + np.stack([np.cos(heading), np.sin(heading), rng.normal(0, 0.1, n)], axis=1)
    return np.stack([look_at(c, t) for c, t in zip(centres, ahead, strict=True)])


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _old_plan(cams, max_frames, context, names):
    """The former planning: a full V x V neighbour rank, kept here for the comparison."""
    from priorbake.models.base import Batch
    from priorbake.models.vggt.windows import _balanced_sizes, _canonical_order

    n = cams.shape[0]
    canon = _canonical_order(n, names)
    context = min(context, max_frames - 1)
    per_window = max_frames - context
    cams_c = cams[canon]
    centres = camera_centers(cams_c)
    dist = np.linalg.norm(centres[:, None, :] - centres[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    baseline = float(np.median(dist.min(axis=1)))
    axes = cams_c[:, 2, :3] / np.linalg.norm(cams_c[:, 2, :3], axis=1, keepdims=True)
    score = dist / baseline + 2.0 * (1.0 - np.clip(axes @ axes.T, -1.0, 1.0))
    np.fill_diagonal(score, np.inf)
    order = np.lexsort((np.broadcast_to(np.arange(n), score.shape), score), axis=1)[:, : n - 1]
    rank = np.zeros((n, n), dtype=np.int64)
    rank[np.arange(n)[:, None], order] = np.arange(1, n)[None, :]
    unassigned = np.ones(n, dtype=bool)
    batches = []
    for size in _balanced_sizes(n, per_window):
        remaining = np.flatnonzero(unassigned)
        spread = np.linalg.norm(centres[remaining] - centres[remaining].mean(axis=0), axis=1)
        seed = int(remaining[int(np.argmax(spread))])
        members = np.concatenate([[seed], order[seed][unassigned[order[seed]]][: size - 1]])
        unassigned[members] = False
        extra = np.zeros(0, dtype=np.int64)
        if context:
            outside = np.setdiff1d(np.arange(n), members)
            closeness = rank[members][:, outside].min(axis=0)
            extra = outside[np.lexsort((outside, closeness))][:context]
        run = np.sort(np.concatenate([members, extra]))
        batches.append(
            Batch(run=[int(canon[k]) for k in run], write=[int(canon[k]) for k in np.sort(members)])
        )
    return batches


def child_plan(n: int, max_frames: int, context: int, old: bool) -> dict:
    import scipy.spatial  # noqa: F401 - imported before the clock starts, as in a bake

    from priorbake.models.vggt.windows import plan_windows

    cams = trajectory(n)
    names = [f"{i:06d}.png" for i in range(n)]
    tracemalloc.start()
    started = time.perf_counter()
    plan = (_old_plan if old else plan_windows)(cams, max_frames, context, names)
    seconds = time.perf_counter() - started
    traced = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    written = sorted(i for b in plan for i in b.write)
    assert written == list(range(n)), "every view written once"
    return {
        "seconds": seconds,
        "traced_mb": traced,
        "rss_mb": _peak_rss_mb(),
        "passes": len(plan),
        "digest": hash(tuple(tuple(b.run) for b in plan)),
    }


def child_bake(n: int, folder: str) -> dict:
    from priorbake.bake.pipeline import bake
    from priorbake.models.base import BatchResult, PriorModel, ViewPrediction
    from priorbake.scene.types import Scene, View

    class Flat(PriorModel):
        name, kind, depth_kind = "flat", "monocular", "scene"

        def attrs(self):
            return {
                "model": "flat",
                "weights": None,
                "options": {},
                "outputs": {},
                "preprocess": {},
            }

        def run(self, scene, batch, images):
            return BatchResult(
                {
                    i: ViewPrediction(depth_model=np.ones(images[i].rgb.shape[:2], np.float32))
                    for i in batch.run
                }
            )

    cams = trajectory(n)
    K = np.array([[14.0, 0, 8], [0, 14.0, 6], [0, 0, 1]])
    images = Path(folder) / "images"
    views = [View(f"{i:06d}.png", images / f"{i:06d}.png", (16, 12), K, cams[i]) for i in range(n)]
    scene = Scene(f"bench/v{n}", "colmap", Path(folder), images, views)
    before = _peak_rss_mb()
    started = time.perf_counter()
    summary = bake(scene, Flat(), Path(folder) / f"v{n}.zarr")
    assert summary.written == n, summary
    return {
        "seconds": time.perf_counter() - started,
        "rss_mb": _peak_rss_mb(),
        "rss_before_mb": before,
    }


def run_child(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--child", *args], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=50_000)
    parser.add_argument("--compare", type=int, default=3_000, help="cameras for the side-by-side")
    parser.add_argument("--max-frames", type=int, default=32)
    parser.add_argument("--context", type=int, default=4)
    parser.add_argument("--bake-views", type=int, nargs=2, default=(500, 5000))
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        kind, *rest = args.child
        if kind == "plan":
            result = child_plan(int(rest[0]), int(rest[1]), int(rest[2]), rest[3] == "old")
        else:
            result = child_bake(int(rest[0]), rest[1])
        print(json.dumps(result))
        return

    mf, ctx = str(args.max_frames), str(args.context)
    print(f"== planning, --max-frames {mf} --context {ctx} (fresh process each)")
    new = run_child("plan", str(args.compare), mf, ctx, "new")
    old = run_child("plan", str(args.compare), mf, ctx, "old")
    assert new["digest"] == old["digest"], "the spatial index must give the former plan"
    for label, r in (("k-d tree", new), ("V x V (former)", old)):
        print(
            f"{args.compare:>6} cameras, {label:<15}: {r['seconds']:7.2f} s, peak RSS "
            f"{r['rss_mb']:7.1f} MB, traced peak {r['traced_mb']:7.1f} MB ({r['passes']} passes)"
        )
    print(
        f"       same plan; V x V / k-d tree: time {old['seconds'] / new['seconds']:.1f} x, "
        f"traced memory {old['traced_mb'] / max(new['traced_mb'], 1e-9):.0f} x"
    )
    big = run_child("plan", str(args.cameras), mf, ctx, "new")
    verdict = "ok" if big["seconds"] <= 60 and big["rss_mb"] <= 500 else "OVER TARGET"
    print(
        f"{args.cameras:>6} cameras, k-d tree       : {big['seconds']:7.2f} s, peak RSS "
        f"{big['rss_mb']:7.1f} MB, traced peak {big['traced_mb']:7.1f} MB ({big['passes']} passes) "
        f"[target <= 60 s, <= 500 MB: {verdict}]"
    )

    print("== bake peak memory, trivial model, 16 x 12 images (fresh process each)")
    import cv2

    small, large = args.bake_views
    with tempfile.TemporaryDirectory() as tmp:
        images = Path(tmp) / "images"
        images.mkdir()
        rng = np.random.default_rng(0)
        for i in range(large):
            cv2.imwrite(str(images / f"{i:06d}.png"), rng.integers(0, 255, (12, 16, 3), np.uint8))
        results = {n: run_child("bake", str(n), tmp) for n in (small, large)}
    for n, r in results.items():
        print(
            f"{n:>6} views: peak RSS {r['rss_mb']:7.1f} MB ({r['rss_before_mb']:.1f} MB before the "
            f"bake), {r['seconds']:.1f} s"
        )
    ratio = results[large]["rss_mb"] / results[small]["rss_mb"]
    print(
        f"       {large} / {small} views: {ratio:.2f} x [target <= 1.3 x: {'ok' if ratio <= 1.3 else 'OVER'}]"
    )


if __name__ == "__main__":
    main()
