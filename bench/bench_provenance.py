"""What the input digests cost: sha256 of every image file against a whole bake.

A resumed bake compares each view's image digest with the one it was baked
from, so every bake hashes every image (in a thread beside the first pass's
decode). This times that hashing on its own, alternating with whole bakes
of the same scene (640x480 PNGs) by plane sweep and by a Depth-Anything-
contract stand-in, and prints hashing / bake. Target: under 3 %.

    .venv/bin/python bench/bench_provenance.py [--views 16] [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout

from priorbake.bake.pipeline import bake  # noqa: E402
from priorbake.bake.provenance import image_digests  # noqa: E402
from priorbake.models.registry import load_model  # noqa: E402
from priorbake.scene import load_scene  # noqa: E402
from tests.support.onnx_builders import conv_standin  # noqa: E402
from tests.support.scenes import write_colmap_scene  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_colmap_scene(
            tmp / "data" / "dtu" / "s", n_views=args.views, size=(640, 480), n_points=300
        )
        conv_standin(tmp / "standin.onnx")
        scene = load_scene("dtu/s", tmp / "data")
        nbytes = sum(v.image_path.stat().st_size for v in scene.views)
        models = {
            "planesweep": lambda: load_model("planesweep"),
            "depth-anything-v2 stand-in": lambda: load_model(
                "depth-anything-v2", weights=tmp / "standin.onnx"
            ),
        }
        for label, make in models.items():
            bakes, hashes = [], []
            for k in range(args.repeats):
                store = tmp / f"c{k}.zarr"
                t = time.perf_counter()
                bake(scene, make(), store)
                bakes.append(time.perf_counter() - t)
                shutil.rmtree(store)
                t = time.perf_counter()
                image_digests(scene)
                hashes.append(time.perf_counter() - t)
            b, h = min(bakes), min(hashes)
            print(
                f"{label}: {args.views} views ({nbytes / 1e6:.1f} MB of images): bake {b:.2f} s, "
                f"hashing {1e3 * h:.1f} ms = {100 * h / b:.2f} % of the bake"
            )


if __name__ == "__main__":
    main()
