"""The benchmarks under bench/ still run against the library as it is now.

They are not timed here (the README's figures come from running them); these
tests catch a benchmark that a refactor broke, which nothing else runs.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.support.paths import REPO

BENCH = REPO / "bench"


@pytest.fixture()
def bench_path(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    yield BENCH


@pytest.mark.parametrize("path", sorted(BENCH.glob("bench_*.py")), ids=lambda p: p.stem)
def test_every_benchmark_imports(bench_path, path: Path):
    module = importlib.import_module(path.stem)
    assert callable(module.main), f"{path}: no main()"


def test_reader_codec_sweep_writes_the_codec_it_names(bench_path, tmp_path):
    # bench_reader.py's --sweep swapped a module global that moved once, and the
    # sweep failed with an AttributeError before it timed anything.
    from zarr.codecs import BloscCodec

    import priorbake.cache.store as store_module

    bench_reader = importlib.import_module("bench_reader")
    scene = bench_reader.bench_scene(tmp_path, 2)
    maps = [bench_reader.model_maps(i, v.size, v.K) for i, v in enumerate(scene.views)]
    original = store_module.compressors
    path = tmp_path / "zstd.zarr"
    bench_reader.write_cache(path, scene, maps, bench_reader.blosc_chain("zstd", 1, "bitshuffle"))
    assert store_module.compressors is original
    assert all(
        getattr(sys.modules[name], "compressors", original) is original
        for name in sys.modules
        if name.startswith("priorbake.")
    )
    import priorbake

    prior = priorbake.open_cache(path).prior("bench")
    blosc = [c for c in prior.group["depth"].metadata.codecs if isinstance(c, BloscCodec)][0]
    assert (blosc.cname.value, blosc.shuffle.value) == ("zstd", "bitshuffle")
    assert prior.group["normal"].metadata.codecs[1].shuffle.value == "bitshuffle"
    # the default's own candidate: normals without shuffle, the other maps shuffled
    default = tmp_path / "default.zarr"
    bench_reader.write_cache(
        default, scene, maps, bench_reader.blosc_chain("lz4", 5, "shuffle", "noshuffle")
    )
    group = priorbake.open_cache(default).prior("bench").group
    made = {k: group[k].metadata.codecs[1].shuffle.value for k in ("depth", "normal")}
    assert made == {"depth": "shuffle", "normal": "noshuffle"}
    np.testing.assert_array_equal(prior[1].depth, maps[1][0])
    assert bench_reader.count(bench_reader.read_views(path, 2)) == bench_reader.count(
        [a for view in maps for a in view]
    )


def test_reader_sweep_measures_an_unaligned_views_nan_maps(bench_path, tmp_path):
    """The sweep's maps are dense; the view a bake cannot align is all NaN, which
    LZ4 at level 5 stores in a few bytes and level 0 (which saved 1.5 ms of a
    dense normal map's encode) stores whole: the sweep prints both."""
    bench_reader = importlib.import_module("bench_reader")
    default = bench_reader.unaligned_view_bytes(
        tmp_path, bench_reader.blosc_chain("lz4", 5, "shuffle", "noshuffle")
    )
    stored = bench_reader.unaligned_view_bytes(
        tmp_path, bench_reader.blosc_chain("lz4", 5, "shuffle", "noshuffle", normal_clevel=0)
    )
    raw_normal = bench_reader.H * bench_reader.W * 3 * 2
    raw = bench_reader.H * bench_reader.W * 4 + raw_normal
    assert default < 0.01
    assert stored == pytest.approx(raw_normal / raw, abs=0.01)


def test_gpu_benchmark_runs_its_comparison_and_says_when_it_has_no_cuda(
    bench_path, tmp_path, monkeypatch, capsys
):
    """bench_gpu.py (issue 12's GPU target) is prepared for a CUDA machine; here it
    runs the same comparison on the CPU provider at toy sizes, and without CUDA its
    default prints why it skipped, naming the providers onnxruntime has."""
    import onnxruntime as ort

    bench_gpu = importlib.import_module("bench_gpu")
    toy = "--pairs 1 --views 2 --size 160x120 --channels 4 --layers 1 --vggt-views 4"
    toy += " --vggt-size 64x48 --max-frames 2 --vggt-layers 1 --vggt-channels 4 --device cpu"
    monkeypatch.setattr(sys, "argv", ["bench_gpu.py", *toy.split()])
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    bench_gpu.main()
    out = capsys.readouterr().out
    assert "Depth-Anything V2 contract: ran on CPUExecutionProvider" in out
    assert "VGGT contract: ran on CPUExecutionProvider" in out
    assert "the model's own time" in out
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        monkeypatch.setattr(sys, "argv", ["bench_gpu.py"])
        bench_gpu.main()
        line = capsys.readouterr().out.strip()
        assert line.startswith("skipped: onnxruntime ") and "has no CUDAExecutionProvider" in line
        assert "CPUExecutionProvider" in line


def test_the_floor_refuses_a_provider_it_did_not_get(bench_path, tmp_path):
    """Asked for a provider onnxruntime cannot use (CUDA on a CPU build), onnxruntime
    runs the session on the CPU with a warning; the floor script exits instead of
    timing a CPU floor."""
    import onnxruntime as ort
    from _process import floor_command, run_timed

    from tests.support.onnx_builders import da2_model

    missing = next(
        p for p in ort.get_all_providers() if p not in ort.get_available_providers()
    )  # every build lacks most of them
    weights = tmp_path / "t.onnx"
    da2_model(weights)
    command = floor_command(str(weights), "image", [[1, 3, 28, 28]], providers=[missing])
    with pytest.raises(RuntimeError, match=f"floor: asked for {missing}"):
        run_timed(command)
    assert (
        "session_run_s" in run_timed(floor_command(str(weights), "image", [[1, 3, 28, 28]])).stdout
    )
