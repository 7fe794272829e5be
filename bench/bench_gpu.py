"""`priorbake run` on a GPU against raw onnxruntime on the same export (issue 12, target 5).

Prepared for a machine with a CUDA GPU and onnxruntime-gpu (``priorbake[gpu]``):
two exports on the CUDA execution provider, each baked as a whole process
(``priorbake run --device cuda``: decode, pre-process, model, alignment,
normals, zarr writes, with the helpers overlapping the passes as they do on a
GPU) against the floor, a plain script in its own process that opens the same
ONNX file with the same providers and runs it once per pass on inputs of the
same shapes, asking for the same outputs (bench/_process.py). They alternate;
the medians of the per-pair wall and CPU ratios are printed, with the card.
Target: wall within 10 % (<= 1.10).

1. Depth-Anything V2 contract: a convolution stand-in (128 channels, 12 layers
   at the model's 518-pixel input: ~1.2 TFLOP a view; the real ViT-L costs
   about 1), 24 views of 1024x768 JPEG, COLMAP, aligned to the sparse points.
2. VGGT contract: 48 views of 640x480, ``--max-frames 16``, convolutions over
   every frame (bench/bench_vggt.py's stand-in).

Without a CUDA execution provider it prints one line saying so and exits 0, so
``make bench`` runs everywhere; ``--device cpu`` runs the same comparison on the
CPU execution provider, to check the script where no GPU is.

    .venv/bin/python bench/bench_gpu.py [--device cuda] [--pairs 3]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout
sys.path.insert(0, str(ROOT / "bench"))

import bench_bake  # noqa: E402
import bench_vggt  # noqa: E402
from _process import json_line  # noqa: E402

import priorbake  # noqa: E402
from priorbake.models.onnx import providers_for  # noqa: E402
from tests.support.onnx_builders import conv_standin  # noqa: E402
from tests.support.scenes import write_colmap_scene  # noqa: E402


def card() -> str:
    """The GPU's name and driver, as nvidia-smi gives them, or why not."""
    try:
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"],
            capture_output=True, text=True, timeout=30, check=True,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError) as exc:
        return f"no nvidia-smi ({type(exc).__name__})"
    return "; ".join(line.strip() for line in out.stdout.splitlines() if line.strip())


def missing_provider(device: str) -> str | None:
    """Why ``device``'s first provider cannot run here, or None."""
    import onnxruntime as ort

    wanted = providers_for(device)[0]
    if wanted in ort.get_available_providers():
        return None
    return (
        f"skipped: onnxruntime {ort.__version__} has no {wanted} (available: "
        f"{', '.join(ort.get_available_providers())}); install priorbake[gpu] "
        "(onnxruntime-gpu) on a machine with a CUDA GPU, or pass --device cpu"
    )


def baked_provider(cache: Path, prior: str) -> str:
    """The execution provider a bake's store records (attrs runtime.provider)."""
    stores = sorted(cache.glob("*/*.zarr"))
    if len(stores) != 1:
        raise RuntimeError(f"expected one store under {cache}, found {stores}")
    return priorbake.open_cache(stores[0]).prior(prior).attrs["runtime"]["provider"]


def _span(values) -> str:
    return f"{statistics.median(values):.3f} (rounds {min(values):.3f}-{max(values):.3f})"


def depth_anything(tmp: Path, args, device: str) -> dict:
    tmp.mkdir(parents=True)
    scene = tmp / "scene"
    w, h = args.size
    write_colmap_scene(
        scene, n_views=args.views, size=(w, h), n_points=400, image_mode="inverse_depth",
        image_format="jpg",
    )  # fmt: skip
    weights = tmp / "da.onnx"
    conv_standin(weights, width=args.channels, layers=args.layers)
    mode = "overlap" if device != "cpu" else "wait"  # each device's default
    res = bench_bake.overhead(tmp, scene, weights, args.pairs, [mode], device=device)[mode]
    res["provider"] = baked_provider(tmp / "cache", "depth-anything-v2")
    return res


def vggt(tmp: Path, args, device: str) -> dict:
    tmp.mkdir(parents=True)
    w, h = args.vggt_size
    res = bench_vggt.overhead(
        tmp, args.vggt_views, (w, h), args.max_frames, args.vggt_layers, args.vggt_channels,
        args.pairs, device=device,
    )  # fmt: skip
    res["provider"] = baked_provider(tmp / "cache", "vggt")
    return res


def size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="priorbake's --device (cuda, cpu, ...)")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--size", type=size, default=(1024, 768))
    parser.add_argument("--channels", type=int, default=128, help="DA stand-in channels")
    parser.add_argument("--layers", type=int, default=12, help="DA stand-in convolutions")
    parser.add_argument("--vggt-views", type=int, default=48)
    parser.add_argument("--vggt-size", type=size, default=(640, 480))
    parser.add_argument("--max-frames", type=int, default=16)
    parser.add_argument("--vggt-layers", type=int, default=8)
    parser.add_argument("--vggt-channels", type=int, default=64)
    parser.add_argument("--only", choices=("da", "vggt"), help="one of the two exports")
    args = parser.parse_args()
    why = missing_provider(args.device)
    if why is not None:
        print(why)
        return
    print(f"device {args.device}: {card()}; providers {providers_for(args.device)}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        results = {}
        if args.only in (None, "da"):
            results["Depth-Anything V2 contract"] = depth_anything(tmp / "da", args, args.device)
            shutil.rmtree(tmp / "da", ignore_errors=True)
        if args.only in (None, "vggt"):
            results["VGGT contract"] = vggt(tmp / "vggt", args, args.device)
    for name, res in results.items():
        alone = [json_line(f.stdout)["session_run_s"] for f in res["floor"]]
        print(
            f"{name}: ran on {res['provider']}; session.run alone {statistics.median(alone):.2f} s "
            f"in all; wall {_span(res['wall_ratios'])}, CPU {_span(res['cpu_ratios'])} "
            "x the plain onnxruntime script (target: wall <= 1.10)"
            + (
                f"; the model's own time {_span(res['model_ratios'])}"
                if "model_ratios" in res
                else ""
            )
        )


if __name__ == "__main__":
    main()
