"""Every fault is one line: OSErrors, signals, bad images, a scale too small."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import priorbake
from priorbake.cli import main
from priorbake.scene import load_scene
from tests.support.onnx_builders import conv_standin, da2_model
from tests.support.paths import REPO
from tests.support.scenes import write_colmap_scene

RUN = ["run", "--model", "depth-anything-v2", "--scene", "dtu/scan1"]
STORE = "cache/dtu/scan1.zarr"


@pytest.fixture
def project(tmp_path, monkeypatch):
    info = write_colmap_scene(
        tmp_path / "data" / "dtu" / "scan1", n_views=4, size=(48, 36), n_points=100
    )
    (tmp_path / "models").mkdir()
    da2_model(tmp_path / "models" / "depth-anything-v2.onnx", scale=2.0, offset=0.3)
    monkeypatch.chdir(tmp_path)
    for var in ("PRIORBAKE_DATA", "PRIORBAKE_CACHE", "PRIORBAKE_MODELS"):
        monkeypatch.delenv(var, raising=False)
    return info, tmp_path


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def last_line(result) -> str:
    return result.output.strip().splitlines()[-1]


def leftovers(root):
    return [
        p for p in root.rglob("*") if p.name.endswith((".tmp", ".partial")) or p.name == ".staging"
    ]


def test_a_full_disk_is_one_line_and_keeps_the_views_written(project, monkeypatch):
    info, root = project
    from priorbake.cache import store

    real = store.ChunkWriter.write
    calls = [0]

    def write(self, index, data):
        if index == 2 and self.root.name == "depth":
            path = self.path(index).with_name(f".{self.path(index).name}.1.tmp")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"half")  # what a full disk leaves...
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        calls[0] += 1
        return real(self, index, data)

    monkeypatch.setattr(store.ChunkWriter, "write", write)
    result = run(*RUN)
    assert result.exit_code == 2, result.output
    chunk = root / STORE / "priors" / "depth-anything-v2" / "depth" / "c" / "2" / "0" / ".0.1.tmp"
    assert last_line(result) == (
        f"Error: {chunk.relative_to(root)}: {os.strerror(errno.ENOSPC)}; the disk is full: free "
        "space, then rerun the same command to resume (the views already written are kept)"
    )
    assert "Traceback" not in result.output
    monkeypatch.setattr(store.ChunkWriter, "write", real)
    chunk.unlink()  # ...until the next open cleans it: shown by the rerun below
    done = priorbake.open_cache(STORE).prior("depth-anything-v2").done
    assert done.tolist() == [True, True, False, False]
    again = run(*RUN)
    assert again.exit_code == 0 and "resuming: 2 views already done" in again.output
    assert leftovers(root / "cache") == []


def test_a_read_only_cache_dir_is_one_line(project, monkeypatch):
    info, root = project
    from priorbake.cache import lock

    def read_only(path, *args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(lock.os, "open", read_only)
    result = run(*RUN)
    assert result.exit_code == 2
    assert last_line(result) == (
        f"Error: {STORE}/priorbake.lock: {os.strerror(errno.EROFS)}; the file system is read-only: "
        "pass a writable --cache-dir (the views already written are kept)"
    )


def test_a_garbled_jpeg_fails_its_view_the_others_bake(project):
    info, root = project
    path = info.image_dir / info.names[1]
    pixels = cv2.imread(str(path))
    ok, encoded = cv2.imencode(".jpg", pixels)
    data = bytearray(encoded.tobytes())
    sos = data.find(b"\xff\xda")
    middle = (sos + len(data)) // 2
    data[middle : middle + 64] = np.random.default_rng(1).integers(0, 256, 64, np.uint8).tobytes()
    path.write_bytes(bytes(data))  # JPEG bytes: decoded by content, whatever the name
    assert cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_UNCHANGED) is not None
    result = run(*RUN)
    assert result.exit_code == 1, result.output
    prior = priorbake.open_cache(STORE).prior("depth-anything-v2")
    assert prior.done.tolist() == [True, False, True, True]
    reason = prior.attrs["failed"][info.names[1]]
    assert reason.startswith(f"{path}: the JPEG data is corrupt (libjpeg: Corrupt JPEG data")
    assert list(prior.state("failure_code")) == [0, 2, 0, 0]


def test_jpeg_pixels_equal_opencvs(tmp_path):
    from priorbake.scene.images import decode_image

    rng = np.random.default_rng(0)
    rgb = cv2.GaussianBlur((rng.random((60, 80, 3)) * 255).astype(np.uint8), (0, 0), 2)
    for name, image in (("c.jpg", rgb), ("g.jpg", rgb[:, :, 0].copy())):
        cv2.imwrite(str(tmp_path / name), image)
        expected = cv2.imread(str(tmp_path / name), cv2.IMREAD_UNCHANGED)
        if expected.ndim == 3:
            expected = expected[:, :, ::-1]
        np.testing.assert_array_equal(decode_image(tmp_path / name), expected)


def test_a_scale_too_small_is_refused_up_front(project):
    info, root = project
    result = run(*RUN, "--scale", "1e-4")
    assert result.exit_code == 2
    assert last_line(result) == (
        f"Error: --scale 0.0001 makes the maps of {info.names[0]} 1x1 pixels, smaller than the 16 "
        "pixels a side a prior needs; pass --scale 0.444 or more"
    )
    assert not (root / "cache").exists()


def _cli(args, cwd):
    return subprocess.Popen(
        [sys.executable, "-m", "priorbake", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )


def _wait_for_mapping(proc: subprocess.Popen, name: str, timeout: float = 30.0) -> None:
    """Wait until a shared object whose path contains ``name`` is mapped into ``proc``."""
    deadline = time.monotonic() + timeout
    maps = Path(f"/proc/{proc.pid}/maps")
    while time.monotonic() < deadline:
        try:
            if name in maps.read_text():
                return
        except OSError:
            pass
        if proc.poll() is not None:
            pytest.fail(f"the command ended before it loaded {name}: {proc.stderr.read()}")
        time.sleep(0.002)
    pytest.fail(f"{name} not loaded after {timeout} s")


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_in_the_first_instant_is_one_line(tmp_path, sig, code):
    # The imports and the scene's loading, long before the bake. (The interpreter's
    # own start-up, the first ~0.1 s, runs no code of priorbake's.)
    write_colmap_scene(tmp_path / "data" / "dtu" / "scan1", n_views=3, size=(32, 24), n_points=50)
    conv_standin(tmp_path / "slow.onnx", width=16, layers=2)
    proc = _cli([*RUN, "--data-root", "data", "--weights", "slow.onnx"], tmp_path)
    # Not a fixed delay: on a loaded machine 0.5 s can still be the interpreter's
    # start-up. numpy's extension appears in the process's maps while the command
    # line is being imported, after the entry point's handlers are in place.
    _wait_for_mapping(proc, "_multiarray_umath")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    word = "terminated (SIGTERM)" if sig == signal.SIGTERM else "interrupted"
    assert err.strip().splitlines()[-1] == (
        f"Error: {word}; the views written so far are kept: rerun the same command to resume"
    )
    assert "Traceback" not in err and "Aborted" not in err


def test_sigterm_mid_bake_keeps_the_views_and_resumes(tmp_path):
    write_colmap_scene(
        tmp_path / "data" / "dtu" / "scan1", n_views=10, size=(160, 120), n_points=100
    )
    conv_standin(tmp_path / "slow.onnx", width=16, layers=2)
    args = [*RUN, "--data-root", "data", "--weights", "slow.onnx"]
    proc = _cli(args, tmp_path)
    store = tmp_path / STORE
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if priorbake.open_cache(store).prior("depth-anything-v2").done.sum() >= 2:
                break
        except Exception:
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "Stack trace" not in err and "SIGTERM" in err.splitlines()[-1]
    n_done = int(priorbake.open_cache(store).prior("depth-anything-v2").done.sum())
    assert 2 <= n_done < 10
    again = _cli(args, tmp_path)
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0 and f"resuming: {n_done} views already done" in err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_after_the_command_is_done_keeps_its_exit_code(tmp_path, sig):
    """A signal that lands in the interpreter's teardown, after the command's work and
    lines are out (~0.15 s after a bake, when CPython has put the default action back
    for handled signals), is ignored: the exit code is the command's, with no traceback.
    The teardown is reached through atexit, which runs inside it."""
    code = (
        "import atexit, os, signal, sys, time\n"
        f"atexit.register(lambda: (os.kill(os.getpid(), {int(sig)}), time.sleep(0.3)))\n"
        "sys.argv = ['priorbake', 'models']\n"
        "from priorbake.entry import main\n"
        "main()\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr
    assert "depth-anything-v2" in proc.stdout


def test_a_truncated_image_fixed_then_rerun_bakes_that_view(project):
    """The failure says "fix the cause and rerun": the rerun must then not be refused,
    though the fixed file has another size (the scene's images digest counts bytes)."""
    info, root = project
    path = info.image_dir / info.names[2]
    good = path.read_bytes()
    path.write_bytes(good[:300])
    failed = run(*RUN)
    assert failed.exit_code == 1, failed.output
    assert last_line(failed) == (
        "Error: 1 of 4 views failed (listed above; the others are written): fix the cause and "
        "rerun to retry them"
    )
    path.write_bytes(good)
    again = run(*RUN)
    assert again.exit_code == 0, again.output
    prior = priorbake.open_cache(STORE).prior("depth-anything-v2")
    assert prior.done.all() and prior.attrs["status"] == "complete"
    assert (
        priorbake.open_cache(STORE).scene["images_digest"]
        == load_scene(root / "data" / "dtu" / "scan1").images_digest()
    )
