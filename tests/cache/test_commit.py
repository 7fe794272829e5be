"""Commit last: a kill at any instant leaves the old state or the new; a refused run writes nothing."""

from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from priorbake.cache import CacheWriter, open_cache
from priorbake.cache.lock import LOCK_NAME
from priorbake.errors import InputError
from tests.cache.test_cache import ATTRS, make_scene, maps_for
from tests.support.crashes import Killed, killed_at

TIMESTAMPS = {"created", "updated"}


def bake(path, scene, attrs=ATTRS, *, force=False, seed=0, views=None):
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", attrs, has_confidence=True, force=force)
        for i in range(len(scene.views)) if views is None else views:
            if not pw.done[i]:
                pw.write_view(i, **maps_for(scene.views[i], i + seed), state={"method": "sparse"})
        status = pw.finish()
        cw.finish()
    return status


def snapshot(path: Path) -> dict:
    """Every array's values and every attribute except timestamps."""
    out = {}
    cache = open_cache(path)
    out["root"] = {k: v for k, v in cache.attrs.items() if k not in TIMESTAMPS}
    for name in cache.priors:
        prior = cache.prior(name)
        out[name] = {k: v for k, v in prior.attrs.items() if k not in TIMESTAMPS}
        for i in range(len(prior)):
            view = prior[i]
            for key in ("depth", "depth_model", "confidence", "normal", "alignment"):
                value = getattr(view, key)
                out[(name, i, key)] = None if value is None else value.tobytes()
        out[(name, "method")] = list(prior.state("method"))
    return out


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "scene")


def test_a_kill_at_every_step_of_store_and_prior_creation_then_a_rerun_completes(tmp_path, scene):
    reference = tmp_path / "ref.zarr"
    with killed_at(None) as calls:
        bake(reference, scene, views=[])
    steps = calls[0]
    assert steps >= 8
    bake(reference, scene)
    expected = snapshot(reference)
    for k in range(1, steps + 1):
        path = tmp_path / f"k{k}.zarr"
        with pytest.raises(Killed), killed_at(k):
            bake(path, scene, views=[])
        with contextlib.suppress(InputError):  # before the commit there is no cache yet
            assert open_cache(path).priors in ([], ["p"])
        assert bake(path, scene) == "complete"
        assert snapshot(path) == expected, k
        assert not (path / ".staging").exists()


def test_an_interrupted_force_rebake_leaves_the_old_prior_readable(tmp_path, scene):
    other = {**ATTRS, "options": {"max_frames": 8}}
    reference = tmp_path / "ref.zarr"
    bake(reference, scene)
    before = snapshot(reference)
    with killed_at(None) as calls:
        bake(reference, scene, other, force=True, seed=10)
    after = snapshot(reference)
    assert after != before
    steps = calls[0]
    # Every step of the swap at the end, a sample of the view writes before it
    # (bench/faults.py kills at every step).
    for k in sorted(set(range(1, steps - 8, 7)) | set(range(steps - 8, steps + 1))):
        path = tmp_path / f"k{k}.zarr"
        bake(path, scene)
        with pytest.raises(Killed), killed_at(k):
            bake(path, scene, other, force=True, seed=10)
        assert snapshot(path) in (before, after), k  # the old prior, or the new whole
        assert bake(path, scene, other, force=True, seed=10) == "complete"
        assert snapshot(path) == after, k


def test_force_never_touches_another_prior(tmp_path, scene):
    path = tmp_path / "c.zarr"
    bake(path, scene)
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("q", ATTRS)
        pw.write_view(0, depth=np.ones((6, 8), np.float32))
        pw.finish()
        cw.finish()
    q = (path / "priors" / "q" / "depth" / "c" / "0" / "0" / "0").read_bytes()
    bake(path, scene, {**ATTRS, "options": {"max_frames": 8}}, force=True)
    assert open_cache(path).priors == ["p", "q"]
    assert (path / "priors" / "q" / "depth" / "c" / "0" / "0" / "0").read_bytes() == q


def _metadata(path: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(path.rglob("zarr.json"))}


def test_a_refused_run_writes_nothing_and_names_only_the_keys_that_differ(tmp_path, scene):
    path = tmp_path / "c.zarr"
    bake(path, scene)
    before = _metadata(path)
    other = {
        **ATTRS,
        "options": {"max_frames": 8, "context": None},
        "preprocess": {"mode": "pad"},
    }
    with pytest.raises(InputError) as err:
        bake(path, scene, other)
    assert str(err.value) == (
        f"{path}: prior 'p' was written with other options (options.context None in the cache, "
        "None now; options.max_frames 4 in the cache, 8 now); pass --force to rebake it, or "
        "--name to keep both"
    ).replace("options.context None in the cache, None now; ", "")
    assert _metadata(path) == before
    assert not (path / LOCK_NAME).exists()


def test_a_changed_scale_is_refused_with_the_reason_and_what_force_would_drop(tmp_path, scene):
    path = tmp_path / "c.zarr"
    bake(path, scene)
    before = _metadata(path)
    with pytest.raises(InputError) as err, CacheWriter(path, scene, scale=0.5):
        pass
    assert str(err.value) == (
        f"{path}: it stores maps at --scale 1.0, not 0.5, and the cameras of every prior in it "
        "are at that scale; --force would drop its priors p; or pass another --cache-dir"
    )
    assert _metadata(path) == before


def test_stale_temporary_files_are_removed_when_a_store_is_opened_for_writing(tmp_path, scene):
    path = tmp_path / "c.zarr"
    bake(path, scene)
    chunk_dir = path / "priors" / "p" / "depth" / "c" / "0" / "0"
    leftovers = [
        chunk_dir / ".0.12345.tmp",
        path / "priors" / "p" / "zarr.abc123.partial",
        path / ".staging" / "priors" / "p" / "zarr.json",
    ]
    for leftover in leftovers:
        leftover.parent.mkdir(parents=True, exist_ok=True)
        leftover.write_bytes(b"half")
    with CacheWriter(path, scene):
        pass
    assert not any(p.exists() for p in leftovers) and not (path / ".staging").exists()
    assert open_cache(path).prior("p").done.all()


def test_a_reader_during_creation_gets_one_line(tmp_path, scene):
    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene):
        shutil.rmtree(path / "cameras")  # as if the store were still uncommitted
        (path / "zarr.json").unlink()
        with pytest.raises(InputError) as err:
            open_cache(path)
        holder = json.loads((path / LOCK_NAME).read_text())
    assert str(err.value) == (
        f"{path}: the cache is being created by a running priorbake (pid {holder['pid']} on "
        f"{holder['host']}); open it when that run has finished"
    )


def test_a_simulated_kill_leaves_no_zarr_write_landing_after_it(tmp_path, monkeypatch):
    """A Killed raised in one of zarr's concurrent chunk writes reaches the caller
    while zarr's IO thread goes on with the others, where a real kill stops them
    all; killed_at waits for them (store.settle_io), so that no write lands while
    a rerun removes what the kill left."""
    import os
    import time

    import zarr
    from zarr.storage import _local

    real_put = _local._put

    def slow_put(path, value, exclusive=False):
        time.sleep(0.05)
        return real_put(path, value, exclusive)

    array = zarr.create_array(str(tmp_path / "a"), shape=(16,), chunks=(1,), dtype="f8")
    monkeypatch.setattr(_local, "_put", slow_put)
    with pytest.raises(Killed), killed_at(1):
        array[...] = np.arange(16.0)
    chunks = tmp_path / "a" / "c"
    landed = sorted(os.listdir(chunks))
    assert 0 < len(landed) < 32  # some chunks and partial files, not all 16 chunks
    time.sleep(0.3)
    assert sorted(os.listdir(chunks)) == landed


def test_a_writer_stopped_by_a_failed_zarr_write_lets_its_other_writes_land_before_it_unlocks(
    tmp_path, scene, monkeypatch
):
    """A full disk fails one of zarr's concurrent chunk writes while the others go
    on in zarr's IO thread. The writer waits for them (store.settle_io) before it
    drops its staging folder and releases the lock: none lands after that, and
    the next writer completes."""
    import errno
    import time

    import zarr
    from zarr.storage import _local

    from priorbake.cache import lock as lock_module

    path = tmp_path / "c.zarr"
    bake(path, scene, views=[])
    real_put, real_release = _local._put, lock_module.StoreLock.release
    seen_at_release = []

    def files():  # but the lock file, which release() removes
        return sorted(str(p) for p in path.rglob("*") if p.name != LOCK_NAME)

    def failing_put(target, value, exclusive=False):
        if "/extra/c/" in str(target):
            if str(target).endswith("/c/0"):
                raise OSError(errno.ENOSPC, "No space left on device", str(target))
            time.sleep(0.05)  # the writes beside the failed one are still going
        return real_put(target, value, exclusive)

    def release(self):
        seen_at_release.append(files())
        real_release(self)

    monkeypatch.setattr(lock_module.StoreLock, "release", release)
    with pytest.raises(OSError, match="No space left"), CacheWriter(path, scene):
        extra = zarr.create_array(str(path / "extra"), shape=(16,), chunks=(1,), dtype="f8")
        monkeypatch.setattr(_local, "_put", failing_put)
        extra[...] = np.arange(1.0, 17.0)  # no chunk equals the fill value, so each is written
    time.sleep(0.3)
    after = files()
    assert seen_at_release == [after]
    assert 0 < sum("/extra/c/" in p for p in after) < 16
    monkeypatch.setattr(_local, "_put", real_put)
    assert bake(path, scene) == "complete"
