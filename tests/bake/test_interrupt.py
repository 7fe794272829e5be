"""Ctrl-C on a real `priorbake run` process, then a rerun that resumes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

import priorbake
from tests.support.onnx_builders import conv_standin
from tests.support.paths import REPO as REPO_ROOT
from tests.support.scenes import write_colmap_scene

REPO = REPO_ROOT


def _run(args, cwd):
    return subprocess.Popen(
        [sys.executable, "-m", "priorbake", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )


def test_sigint_mid_run_then_resume_gives_the_uninterrupted_result(tmp_path):
    write_colmap_scene(
        tmp_path / "data" / "dtu" / "scan1", n_views=12, size=(160, 120), n_points=150
    )
    conv_standin(tmp_path / "slow.onnx", width=16, layers=2)
    common = [
        "run",
        "--model",
        "depth-anything-v2",
        "--scene",
        "dtu/scan1",
        "--data-root",
        "data",
        "--weights",
        "slow.onnx",
    ]
    whole = _run([*common, "--cache-dir", "whole"], tmp_path)
    assert whole.wait(timeout=300) == 0, whole.stderr.read()

    proc = _run([*common, "--cache-dir", "split"], tmp_path)
    store = tmp_path / "split" / "dtu" / "scan1.zarr"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            done = int(priorbake.open_cache(store).prior("depth-anything-v2").done.sum())
        except Exception:  # the store is being created
            done = 0
        if done >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, out + err
    assert err.strip().splitlines()[-1] == (
        "Error: interrupted; the views written so far are kept: rerun the same command to resume"
    )
    partial = priorbake.open_cache(store).prior("depth-anything-v2")
    n_done = int(partial.done.sum())
    assert 2 <= n_done < 12 and not (store / "priorbake.lock").exists()

    resumed = _run([*common, "--cache-dir", "split"], tmp_path)
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert f"resuming: {n_done} views already done" in err
    a = priorbake.open_cache(tmp_path / "whole" / "dtu" / "scan1.zarr").prior("depth-anything-v2")
    b = priorbake.open_cache(store).prior("depth-anything-v2")
    assert b.attrs["status"] == "complete"
    for i in range(12):
        for key in ("depth", "depth_model", "normal", "alignment"):
            np.testing.assert_array_equal(getattr(a[i], key), getattr(b[i], key))
