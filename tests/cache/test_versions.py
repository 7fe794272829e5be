"""Versioned I/O: per-element stamps, readers and migrations per (kind, major)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

import priorbake
from priorbake.cache import CacheWriter, open_cache, versions
from priorbake.cache.lock import LOCK_NAME
from priorbake.errors import CacheLockedError, VersionError
from tests.cache.test_cache import ATTRS, make_scene, write_all
from tests.support.paths import REPO


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "scene")


def write_0_9_store(path: Path, scene) -> dict:
    """A store as priorbake 0.9 wrote it: one root stamp, priors without arrays/status."""
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    root.attrs["priorbake"] = {
        "format": "priorbake-cache",
        "version": "0.9",
        "scene": {
            "id": scene.id,
            "layout": scene.layout,
            "source": str(scene.root),
            "images_digest": scene.images_digest(),
            "num_views": len(scene.views),
            "scale": 1.0,
        },
        "writer": {"name": "priorbake", "version": "0.9.2"},
        "created": "2026-01-01T00:00:00+00:00",
        "updated": "2026-01-01T00:00:00+00:00",
    }
    cams = root.create_group("cameras")
    cams.attrs["names"] = [v.name for v in scene.views]
    sizes = np.array([v.size for v in scene.views], dtype=np.int32)
    cams.create_array("sizes", data=sizes)
    cams.create_array("K", data=np.stack([v.K for v in scene.views]))
    cams.create_array("cam_from_world", data=np.stack([v.cam_from_world for v in scene.views]))
    n, (w, h) = len(scene.views), sizes.max(axis=0)
    expected = {}
    for name, n_done in (("mono", 3), ("half", 2)):
        group = root.create_group(f"priors/{name}")
        attrs = {k: v for k, v in ATTRS.items()}
        group.attrs["priorbake_prior"] = attrs
        depth = group.create_array(
            "depth", shape=(n, h, w), chunks=(1, h, w), dtype="float32", fill_value=np.nan
        )
        normal = group.create_array(
            "normal", shape=(n, h, w, 3), chunks=(1, h, w, 3), dtype="float16", fill_value=np.nan
        )
        group.create_array(
            "alignment", shape=(n, 3), chunks=(1, 3), dtype="float64", fill_value=np.nan
        )
        done = group.create_array("done", shape=(n,), chunks=(1,), dtype="bool", fill_value=False)
        for i, view in enumerate(scene.views[:n_done]):
            vw, vh = view.size
            d = np.full((h, w), np.nan, np.float32)
            d[:vh, :vw] = np.arange(vh * vw, dtype=np.float32).reshape(vh, vw) + i
            depth[i] = d
            nm = np.full((h, w, 3), np.nan, np.float16)
            nm[:vh, :vw] = [0, 0, -1]
            normal[i] = nm
            done[i] = True
            expected[(name, i)] = d[:vh, :vw]
    return expected


def test_a_0_9_store_is_migrated_under_the_lock_and_every_prior_reads(tmp_path, scene):
    path = tmp_path / "old.zarr"
    expected = write_0_9_store(path, scene)
    cache = open_cache(path)
    assert cache.version == (1, 1) and cache.attrs["version"] == versions.VERSION
    assert cache.priors == ["half", "mono"]
    for name, n_done in (("half", 2), ("mono", 3)):
        prior = cache.prior(name)
        assert prior.version == (1, 1)
        assert prior.attrs["format"] == "priorbake-prior"
        assert prior.attrs["arrays"] == ["alignment", "depth", "done", "normal"]
        assert prior.attrs["status"] == ("complete" if n_done == 3 else "partial")
        assert prior.done.tolist() == [i < n_done for i in range(3)]
        for i in range(3):
            view = prior[i]
            if i < n_done:
                np.testing.assert_array_equal(view.depth, expected[(name, i)])
                assert view.normal[..., 2].tolist() == np.full(view.size[::-1], -1.0).tolist()
            else:
                assert np.isnan(view.depth).all()
    assert not (path / LOCK_NAME).exists()
    # The store now reads at the new version on disk: a second open migrates nothing.
    stamps = json.loads((path / "priors" / "mono" / "zarr.json").read_text())
    assert stamps["attributes"]["priorbake_prior"]["version"] == versions.VERSION
    # And a writer resumes it.
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("half", ATTRS)
        pw.write_view(2, depth=np.ones((6, 8), np.float32))
        assert pw.finish() == "complete"


def test_migration_waits_for_no_one_while_another_writer_holds_the_lock(tmp_path, scene):
    path = tmp_path / "old.zarr"
    write_0_9_store(path, scene)
    before = (path / "zarr.json").read_bytes()
    hold = (
        "import sys, time; from pathlib import Path; from priorbake.cache.lock import StoreLock; "
        "StoreLock(Path(sys.argv[1])).acquire(); print('locked', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", hold, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(CacheLockedError):
            open_cache(path)
        assert (path / "zarr.json").read_bytes() == before
    finally:
        holder.kill()
        holder.wait()


def _tamper(path: Path, element: str, version: str) -> None:
    meta_path = path / element / "zarr.json"
    meta = json.loads(meta_path.read_text())
    key = "priorbake" if element == "." else "priorbake_prior"
    meta["attributes"][key]["version"] = version
    meta.pop("consolidated_metadata", None)
    meta_path.write_text(json.dumps(meta))
    if element != ".":  # drop the root's consolidated copy too
        root = json.loads((path / "zarr.json").read_text())
        root.pop("consolidated_metadata", None)
        (path / "zarr.json").write_text(json.dumps(root))


def test_newer_prior_version_refused_naming_it_and_the_priorbake_that_reads_it(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    _tamper(path, "priors/p", "3.2")
    me = priorbake.__version__
    with pytest.raises(VersionError) as err:
        open_cache(path).prior("p")
    assert str(err.value) == (
        f"{path / 'priors' / 'p'}: prior format version 3.2 (written by priorbake {me}) is newer "
        f"than this priorbake {me} reads (format 1.x); upgrade priorbake to {me} or later"
    )


def test_older_version_without_migration_refused(tmp_path, scene, monkeypatch):
    monkeypatch.delitem(versions._MIGRATIONS, ("root", 0))
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    _tamper(path, ".", "0.9")
    with pytest.raises(VersionError) as err:
        open_cache(path)
    assert str(err.value) == (
        f"{path}: cache format version 0.9 is older than this priorbake reads (1.x) and no "
        f"migration exists (read it with priorbake {priorbake.__version__}); rebake the scene "
        "with `priorbake run --force`"
    )


def test_damaged_version_named(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    _tamper(path, "priors/p", "one")
    with pytest.raises(VersionError) as err:
        open_cache(path)
    assert str(err.value) == (
        f"{path / 'priors' / 'p'}: cache format version 'one' is not MAJOR.MINOR; the store is damaged"
    )


def test_every_element_is_stamped_by_the_wrapper(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    root = json.loads((path / "zarr.json").read_text())["attributes"]["priorbake"]
    prior = json.loads((path / "priors" / "p" / "zarr.json").read_text())["attributes"][
        "priorbake_prior"
    ]
    for attrs in (root, prior):
        assert attrs["version"] == versions.VERSION
        assert attrs["writer"] == {"name": "priorbake", "version": priorbake.__version__}
    assert (root["format"], prior["format"]) == ("priorbake-cache", "priorbake-prior")


def test_a_1_0_prior_with_a_map_left_out_reads_and_a_writer_completes_it(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    _tamper(path, ".", "1.0")
    meta_path = path / "priors" / "p" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    for key in ("version", "format", "writer"):
        meta["attributes"]["priorbake_prior"].pop(key)
    meta_path.write_text(json.dumps(meta))
    (path / "priors" / "p" / "alignment" / "c" / "1" / "0").unlink()  # 1.0 writers could omit it
    prior = open_cache(path).prior("p")
    assert prior.version == (1, 0) and np.isnan(prior[1].alignment).all()
    with CacheWriter(path, scene) as cw:
        cw.prior("p", ATTRS).finish()
        cw.finish()
    prior = open_cache(path).prior("p")
    assert prior.version == (1, 1) and prior.validate_chunks() == []
    assert np.isnan(prior[1].alignment).all()
