"""Cache format v1: layout, round trips, versions, locks, provenance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

import priorbake
from priorbake.cache import CacheWriter, open_cache
from priorbake.cache.lock import LOCK_NAME
from priorbake.cli import main
from priorbake.errors import InputError, ShapeError, VersionError
from priorbake.scene.types import Scene, View

ATTRS = {
    "model": "test-model",
    "kind": "multiview",
    "weights": {"file": "m.onnx", "sha256": "a" * 64, "bytes": 10},
    "runtime": {"onnxruntime": "x"},
    "preprocess": {"mode": "pad"},
    "options": {"max_frames": 4},
    "outputs": {"depth": "depth"},
    "depth": {"kind": "relative", "units": "model", "aligned": "none"},
    "normal": {"frame": "opencv_camera", "source": "none"},
    "confidence": {"normalization": "minmax"},
}


def make_scene(root: Path, sizes=((8, 6), (5, 4), (8, 6))) -> Scene:
    root.mkdir(parents=True, exist_ok=True)
    views = []
    for i, (w, h) in enumerate(sizes):
        path = root / f"{i:04d}.png"
        path.write_bytes(b"x" * (10 + i))
        K = np.array([[10.0, 0, w / 2], [0, 10.0, h / 2], [0, 0, 1]])
        cfw = np.hstack([np.eye(3), np.array([[i], [0.0], [1.0]])])
        views.append(View(name=path.name, image_path=path, size=(w, h), K=K, cam_from_world=cfw))
    return Scene(id="test/scene", layout="colmap", root=root, image_dir=root, views=views)


def maps_for(view: View, seed: int):
    w, h = view.size
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(h, w, 3))
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return {
        "depth": rng.uniform(1, 2, (h, w)).astype(np.float32),
        "depth_model": rng.uniform(0, 1, (h, w)).astype(np.float32),
        "confidence": rng.uniform(0, 1, (h, w)).astype(np.float32),
        "confidence_raw": rng.uniform(1, 5, (h, w)).astype(np.float32),
        "normal": normal.astype(np.float32),
        "alignment": np.array([2.0, 0.5, 0.01]),
    }


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "scene")


def write_all(path, scene, attrs=ATTRS, confidence=True):
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", attrs, has_confidence=confidence)
        for i, view in enumerate(scene.views):
            maps = maps_for(view, i)
            if not confidence:
                maps.pop("confidence"), maps.pop("confidence_raw")
            pw.write_view(i, **maps)
        pw.finish()
        cw.finish()


def test_round_trip_strips_padding_and_keeps_dtypes(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    cache = priorbake.open_cache(path)
    assert cache.names == ["0000.png", "0001.png", "0002.png"]
    assert cache.sizes.tolist() == [[8, 6], [5, 4], [8, 6]]
    prior = cache.prior("p")
    assert prior.attrs["status"] == "complete"
    g = zarr.open_group(str(path), mode="r")
    assert g["priors/p/depth"].shape == (3, 6, 8)
    assert g["priors/p/depth"].chunks == (1, 6, 8)
    assert g["priors/p/normal"].chunks == (1, 6, 8, 3)
    assert g["priors/p/done"].chunks == (1,)
    assert str(g["priors/p/confidence"].dtype) == "float16"
    assert str(g["priors/p/normal"].dtype) == "float16"
    assert str(g["priors/p/depth"].dtype) == "float32"
    # The small view is NaN-padded on disk and comes back at its own size.
    assert (
        np.isnan(g["priors/p/depth"][1, 4:, :]).all()
        and np.isnan(g["priors/p/depth"][1, :, 5:]).all()
    )
    for i, view in enumerate(scene.views):
        expect = maps_for(view, i)
        got = prior[i]
        assert got is not None and got.size == view.size and got.name == view.name
        np.testing.assert_array_equal(got.depth, expect["depth"])
        np.testing.assert_array_equal(got.depth_model, expect["depth_model"])
        np.testing.assert_allclose(got.confidence, expect["confidence"], atol=2**-11)  # float16
        np.testing.assert_allclose(got.normal, expect["normal"], atol=2**-10)
        np.testing.assert_array_equal(got.alignment, expect["alignment"])
        np.testing.assert_array_equal(got.K, view.K)
        np.testing.assert_array_equal(got.cam_from_world, view.cam_from_world)
        assert got.depth.dtype == np.float32 and got.normal.dtype == np.float32
    by_name = prior["0001.png"]
    assert by_name.index == 1 and by_name.depth.shape == (4, 5)


def test_monocular_prior_has_no_confidence(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene, confidence=False)
    view = open_cache(path).prior("p")[0]
    assert view.confidence is None and view.confidence_raw is None
    assert view.depth is not None


def test_write_view_checks_shape(tmp_path, scene):
    with CacheWriter(tmp_path / "c.zarr", scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        with pytest.raises(ShapeError) as err:
            pw.write_view(1, depth=np.zeros((6, 8), np.float32))
    assert str(err.value) == "depth of view 1 (0001.png): expected shape (4, 5), got (6, 8)"


def test_resume_keeps_done_views(tmp_path, scene):
    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        pw.write_view(0, **maps_for(scene.views[0], 0))
        assert pw.finish() == "partial"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        assert pw.done.tolist() == [True, False, False]
        for i in (1, 2):
            pw.write_view(i, **maps_for(scene.views[i], i))
        assert pw.finish() == "complete"
    np.testing.assert_array_equal(
        open_cache(path).prior("p")[0].depth, maps_for(scene.views[0], 0)["depth"]
    )


def test_other_weights_refused_without_force(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    other = {**ATTRS, "weights": {"file": "m.onnx", "sha256": "b" * 64, "bytes": 10}}
    with CacheWriter(path, scene) as cw, pytest.raises(InputError) as err:
        cw.prior("p", other, has_confidence=True)
    assert str(err.value) == (
        f"{path}: prior 'p' was written with other weights (weights sha256 aaaaaaaaaaaa… in the cache, "
        "bbbbbbbbbbbb… now); pass --force to rebake it, or --name to keep both"
    )
    # Nothing was lost by the refusal.
    assert open_cache(path).prior("p").done.all()
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", other, has_confidence=True, force=True)
        assert not pw.done.any()
        assert cw.notes == ["rebaking prior 'p' from scratch (--force; weights changed)"]


def test_other_options_refused(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    other = {**ATTRS, "options": {"max_frames": 8}}
    with CacheWriter(path, scene) as cw, pytest.raises(InputError, match="other options"):
        cw.prior("p", other, has_confidence=True)


def test_images_of_another_size_are_refused(tmp_path, scene):
    import dataclasses

    path = tmp_path / "c.zarr"
    write_all(path, scene)
    view = scene.views[1]
    scene.views[1] = dataclasses.replace(view, size=(view.size[0] + 2, view.size[1]))
    with pytest.raises(InputError) as err, CacheWriter(path, scene):
        pass
    assert str(err.value) == (
        f"{path}: the images changed since it was written; --force would drop its priors p; "
        "or pass another --cache-dir"
    )
    assert not (path / LOCK_NAME).exists()


def test_image_files_changed_in_place_are_not_refused(tmp_path, scene):
    """The same views at the same sizes whose files changed (a truncated image restored):
    each prior's per-view digests find those views; the store is kept, its digest updated."""
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    before = open_cache(path).scene["images_digest"]
    (scene.root / "0001.png").write_bytes(b"changed image, another number of bytes")
    with CacheWriter(path, scene) as cw:
        assert cw.prior("p", ATTRS, has_confidence=True).done.all()
        cw.begin_write()
    after = open_cache(path).scene["images_digest"]
    assert after != before and after == scene.images_digest()


def _set_version(path: Path, version: str) -> None:
    meta_path = path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"]["priorbake"]["version"] = version
    meta.pop("consolidated_metadata", None)
    meta_path.write_text(json.dumps(meta))


def test_newer_major_version_refused(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    _set_version(path, "2.0")
    with pytest.raises(VersionError) as err:
        open_cache(path)
    expected = (
        f"{path}: cache format version 2.0 (written by priorbake {priorbake.__version__}) is newer than "
        f"this priorbake {priorbake.__version__} reads (format 1.x); upgrade priorbake to "
        f"{priorbake.__version__} or later"
    )
    assert str(err.value) == expected
    result = CliRunner().invoke(main, ["inspect", str(path)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines()[-1] == f"Error: {expected}"
    # The writer refuses it too, and leaves no lock behind.
    with pytest.raises(VersionError), CacheWriter(path, scene):
        pass
    assert not (path / LOCK_NAME).exists()


def test_newer_minor_version_is_read(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    _set_version(path, "1.7")
    assert open_cache(path).version == (1, 7)


def test_schema_violation_named(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"]["priorbake"]["scene"]["num_views"] = 0
    meta.pop("consolidated_metadata", None)
    (path / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(InputError) as err:
        open_cache(path)
    assert (
        str(err.value)
        == f"{path}: attribute scene.num_views: 0 is less than the minimum of 1 (schemas/cache-1.json)"
    )


def test_not_a_cache(tmp_path):
    with pytest.raises(InputError) as err:
        open_cache(tmp_path / "nothing.zarr")
    assert (
        str(err.value)
        == f"{tmp_path / 'nothing.zarr'}: no cache there; run `priorbake run` first or check the path"
    )
    zarr.open_group(str(tmp_path / "other.zarr"), mode="w", zarr_format=3)
    with pytest.raises(VersionError, match="not a priorbake cache"):
        open_cache(tmp_path / "other.zarr")


def test_unknown_prior_lists_what_exists(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    with pytest.raises(InputError) as err:
        open_cache(path).prior("vggt")
    assert (
        str(err.value)
        == f"{path}: no prior 'vggt' (the cache has: p); bake it with `priorbake run --model vggt`"
    )


def test_consolidated_after_finish_and_dropped_while_writing(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    assert "consolidated_metadata" in json.loads((path / "zarr.json").read_text())
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)  # reopened to resume: nothing written
        assert "consolidated_metadata" in json.loads((path / "zarr.json").read_text())
        pw.write_view(0, **maps_for(scene.views[0], 0))
        assert json.loads((path / "zarr.json").read_text()).get("consolidated_metadata") is None


def test_failed_views_recorded(tmp_path, scene):
    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        pw.mark_failed(1, "model output depth has NaN")
        pw.finish()
    prior = open_cache(path).prior("p")
    assert prior.attrs["failed"] == {"0001.png": "model output depth has NaN"}
    assert prior.attrs["status"] == "partial"


def test_status_command(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    runner = CliRunner()
    assert runner.invoke(main, ["status", str(path), "--prior", "p"]).exit_code == 0
    assert runner.invoke(main, ["status", str(path), "--prior", "q"]).exit_code == 1


def test_load_matches_views_and_keeps_stored_dtypes(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    prior = open_cache(path).prior("p")
    loaded = prior.load(("depth", "confidence", "normal", "depth_model"))
    for i in range(3):
        view = prior[i]
        np.testing.assert_array_equal(loaded["depth"][i], view.depth)
        np.testing.assert_array_equal(loaded["normal"][i], view.normal)
        assert loaded["confidence"][i].dtype == np.float32
    stored = prior.load(("confidence", "normal"), views=["0001.png"], dtype=None)
    assert stored["confidence"][0].dtype == np.float16 and stored["confidence"][0].shape == (4, 5)
    assert stored["normal"][0].shape == (4, 5, 3)
    with pytest.raises(InputError, match="load: unknown map 'colour'"):
        prior.load(("colour",))


def test_unwritten_view_reads_as_nan(tmp_path, scene):
    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=False)
        pw.write_view(
            0, **{k: v for k, v in maps_for(scene.views[0], 0).items() if "conf" not in k}
        )
    prior = open_cache(path).prior("p")
    assert not prior[1].done and np.isnan(prior[1].depth).all()
    assert prior.load(("depth", "confidence"))["confidence"] == [None, None, None]


@pytest.mark.parametrize(
    "dtype, trailing",
    [("float32", (6, 8)), ("float16", (6, 8, 3)), ("float64", (3,)), ("bool", ())],
)
def test_direct_chunks_are_byte_identical_to_zarr(tmp_path, dtype, trailing):
    from priorbake.cache.store import ChunkReader, ChunkWriter, compressors

    fill = False if dtype == "bool" else np.nan
    arr = zarr.create_array(
        str(tmp_path / "a"),
        shape=(2, *trailing),
        chunks=(1, *trailing),
        dtype=dtype,
        compressors=compressors(dtype),
        fill_value=fill,
    )
    data = (
        (np.random.default_rng(0).random(trailing) > 0.5)
        if dtype == "bool"
        else np.random.default_rng(0).random(trailing).astype(dtype)
    )
    arr[0] = data
    writer = ChunkWriter(arr)
    assert writer.supported
    writer.write(1, data)
    assert writer.path(1).read_bytes() == writer.path(0).read_bytes()
    np.testing.assert_array_equal(arr[1], data)
    np.testing.assert_array_equal(ChunkReader(arr).read(1), np.asarray(data).reshape(trailing))


@pytest.mark.parametrize("text", ["", "sparse", "fit rejected: 3/40 inliers (needs 50%) \u00e9"])
def test_direct_string_chunks_are_byte_identical_to_zarr(tmp_path, text):
    """state/ strings (vlen-utf8, zstd, crc32c) written straight to their files."""
    from priorbake.cache.store import ChunkReader, ChunkWriter, create_array

    group = zarr.open_group(str(tmp_path / "g"), mode="w", zarr_format=3)
    arr = create_array(group, "s", shape=(2,), chunks=(1,), dtype=str, fill_value="")
    arr[0] = text
    writer = ChunkWriter(arr)
    assert writer.supported and writer.strings
    writer.write(1, text)
    assert writer.path(1).read_bytes() == writer.path(0).read_bytes()
    assert arr[1] == text
    assert ChunkReader(arr).read(1) == text
    assert ChunkReader(arr).read(0) == text


def test_float32_to_float16_chunks_match_numpy_bit_for_bit(tmp_path):
    """A float32 map written to a float16 array is cast through OpenCV: the same bits as
    numpy for every number (ties to even, overflow to inf); a NaN stays a NaN (the
    hardware conversion quiets a signalling NaN's payload, numpy truncates it)."""
    from priorbake.cache.store import ChunkWriter, compressors, copy_cast

    every = np.arange(2**16, dtype=np.uint16).view(np.float16).astype(np.float32)
    # every float16, and the float32 values halfway between neighbours (ties to even)
    with np.errstate(invalid="ignore"):  # inf - inf and NaN neighbours: NaN
        halfway = (every[:-1] + (every[1:] - every[:-1]) / 2).astype(np.float32)
    values = np.concatenate([every, halfway, np.float32([65519.0, 65520.0, 1e-8, 7e4])])
    values = np.pad(values, (0, (-values.size) % 96))
    grid = values.reshape(-1, 32, 3)
    out = np.empty(grid.shape, np.float16)
    with np.errstate(over="ignore", invalid="ignore"):
        expected = grid.astype(np.float16)
        copy_cast(grid, out)
    numbers = ~np.isnan(grid)
    np.testing.assert_array_equal(out[numbers].view(np.uint16), expected[numbers].view(np.uint16))
    assert np.isnan(out[~numbers]).all() and (~numbers).sum() > 1000
    arr = zarr.create_array(
        str(tmp_path / "n"),
        shape=(1, *grid.shape),
        chunks=(1, *grid.shape),
        dtype="float16",
        compressors=compressors("float16"),
        fill_value=np.nan,
    )
    ChunkWriter(arr).write(0, grid)
    np.testing.assert_array_equal(np.asarray(arr[0]).view(np.uint16), out.view(np.uint16))


def test_as_float32_is_exact_for_every_float16():
    from priorbake.cache.store import as_float32

    every = np.arange(2**16, dtype=np.uint16).view(np.float16)  # all values: NaN, inf, subnormals
    grid = every.reshape(256, 256)
    np.testing.assert_array_equal(as_float32(grid), grid.astype(np.float32))
    rgb = every[: 64 * 64 * 3].reshape(64, 64, 3)[:50, :40]  # a padded, strided view
    np.testing.assert_array_equal(as_float32(rgb), rgb.astype(np.float32))


def test_done_flags_read_from_chunk_files_match_zarr(tmp_path, scene):
    from priorbake.cache.store import read_flags

    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        pw.write_view(2, **maps_for(scene.views[2], 2))
        zarr_done = zarr.open_group(str(path), mode="r")["priors/p/done"]
        assert (
            read_flags(zarr_done).tolist()
            == np.asarray(zarr_done[...]).tolist()
            == [False, False, True]
        )
        assert pw.done.tolist() == [False, False, True]


@pytest.mark.parametrize("separator", ["/", "."])
@pytest.mark.parametrize(
    ("dtype", "fill", "values"),
    [
        (str, "", ["sparse", "none", "per-pass"]),
        ("uint8", 0, [3, 1, 7]),
        ("float64", np.nan, [0.5, -2.0, 1e300]),
    ],
)
def test_state_arrays_read_from_chunk_files_match_zarr(tmp_path, separator, dtype, fill, values):
    """read_scalars lists the chunk files once and reads those that exist; what it
    returns is what zarr's own read returns, missing chunks as the fill value,
    whichever chunk key separator the array was made with."""
    from priorbake.cache.store import ChunkWriter, compressors, create_array, read_scalars

    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="w", zarr_format=3)
    array = create_array(  # as PriorWriter makes them: Blosc for numbers, zstd for strings
        group, "state", shape=(7,), chunks=(1,), dtype=dtype, fill_value=fill,
        compressors=None if dtype is str else compressors(dtype),
        chunk_key_encoding={"name": "default", "separator": separator},
    )  # fmt: skip
    writer = ChunkWriter(array)
    assert writer.supported
    for i, value in zip((0, 3, 6), values, strict=True):
        writer.write(i, value)
    (tmp_path / "s.zarr" / "state" / ("c" if separator == "/" else "") / ".1.99.tmp").write_bytes(
        b""
    )
    expected = np.asarray(array[...])
    got = read_scalars(array)
    assert got.dtype == (object if dtype is str else np.dtype(dtype))
    assert got.shape == (7,)
    if dtype is str:
        assert (
            got.tolist() == expected.tolist() == [values[0], "", "", values[1], "", "", values[2]]
        )
    else:
        np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(got[[0, 3, 6]], np.asarray(values, dtype))


def test_a_damaged_done_flag_is_not_done_and_the_flags_after_it_are_read(tmp_path, scene):
    from priorbake.cache.store import ChunkReader, read_flags

    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        for i in range(3):
            pw.write_view(i, **maps_for(scene.views[i], i))
        done = zarr.open_group(str(path), mode="r")["priors/p/done"]
        chunk = ChunkReader(done).path(1)
        chunk.write_bytes(chunk.read_bytes()[:-1] + bytes([chunk.read_bytes()[-1] ^ 1]))
        assert read_flags(done).tolist() == [True, False, True]


def test_a_damaged_state_chunk_is_an_error_naming_the_view(tmp_path):
    from priorbake.cache.store import ChunkReader, ChunkWriter, create_array, read_scalars

    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="w", zarr_format=3)
    array = create_array(group, "method", shape=(3,), chunks=(1,), dtype=str, fill_value="")
    ChunkWriter(array).write(1, "sparse")
    chunk = ChunkReader(array).path(1)
    chunk.write_bytes(chunk.read_bytes()[:-1] + bytes([chunk.read_bytes()[-1] ^ 1]))
    with pytest.raises(InputError) as info:
        read_scalars(array, ["a.png", "b.png", "c.png"])
    assert str(info.value) == (
        f"{tmp_path / 's.zarr' / 'method'}: the chunk of view 1 (b.png) fails its crc32c "
        "checksum (corrupt or truncated); rerun `priorbake run` on the scene to re-bake the view"
    )


def test_state_arrays_of_another_chunking_are_read_through_zarr(tmp_path):
    from priorbake.cache.store import create_array, read_scalars

    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="w", zarr_format=3)
    array = create_array(group, "method", shape=(4,), chunks=(2,), dtype=str, fill_value="")
    array[1:3] = ["x", "y"]
    assert read_scalars(array).tolist() == ["", "x", "y", ""]


def test_a_state_array_created_by_another_writer_meanwhile_is_opened(tmp_path):
    """Two units of a distributed bake write one store; both can find a new state
    array absent and create it. The second creation opens the first one's array
    (zarr alone raises ContainsArrayError: a Ray test met it), and writes land."""
    from zarr.errors import ContainsArrayError

    from priorbake.cache.store import ChunkReader, ChunkWriter, create_array, create_or_open_array

    group = zarr.open_group(str(tmp_path / "g"), mode="w", zarr_format=3)
    spec = dict(shape=(3,), chunks=(1,), dtype=str, fill_value="")
    first = create_or_open_array(group, "unaligned_reason", **spec)
    with pytest.raises(ContainsArrayError):
        create_array(group, "unaligned_reason", **spec)
    second = create_or_open_array(group, "unaligned_reason", **spec)
    assert second.metadata == first.metadata
    ChunkWriter(first).write(0, "no sparse points")
    ChunkWriter(second).write(2, "fit rejected")
    assert list(ChunkReader(group["unaligned_reason"]).read(i) for i in range(3)) == [
        "no sparse points",
        "",
        "fit rejected",
    ]


def test_normals_are_stored_unshuffled_and_shuffled_normals_of_older_stores_read_the_same(
    tmp_path, scene
):
    """The normal array is Blosc-LZ4 without shuffle (its float16 triples gain
    nothing from it, docs/cache-format.md), every other map with byte shuffle;
    a store written when normals were shuffled reads to the same values,
    through priorbake's reader and through zarr."""
    from priorbake.cache.store import ChunkReader, ChunkWriter, compressors

    path = tmp_path / "c.zarr"
    maps = maps_for(scene.views[1], 1)
    with CacheWriter(path, scene) as cw:
        cw.prior("p", ATTRS, has_confidence=True).write_view(1, **maps)
    group = zarr.open_group(str(path), mode="r")["priors/p"]
    shuffles = {
        k: group[k].metadata.codecs[1].shuffle.value for k in ("normal", "depth", "confidence")
    }
    assert shuffles == {"normal": "noshuffle", "depth": "shuffle", "confidence": "shuffle"}
    view = open_cache(path).prior("p")[1]
    np.testing.assert_array_equal(
        view.normal, np.asarray(maps["normal"], np.float16).astype(np.float32)
    )
    older = zarr.create_array(
        str(tmp_path / "older"),
        shape=group["normal"].shape,
        chunks=group["normal"].chunks,
        dtype="float16",
        compressors=compressors("float16"),  # byte shuffle, as normals were written before
        fill_value=np.nan,
    )
    assert older.metadata.codecs[1].shuffle.value == "shuffle"
    stored = np.asarray(group["normal"][1])
    ChunkWriter(older).write(1, stored)
    np.testing.assert_array_equal(
        ChunkReader(older).read(1).view(np.uint16), stored.view(np.uint16)
    )
    np.testing.assert_array_equal(np.asarray(older[1]).view(np.uint16), stored.view(np.uint16))
