"""The store lock: fcntl.flock, held for the writer's life, released by the kernel."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import socket
import subprocess
import sys

import pytest

from priorbake.cache import CacheWriter
from priorbake.cache.lock import LOCK_NAME, StoreLock
from priorbake.errors import CacheLockedError, InputError
from tests.cache.test_cache import make_scene, write_all
from tests.support.onnx_builders import conv_standin
from tests.support.paths import REPO
from tests.support.processes import cli_process, instant
from tests.support.scenes import write_colmap_scene

HOLD = (
    "import sys, time; from pathlib import Path; from priorbake.cache.lock import StoreLock; "
    "StoreLock(Path(sys.argv[1])).acquire(); print('locked', flush=True); time.sleep(60)"
)


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "scene")


def _holder(store):
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(store)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_lock_held_by_another_process_refused_with_its_pid(tmp_path, scene):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    holder = _holder(path)
    try:
        with pytest.raises(CacheLockedError) as err, CacheWriter(path, scene):
            pass
        assert str(err.value) == (
            f"{path}: locked by a running priorbake (pid {holder.pid} on "
            f"{socket.gethostname()}); wait for it to finish or stop it"
        )
        assert json.loads((path / LOCK_NAME).read_text())["pid"] == holder.pid
    finally:
        holder.kill()
        holder.wait()
    # The kernel released it with the process: no stale lock to clear by hand.
    with CacheWriter(path, scene) as cw:
        assert cw.notes == [] and json.loads((path / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert not (path / LOCK_NAME).exists()


@pytest.mark.parametrize("content", ["", "not json", '{"pid": 1, "host": "elsewhere"}'])
def test_a_lock_file_nobody_holds_is_no_lock(tmp_path, scene, content):
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    (path / LOCK_NAME).write_text(content)
    with CacheWriter(path, scene):
        assert json.loads((path / LOCK_NAME).read_text())["host"] == socket.gethostname()


def test_lock_refused_where_flock_is_unsupported(tmp_path, scene, monkeypatch):
    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(fcntl, "flock", no_flock)
    with pytest.raises(InputError) as err:
        StoreLock(tmp_path / "c.zarr").acquire()
    assert str(err.value) == (
        f"{tmp_path / 'c.zarr'}: the filesystem does not support file locks (flock: "
        f"{os.strerror(errno.ENOLCK)}); put --cache-dir on a local disk"
    )


def test_released_lock_file_unlinked_under_a_waiter_is_not_shared(tmp_path):
    # A waiter that opened the file before its holder unlinked it must not
    # count a lock on the nameless inode as the store's lock.
    store = tmp_path / "c.zarr"
    first = StoreLock(store).acquire()
    stale_fd = os.open(store / LOCK_NAME, os.O_RDWR)
    first.release()
    second = StoreLock(store).acquire()
    fcntl.flock(stale_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the old inode: free, and no lock
    with pytest.raises(CacheLockedError):
        StoreLock(store).acquire()
    os.close(stale_fd)
    second.release()


def test_simultaneous_runs_one_writes_the_other_exits_2(tmp_path):
    # The winner holds the lock for its whole bake (seconds with this
    # stand-in, longer on a loaded machine), far longer than the two starts can differ by.
    write_colmap_scene(tmp_path / "data" / "dtu" / "scan1", n_views=8, size=(160, 120), n_points=60)
    (tmp_path / "models").mkdir()
    conv_standin(tmp_path / "models" / "depth-anything-v2.onnx", width=32, layers=4)
    pairs = 2
    at = instant(4.0 + pairs)
    procs = []
    for k in range(pairs):
        args = ["run", "--model", "depth-anything-v2", "--scene", "dtu/scan1"]
        args += ["--data-root", "data", "--cache-dir", f"cache{k}"]
        args += ["--weights", "models/depth-anything-v2.onnx"]
        procs.append([cli_process(args, tmp_path, at) for _ in range(2)])
    for k, pair in enumerate(procs):
        results = [(p.wait(timeout=240), *p.communicate()) for p in pair]
        codes = sorted(r[0] for r in results)
        assert codes == [0, 2], results
        loser = next(r for r in results if r[0] == 2)
        store = tmp_path / f"cache{k}" / "dtu" / "scan1.zarr"
        assert (
            loser[2]
            .strip()
            .splitlines()[-1]
            .startswith(
                f"Error: {store.relative_to(tmp_path)}: locked by a running priorbake (pid "
            )
        ), loser
        assert "Traceback" not in loser[2]


def test_sigkill_releases_the_lock(tmp_path, scene):
    path = tmp_path / "c.zarr"
    holder = _holder(path)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with StoreLock(path):
        pass
