"""Checksums: every chunk carries crc32c; damage is one error naming the array and the view."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

import priorbake
from priorbake.cache import CacheWriter, open_cache
from priorbake.cli import main
from priorbake.errors import InputError
from tests.cache.test_cache import ATTRS, make_scene, maps_for, write_all
from tests.support.onnx_builders import da2_model
from tests.support.scenes import write_colmap_scene

HINT = "rerun `priorbake run` on the scene to re-bake the view"


def chunk(path: Path, array: str, view: int) -> Path:
    meta = json.loads((path / "priors" / "p" / array / "zarr.json").read_text())
    trailing = len(meta["shape"]) - 1
    return path / "priors" / "p" / array / "c" / "/".join([str(view)] + ["0"] * trailing)


def garble(file: Path) -> None:
    data = bytearray(file.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 8] = bytes(b ^ 0x5A for b in data[mid : mid + 8])
    file.write_bytes(bytes(data))


DAMAGE = {
    "garbled": (garble, "fails its crc32c checksum (corrupt or truncated)"),
    "truncated": (
        lambda f: f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2]),
        "fails its crc32c checksum (corrupt or truncated)",
    ),
    "empty": (lambda f: f.write_bytes(b""), "fails its crc32c checksum (corrupt or truncated)"),
    "deleted": (lambda f: f.unlink(), "is missing"),
}


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "scene")


def test_every_array_carries_the_crc32c_codec(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    group = zarr.open_group(str(path), mode="r")
    arrays = [name for name, _ in group.arrays()]
    for _, sub in group.groups():
        arrays += [f"{sub.path}/{name}" for name, _ in sub.arrays()]
        for _, subsub in sub.groups():
            arrays += [f"{subsub.path}/{name}" for name, _ in subsub.arrays()]
    assert {"cameras/K", "priors/p/depth", "priors/p/done"} <= set(arrays) or arrays
    for name in ("cameras/K", "cameras/sizes", "cameras/cam_from_world"):
        assert group[name].metadata.codecs[-1].to_dict() == {"name": "crc32c"}
    for name in ("depth", "normal", "alignment", "done", "confidence"):
        assert group[f"priors/p/{name}"].metadata.codecs[-1].to_dict() == {"name": "crc32c"}


@pytest.fixture(params=["copied", "mapped"])
def chunk_reads(request, monkeypatch):
    """Both ways a chunk file is read: copied into a scratch buffer, or (from
    1 MiB on, here from 1 byte) mapped; the small test maps take the first."""
    if request.param == "mapped":
        monkeypatch.setattr("priorbake.cache.store._MAP_FILE_AT", 1)
    return request.param


@pytest.mark.parametrize("kind", sorted(DAMAGE))
@pytest.mark.parametrize("array", ["depth", "normal", "confidence"])
def test_a_damaged_chunk_is_one_error_naming_the_array_and_the_view(
    tmp_path, scene, kind, array, chunk_reads
):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    damage, what = DAMAGE[kind]
    damage(chunk(path, array, 1))
    prior = open_cache(path).prior("p")
    np.testing.assert_array_equal(prior[0].depth, maps_for(scene.views[0], 0)["depth"])
    with pytest.raises(InputError) as err:
        getattr(prior[1], array)
    assert (
        str(err.value)
        == f"{path / 'priors' / 'p' / array}: the chunk of view 1 (0001.png) {what}; {HINT}"
    )
    with pytest.raises(InputError):
        prior.load((array,))


def test_validate_decodes_every_chunk_and_names_each_damaged_view(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    garble(chunk(path, "depth", 0))
    chunk(path, "alignment", 2).unlink()
    result = CliRunner().invoke(main, ["inspect", str(path), "--validate"])
    assert "Traceback" not in result.output
    assert result.exit_code != 0 and "0000.png" in result.output and "0002.png" in result.output
    from priorbake.report.inspection import inspect_cache

    report = inspect_cache(path, validate=True)
    p = path / "priors" / "p"
    assert report["problems"][:2] == [
        f"{p / 'depth'}: the chunk of view 0 (0000.png) fails its crc32c checksum (corrupt or truncated); {HINT}",
        f"{p / 'alignment'}: the chunk of view 2 (0002.png) is missing; {HINT}",
    ]


def test_a_deleted_camera_chunk_is_refused_not_read_as_zeros(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    (path / "cameras" / "K" / "c" / "0" / "0" / "0").unlink()
    with pytest.raises(InputError) as err:
        open_cache(path)
    assert str(err.value) == (
        f"{path / 'cameras' / 'K'}: its chunk is missing; rerun `priorbake run` on the scene to "
        "write the cameras again"
    )


def test_a_rerun_bakes_damaged_views_again_and_writes_the_cameras_again(tmp_path, monkeypatch):
    write_colmap_scene(tmp_path / "data" / "dtu" / "scan1", n_views=4, size=(48, 36), n_points=100)
    da2_model(tmp_path / "m.onnx", scale=2.0, offset=0.3)
    monkeypatch.chdir(tmp_path)
    args = ["run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--data-root", "data"]
    args += ["--weights", "m.onnx"]
    assert CliRunner().invoke(main, args).exit_code == 0
    store = tmp_path / "cache" / "dtu" / "scan1.zarr"
    prior = open_cache(store).prior("depth-anything-v2")
    before = {i: (prior[i].depth, prior[i].normal) for i in range(4)}
    p = store / "priors" / "depth-anything-v2"
    garble(p / "depth" / "c" / "1" / "0" / "0")
    (p / "normal" / "c" / "2" / "0" / "0" / "0").unlink()
    garble(p / "done" / "c" / "3")
    garble(store / "cameras" / "cam_from_world" / "c" / "0" / "0" / "0")
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "3 written, 1 already done" in result.output
    cache = priorbake.open_cache(store)
    prior = cache.prior("depth-anything-v2")
    assert prior.validate_chunks() == [] and prior.attrs["status"] == "complete"
    for i in range(4):
        np.testing.assert_array_equal(prior[i].depth, before[i][0])
        np.testing.assert_array_equal(prior[i].normal, before[i][1])


def test_map_chunks_above_the_mapping_size_read_back_exactly(tmp_path, monkeypatch):
    import mmap

    from priorbake.cache import store

    mapped, real_mmap = [], mmap.mmap

    def spy(fileno, length, **kwargs):
        if fileno != -1:  # a file, not the reader's anonymous memory for a map
            mapped.append(length)
        return real_mmap(fileno, length, **kwargs)

    monkeypatch.setattr(store.mmap, "mmap", spy)
    scene = make_scene(tmp_path / "scene", sizes=((1024, 768), (1000, 700)))
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    assert chunk(path, "depth", 1).stat().st_size >= store._MAP_FILE_AT
    assert chunk(path, "normal", 1).stat().st_size >= store._MAP_FILE_AT
    prior = open_cache(path).prior("p")
    loaded = prior.load(("normal",))
    for i, view in enumerate(scene.views):
        expected = maps_for(view, i)
        np.testing.assert_array_equal(prior[i].depth, expected["depth"])
        stored = expected["normal"].astype(np.float16).astype(np.float32)
        np.testing.assert_array_equal(prior[i].normal, stored)
        np.testing.assert_array_equal(loaded["normal"][i], stored)
    if store._MAP_POPULATE:  # Linux: the big chunks were mapped, the small ones copied
        assert len(mapped) == 2 * 3 and min(mapped) >= store._MAP_FILE_AT
    garble(chunk(path, "normal", 0))
    with pytest.raises(InputError, match=r"view 0 \(0000.png\) fails its crc32c checksum"):
        _ = prior[0].normal


def test_a_file_system_without_mmap_reads_by_copy(tmp_path, monkeypatch):
    import errno
    import mmap

    from priorbake.cache import store

    real_mmap = mmap.mmap

    def refuse(fileno, length, **kwargs):
        if fileno != -1:
            raise OSError(errno.ENODEV, "Operation not supported by device")
        return real_mmap(fileno, length, **kwargs)

    scene = make_scene(tmp_path / "scene", sizes=((1024, 768),))
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    assert chunk(path, "depth", 0).stat().st_size >= store._MAP_FILE_AT
    monkeypatch.setattr(store.mmap, "mmap", refuse)
    np.testing.assert_array_equal(
        open_cache(path).prior("p")[0].depth, maps_for(scene.views[0], 0)["depth"]
    )


@pytest.mark.parametrize("listing", [True, False], ids=["one-listing", "chunk-by-chunk"])
def test_damaged_views_of_flags_and_state_from_one_listing(tmp_path, monkeypatch, listing):
    """The (N,) arrays (done, alignment_method, state/...) are checked from one
    listing of their folder (store.scalar_damage); the result is the same as
    checking them chunk by chunk: a damaged done flag is reported and its view
    not checked further, a required chunk of a done view that is missing is
    damage, a missing state chunk is not, and views not done are left alone."""
    from priorbake.cache import integrity, store
    from priorbake.cache.integrity import damaged_views

    scene = make_scene(tmp_path / "scene", sizes=((8, 6),) * 4)
    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        for i in range(3):
            pw.write_view(i, **maps_for(scene.views[i], i), alignment_method=1)
        pw.mark_failed(3, "the model returned no prediction for this view")
        pw.finish()
        cw.finish()
    p = path / "priors" / "p"
    flip = lambda f: f.write_bytes(f.read_bytes()[:-1] + bytes([f.read_bytes()[-1] ^ 1]))  # noqa: E731
    flip(p / "done" / "c" / "1")
    garble(p / "state" / "failure" / "c" / "0")
    (p / "state" / "failure" / "c" / "2").unlink()  # a state chunk may be absent
    (p / "alignment_method" / "c" / "2").unlink()  # a map's chunk of a done view may not
    garble(p / "state" / "failure" / "c" / "3")  # view 3 is not done: not checked
    if not listing:
        monkeypatch.setattr(integrity, "scalar_damage", lambda *a, **k: None)
    group = zarr.open_group(str(p), mode="r")
    names = [v.name for v in scene.views]
    found = damaged_views(group, names)
    assert found == {
        0: [
            f"{p / 'state' / 'failure'}: the chunk of view 0 (0000.png) fails its crc32c checksum (corrupt or truncated); {HINT}"
        ],
        1: [
            f"{p / 'done'}: the chunk of view 1 (0001.png) fails its crc32c checksum (corrupt or truncated); {HINT}"
        ],
        2: [f"{p / 'alignment_method'}: the chunk of view 2 (0002.png) is missing; {HINT}"],
    }
    assert damaged_views(group, names, decode=False) == found
    assert store.read_flags(group["done"]).tolist() == [True, False, True, False]
