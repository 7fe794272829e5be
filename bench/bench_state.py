"""Per-view state at scale: what the end of a bake and ``Prior.state`` cost for many views.

Every bake ends by deriving the prior's attributes from its arrays (the
alignment methods, unaligned reasons and normal sources of every view, then
``status`` and ``failed``: priorbake/bake/summary.py), and ``inspect`` reads
the same per-view state. Each of those arrays is (N,) with one chunk per view.
This writes a prior of N views (tiny maps, as a bake writes their state) and
times, alternating, in rounds:

- the library's reads (``summary_attrs`` + ``PriorWriter.finish`` at the end of
  a bake; ``Prior.state`` for a reader), which read the chunk files straight;
- beside them, zarr's own read of the same arrays (``array[...]``: one
  event-loop round trip per chunk), which is what the library did before.

and prints medians and their ratio. Target: the end of a bake of 2,000 views
under 0.5 s, ``Prior.state`` at most 0.2 x zarr's read.

    .venv/bin/python bench/bench_state.py [--views 2000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout

import priorbake  # noqa: E402
from priorbake.bake.summary import summary_attrs  # noqa: E402
from priorbake.cache import CacheWriter  # noqa: E402
from priorbake.scene.types import Scene, View  # noqa: E402
from tests.cache.test_cache import ATTRS  # noqa: E402

#: The state keys a bake writes for every view and reads back at its end.
KEYS = ("method", "normal_source", "unaligned_reason", "failure")


def tiny_scene(tmp: Path, n: int) -> Scene:
    views = []
    for i in range(n):
        image = tmp / "images" / f"{i:05d}.png"
        image.parent.mkdir(parents=True, exist_ok=True)
        image.write_bytes(b"0")
        K = np.array([[8.0, 0, 4], [0, 8.0, 3], [0, 0, 1]])
        cam_from_world = np.hstack([np.eye(3), [[0.01 * i], [0], [0]]])
        views.append(
            View(name=image.name, image_path=image, size=(8, 6), K=K, cam_from_world=cam_from_world)
        )
    return Scene(id="bench/state", layout="colmap", root=tmp, image_dir=tmp / "images", views=views)


def write_prior(path: Path, scene: Scene) -> None:
    """Every view written as a bake writes it, one in ten failed, one in five unaligned."""
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("bench", ATTRS, has_confidence=True)
        depth = np.ones((6, 8), np.float32)
        for i in range(len(scene.views)):
            if i % 10 == 9:
                pw.mark_failed(i, "the model returned NaN everywhere", "prediction")
                continue
            aligned = i % 5 != 4
            pw.write_view(
                i,
                depth=depth,
                confidence=depth,
                normal=np.zeros((6, 8, 3), np.float32),
                alignment=(1.0, 0.0, 0.01) if aligned else (np.nan, np.nan, np.nan),
                state={
                    "method": "sparse" if aligned else "none",
                    "normal_source": "depth",
                    "unaligned_reason": "" if aligned else "fit rejected: too few points",
                },
            )
        pw.finish()
        cw.finish()


def end_of_bake(path: Path, scene: Scene) -> float:
    """``summary_attrs`` and ``finish`` as a bake ends, on the written prior (seconds)."""
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("bench", ATTRS, has_confidence=True)
        started = time.perf_counter()
        pw.finish(derive=lambda done: summary_attrs(pw, done))  # as bake() ends
        seconds = time.perf_counter() - started
        cw.finish()
    return seconds


def library_state(path: Path) -> float:
    prior = priorbake.open_cache(path).prior("bench")
    started = time.perf_counter()
    for key in KEYS:
        prior.state(key)
    return time.perf_counter() - started


def zarr_state(path: Path) -> float:
    """zarr's own read of the same arrays, for comparison."""
    prior = priorbake.open_cache(path).prior("bench")
    arrays = [prior.group["state"][key] for key in KEYS]
    started = time.perf_counter()
    for array in arrays:
        np.asarray(array[...])
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = tiny_scene(tmp, args.views)
        path = tmp / "c.zarr"
        write_prior(path, scene)
        prior = priorbake.open_cache(path).prior("bench")
        for key in KEYS:  # the library reads what zarr reads
            ours, theirs = prior.state(key), np.asarray(prior.group["state"][key][...])
            assert ours.tolist() == theirs.astype(object).tolist(), key
        ends, ours, floors = [], [], []
        for k in range(args.rounds):
            pair = [(ours, library_state), (floors, zarr_state)]
            for into, fn in pair[:: 1 if k % 2 else -1]:
                into.append(fn(path))
            ends.append(end_of_bake(path, scene))
        ratios = [a / b for a, b in zip(ours, floors, strict=True)]
        print(
            f"{args.views} views, {len(KEYS)} state arrays, {args.rounds} rounds:\n"
            f"  end of a bake (summary_attrs + finish): median {statistics.median(ends):.3f} s "
            f"(rounds {min(ends):.3f}-{max(ends):.3f}) (target < 0.5 s)\n"
            f"  Prior.state of every key: median {statistics.median(ours) * 1e3:.0f} ms; zarr's "
            f"read of the same arrays {statistics.median(floors) * 1e3:.0f} ms; ratio median "
            f"{statistics.median(ratios):.3f} (rounds {min(ratios):.3f}-{max(ratios):.3f}) "
            f"(target <= 0.2)"
        )


if __name__ == "__main__":
    main()
