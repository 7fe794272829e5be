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
