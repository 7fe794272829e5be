"""The SLURM executor's job array, run by submitit's LocalExecutor: 3 shards, one requeued."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from priorbake.distributed.plan import BakeRequest
from priorbake.distributed.slurm import SlurmOptions, submit_shards
from tests.distributed.conftest import SCENES, assert_stores_equal, model_options

submitit = pytest.importorskip("submitit", reason="submitit is not installed (the 'slurm' extra)")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def local_executor(tmp_path, monkeypatch):
    # The array tasks are fresh Pythons: they import this checkout.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    executor = submitit.LocalExecutor(folder=str(tmp_path / "logs"), max_num_timeout=2)
    executor.update_parameters(timeout_min=5, signal_delay_s=1)
    return executor


def test_three_shards_give_the_serial_stores(dataset, serial_stores, tmp_path, local_executor):
    request = BakeRequest(
        "vggt",
        SCENES,
        str(tmp_path / "cache"),
        str(dataset["data"]),
        str(dataset["weights"]["vggt"]),
        options=model_options("vggt"),
    )
    lines, _ = submit_shards(request, SlurmOptions(shards=3), executor=local_executor)
    assert lines[0].startswith("submitted 3 array tasks")
    assert [line.split(":")[0] for line in lines if line.startswith("shard")] == [
        "shard 1/3",
        "shard 2/3",
        "shard 3/3",
    ]
    finished = {line.split()[1] for line in lines if line.strip().startswith("finished")}
    # Each store is finished by a task that saw all its views done (maybe more than one).
    assert finished == {str(tmp_path / "cache" / f"{name}.zarr") for name in SCENES}
    for name in SCENES:
        assert_stores_equal(tmp_path / "cache" / f"{name}.zarr", serial_stores[("vggt", name)])


def test_a_preempted_shard_is_requeued_and_resumes(dataset, tmp_path, local_executor):
    from priorbake.bake.pipeline import bake
    from priorbake.models.registry import load_model
    from priorbake.scene import load_scene
    from tests.support.vggt_builders import ConfFn, DepthFn, vggt_model

    slow = tmp_path / "slow.onnx"  # most of a second per pass
    vggt_model(
        slow,
        depth=DepthFn(**dataset["depth_fn"]),
        conf=ConfFn(channel=1, scale=3.0, offset=0.0),
        pose_enc="identity",
        work_layers=6,
    )
    request = BakeRequest(
        "vggt",
        SCENES[:1],
        str(tmp_path / "cache"),
        str(dataset["data"]),
        str(slow),
        options=model_options("vggt"),
    )
    # One task with the whole scene's 3 units: preempted once its first unit is done.
    lines, (job,) = submit_shards(
        request, SlurmOptions(shards=1), executor=local_executor, wait=False
    )
    assert lines[0].startswith("submitted 1 array tasks")
    records = tmp_path / "cache" / "dtu" / "scan1.zarr" / "priors" / "vggt" / "units"
    deadline = time.monotonic() + 60
    while not list(records.glob("*.json")) and time.monotonic() < deadline:
        time.sleep(0.01)
    # What SLURM sends the task before preempting it or at its time limit (USR2
    # here), to the process running the units (its pid is in the unit locks).
    pid = None
    while pid is None and time.monotonic() < deadline:  # between units no lock is held
        for lock in records.glob("*.lock"):
            try:
                pid = json.loads(lock.read_text())["pid"]
            except (OSError, ValueError):
                continue
        time.sleep(0.005)
    os.kill(pid, submitit.local.local.LocalJobEnvironment._usr_sig())
    report = job.result()
    assert report["skipped"] >= 1 and report["written"] >= 1
    assert report["skipped"] + report["written"] == 6
    assert "Requeued" in (job.stderr() or "") + (job.stdout() or "")
    serial = tmp_path / "serial.zarr"
    bake(
        load_scene("dtu/scan1", dataset["data"]),
        load_model("vggt", weights=slow, options=model_options("vggt")),
        serial,
    )
    assert_stores_equal(tmp_path / "cache" / "dtu" / "scan1.zarr", serial)


def test_no_slurm_here_is_one_line(dataset, tmp_path, monkeypatch):
    from click.testing import CliRunner

    from priorbake.cli import main

    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch on it
    result = CliRunner().invoke(
        main,
        [
            "run",
            "--model",
            "depth-anything-v2",
            "--scene",
            "dtu/scan1",
            "--data-root",
            str(dataset["data"]),
            "--weights",
            str(dataset["weights"]["depth-anything-v2"]),
            "--cache-dir",
            str(tmp_path),
            "--executor",
            "slurm",
        ],
    )
    assert result.exit_code == 2
    assert result.output.splitlines()[-1] == (
        "Error: --executor slurm: no SLURM here (sbatch is not on PATH); submit from a login "
        "node, or run `priorbake run --shard K/N` in your own job script"
    )


def test_why_a_task_failed_is_said_before_the_error(dataset, tmp_path, local_executor):
    """Each failed task's reason comes first (it is in its log too); the error is last."""
    from priorbake.errors import InputError

    missing = tmp_path / "missing.onnx"
    request = BakeRequest(
        "depth-anything-v2", SCENES[:1], str(tmp_path / "cache"), str(dataset["data"]), str(missing)
    )
    said: list[str] = []
    with pytest.raises(InputError) as caught:
        submit_shards(request, SlurmOptions(shards=1), executor=local_executor, on_line=said.append)
    assert said[0].startswith("submitted 1 array tasks")
    assert (
        said[1].startswith("task ")
        and f"failed (priorbake.errors.InputError: weights not found: {missing};" in said[1]
    ), said
    assert str(caught.value) == (
        f"1 of 1 array tasks failed (listed above; their logs are under {tmp_path / 'cache' / '.slurm'}): "
        "fix the cause, then rerun the same command to run what is left"
    )
