"""The command line as a user runs it: exit codes and the one `Error: ...` line."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from priorbake.cli import main
from tests.support.onnx_builders import da2_model
from tests.support.paths import REPO
from tests.support.scenes import write_colmap_scene


@pytest.fixture
def project(tmp_path, monkeypatch):
    """A user's folder: data/dtu/scan1, models/depth-anything-v2.onnx, run from there."""
    info = write_colmap_scene(
        tmp_path / "data" / "dtu" / "scan1",
        n_views=4,
        size=(48, 36),
        image_mode="inverse_depth",
        n_points=100,
    )
    (tmp_path / "models").mkdir()
    da2_model(tmp_path / "models" / "depth-anything-v2.onnx", scale=2.0, offset=0.3)
    monkeypatch.chdir(tmp_path)
    for var in ("PRIORBAKE_DATA", "PRIORBAKE_CACHE", "PRIORBAKE_MODELS"):
        monkeypatch.delenv(var, raising=False)
    return info, tmp_path


#: Holds a store's lock in another process until killed.
HOLD_LOCK = (
    "import sys, time; from pathlib import Path; from priorbake.cache.lock import StoreLock; "
    "StoreLock(Path(sys.argv[1])).acquire(); print('locked', flush=True); time.sleep(60)"
)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def last_line(result) -> str:
    return result.output.strip().splitlines()[-1]


def test_run_then_inspect_with_defaults(project):
    info, root = project
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1")
    assert result.exit_code == 0, result.output
    assert "4 written, 0 already done, 0 failed, 4 in scene" in result.output
    assert (root / "cache" / "dtu" / "scan1.zarr" / "zarr.json").is_file()
    result = run("inspect", "cache/dtu/scan1.zarr", "--validate", "--preview", "scan1.png")
    assert result.exit_code == 0, result.output
    assert (
        "depth-anything-v2: depth-anything-v2 (monocular), 4/4 views done, complete"
        in result.output
    )
    assert "validate: no problems" in result.output
    assert "alignment: 4 views aligned" in result.output
    sheet = cv2.imread(str(root / "scan1.png"))
    assert sheet is not None and sheet.shape[1] == 4 * 240
    report = json.loads(run("inspect", "cache/dtu/scan1.zarr", "--json").output)
    prior = report["priors"]["depth-anything-v2"]
    assert prior["done"] == 4 and prior["arrays"]["depth"]["dtype"] == "float32"
    assert prior["arrays"]["normal"]["shape"] == [4, 36, 48, 3]
    assert prior["confidence"] is None
    # Reading it back as a trainer does.
    import priorbake

    view = priorbake.open_cache("cache/dtu/scan1.zarr").prior("depth-anything-v2")["0000.png"]
    assert view.size == (48, 36) and view.depth.shape == (36, 48)
    small = view.resized(24, 18)
    assert small.depth.shape == (18, 24) and small.normal.shape == (18, 24, 3)
    np.testing.assert_allclose(small.K[0, 0], view.K[0, 0] / 2)
    again = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1")
    assert again.exit_code == 0 and "0 written, 4 already done" in again.output


def test_env_vars_pick_folders(project, monkeypatch):
    info, root = project
    os.rename(root / "models", root / "weights")
    monkeypatch.setenv("PRIORBAKE_MODELS", str(root / "weights"))
    monkeypatch.setenv("PRIORBAKE_CACHE", str(root / "elsewhere"))
    monkeypatch.setenv("PRIORBAKE_DATA", str(root / "data"))
    monkeypatch.chdir(root / "weights")
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1")
    assert result.exit_code == 0, result.output
    assert (root / "elsewhere" / "dtu" / "scan1.zarr").is_dir()


def test_unknown_scene(project):
    info, root = project
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan99")
    assert result.exit_code == 2
    assert last_line(result).startswith("Error: ") and "dtu/scan99" in last_line(result)
    assert "Traceback" not in result.output


def test_missing_weights(project):
    info, root = project
    result = run(
        "run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--weights", "nope.onnx"
    )
    assert result.exit_code == 2
    assert last_line(result).startswith("Error: weights not found: nope.onnx")


def test_weights_not_onnx(project):
    info, root = project
    (root / "bad.onnx").write_text("this is not a model")
    result = run(
        "run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--weights", "bad.onnx"
    )
    assert result.exit_code == 2
    assert last_line(result).startswith("Error: bad.onnx is not an ONNX model")


def test_contract_mismatch(project):
    info, root = project
    da2_model(root / "wrong.onnx", input_name="pixels")
    result = run(
        "run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--weights", "wrong.onnx"
    )
    assert result.exit_code == 2
    line = last_line(result)
    assert (
        line.startswith("Error: ") and "pixels" in result.output and "pixel_values" in result.output
    )


def test_unknown_model_and_foreign_option(project):
    result = run("run", "--model", "midas", "--scene", "dtu/scan1")
    assert result.exit_code == 2
    assert last_line(result) == (
        "Error: --model: unknown model 'midas' (known: depth-anything-v2, depth-anything-v2-metric, "
        "planesweep, stablenormal, vggt); for another single-view model pass --spec FILE"
    )
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--max-frames", "4")
    assert result.exit_code == 2
    assert (
        last_line(result)
        == "Error: --max-frames applies to --model vggt, not depth-anything-v2; drop it"
    )


def test_bad_scale(project):
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--scale", "0")
    assert result.exit_code == 2
    assert last_line(result) == "Error: --scale must be in (0, 1], got 0.0"


def test_missing_image_named_by_model(project):
    info, root = project
    (info.image_dir / info.names[1]).unlink()
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1")
    assert result.exit_code == 2
    assert info.names[1] in last_line(result) and last_line(result).startswith("Error: ")


def test_truncated_image_fails_that_view_and_the_others_bake(project):
    info, root = project
    path = info.image_dir / info.names[2]
    path.write_bytes(path.read_bytes()[:60])  # truncated PNG
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1")
    assert result.exit_code == 1, result.output
    assert last_line(result) == (
        "Error: 1 of 4 views failed (listed above; the others are written): fix the cause and "
        "rerun to retry them"
    )
    assert "Traceback" not in result.output
    import priorbake

    prior = priorbake.open_cache("cache/dtu/scan1.zarr").prior("depth-anything-v2")
    assert prior.done.tolist() == [True, True, False, True]
    reason = f"{path}: the image file is truncated or corrupt; re-extract or re-download it"
    assert prior.attrs["failed"] == {info.names[2]: reason}
    assert prior.attrs["status"] == "partial"


def test_locked_cache(project):
    info, root = project
    assert run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1").exit_code == 0
    store = root / "cache" / "dtu" / "scan1.zarr"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(store)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--force")
        assert result.exit_code == 2
        assert last_line(result) == (
            f"Error: {Path('cache/dtu/scan1.zarr')}: locked by a running priorbake (pid "
            f"{holder.pid} on {socket.gethostname()}); wait for it to finish or stop it"
        )
    finally:
        holder.kill()
        holder.wait()


def test_dry_run_prints_plan_and_writes_nothing(project):
    info, root = project
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--dry-run")
    assert result.exit_code == 0, result.output
    assert "4 forward passes" in result.output and "pass 1: writes 1 [0000.png]" in result.output
    assert not (root / "cache").exists()


def test_models_lists_weights(project):
    result = run("models")
    assert result.exit_code == 0
    assert "depth-anything-v2" in result.output and "found" in result.output
    assert "ready (no weights)" in result.output


def test_consistency_confidence_for_a_monocular_prior(project):
    info, root = project
    result = run(
        "run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--confidence", "consistency"
    )
    assert result.exit_code == 0, result.output
    assert (
        "consistency confidence in prior 'depth-anything-v2+consistency' (4 views written)"
        in result.output
    )
    import priorbake

    cache = priorbake.open_cache("cache/dtu/scan1.zarr")
    assert cache.priors == ["depth-anything-v2", "depth-anything-v2+consistency"]
    derived = cache.prior("depth-anything-v2+consistency")
    assert derived.attrs["confidence"]["derived"]["method"] == "consistency"
    conf = derived[0].confidence
    assert conf is not None and np.nanmax(conf) == 1.0 and np.nanmin(conf) >= 0.0
    again = run("confidence", "cache/dtu/scan1.zarr", "--prior", "depth-anything-v2")
    assert again.exit_code == 0 and "0 views written, 4 already done" in again.output
    bad = run("confidence", "cache/dtu/scan1.zarr", "--prior", "vggt")
    assert (
        bad.exit_code == 2
        and last_line(bad).startswith("Error: ")
        and "no prior 'vggt'" in last_line(bad)
    )


def test_export_refuses_to_overwrite(project):
    info, root = project
    assert run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1").exit_code == 0
    first = run(
        "export",
        "cache/dtu/scan1.zarr",
        "--prior",
        "depth-anything-v2",
        "--format",
        "npy",
        "--out",
        "exported",
    )
    assert first.exit_code == 0, first.output
    written = sorted(p.name for p in (root / "exported").rglob("*") if p.is_file())
    assert written and "cameras.json" in written
    before = {p: p.stat().st_mtime_ns for p in (root / "exported").rglob("*") if p.is_file()}
    second = run(
        "export",
        "cache/dtu/scan1.zarr",
        "--prior",
        "depth-anything-v2",
        "--format",
        "npy",
        "--out",
        "exported",
    )
    assert second.exit_code == 2
    assert last_line(second).startswith("Error: ") and "pass --overwrite" in last_line(second)
    assert before == {
        p: p.stat().st_mtime_ns for p in (root / "exported").rglob("*") if p.is_file()
    }
    third = run(
        "export",
        "cache/dtu/scan1.zarr",
        "--prior",
        "depth-anything-v2",
        "--format",
        "npy",
        "--out",
        "exported",
        "--overwrite",
    )
    assert third.exit_code == 0


def test_eval_without_ground_truth(project):
    info, root = project
    assert run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1").exit_code == 0
    result = run("eval", "cache/dtu/scan1.zarr", "--prior", "depth-anything-v2")
    assert result.exit_code == 2
    assert last_line(result).startswith("Error: ") and "ground truth" in last_line(result)
    result = run("eval", "cache/dtu/scan1.zarr", "--prior", "vggt")
    assert result.exit_code == 2 and "no prior 'vggt'" in last_line(result)


def test_device_fallback_is_said(project):
    # DirectML exists only in Windows builds of onnxruntime, so Linux always falls back.
    result = run("run", "--model", "depth-anything-v2", "--scene", "dtu/scan1", "--device", "dml")
    assert result.exit_code == 0, result.output
    assert "note: dml requested" in result.output and "CPUExecutionProvider" in result.output


USER_SPEC = """
spec_version = 1
name = "my-metric"
kind = "monocular"

[input]
names = ["rgb"]
layout = "nchw"
channels = "rgb"
range = [0, 1]

[input.size]
mode = "resize"
long_side = 64
multiple_of = 8

[[outputs]]
names = ["metric_depth"]
ranks = [4]
kind = "metric_depth"
"""


def test_user_spec_model_runs_under_its_own_name(project):
    from tests.support.onnx_builders import OutputSlice, channel_model

    info, root = project
    (root / "my.toml").write_text(USER_SPEC)
    channel_model(
        root / "models" / "my-metric.onnx",
        input_name="rgb",
        outputs=[OutputSlice("metric_depth", (0, 1), scale=4.0, offset=1.0)],
        batch="b",
    )
    result = run("run", "--model", "my-metric", "--spec", "my.toml", "--scene", "dtu/scan1")
    assert result.exit_code == 0, result.output
    import priorbake

    prior = priorbake.open_cache("cache/dtu/scan1.zarr").prior("my-metric")
    assert prior.attrs["depth"]["kind"] == "metric" and prior.attrs["options"]["spec"].endswith(
        "my.toml"
    )
    assert prior.attrs["depth"]["aligned"] == "sparse"
    (root / "bad.toml").write_text(USER_SPEC.replace('kind = "metric_depth"', 'kind = "height"'))
    bad = run("run", "--model", "my-metric", "--spec", "bad.toml", "--scene", "dtu/scan1")
    assert bad.exit_code == 2
    assert "outputs[0].kind" in last_line(bad) and last_line(bad).startswith("Error: spec ")
