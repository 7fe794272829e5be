"""The Ray executor on a local Ray (2 CPUs): stores equal serial bakes, a killed worker is retried."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from priorbake.bake.pipeline import bake
from priorbake.distributed.local import finish_done
from priorbake.distributed.plan import BakeRequest, plan_bake
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
from tests.distributed.conftest import SCENES, assert_stores_equal, model_options

ray = pytest.importorskip("ray", reason="ray is not installed (the 'ray' extra)")

from priorbake.distributed.ray_executor import RayOptions, run_ray  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def request(dataset, model, cache, weights=None) -> BakeRequest:
    return BakeRequest(
        model,
        SCENES,
        str(cache),
        str(dataset["data"]),
        str(weights or dataset["weights"][model]),
        options=model_options(model),
        unit_views=2,
    )


def test_ray_bakes_two_scenes_with_both_models(local_ray, dataset, serial_stores, tmp_path):
    for model in ("depth-anything-v2", "vggt"):
        req = request(dataset, model, tmp_path / model)
        units = plan_bake(req)
        seen = []
        workers = 2 if model == "vggt" else 1
        results = run_ray(req, units, RayOptions(workers=workers), on_unit=seen.append)
        assert [r.unit for r in results] == [u.key for u in units]
        assert sorted(r.unit for r in seen) == sorted(u.key for u in units)
        assert len({r.worker for r in results}) == workers  # every actor took units
        finish_done(units, always=True)
        for name in SCENES:
            assert_stores_equal(tmp_path / model / f"{name}.zarr", serial_stores[(model, name)])


def _kill_first_unit_worker(units_dir: Path, killed: list, stop: threading.Event) -> None:
    """SIGKILL the process holding the first unit lock that appears (a unit in progress)."""
    while not stop.is_set():
        for lock in sorted(units_dir.glob("*/*/priors/vggt/units/*.lock")):
            try:  # its holder unlinks it on release
                pid = json.loads(lock.read_text())["pid"]
            except (OSError, ValueError):
                continue
            if pid:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
        time.sleep(0.005)


def test_a_killed_worker_is_retried(local_ray, dataset, tmp_path):
    from tests.support.vggt_builders import ConfFn, DepthFn, vggt_model

    # The fixture's model with convolutions on every frame (most of a second per
    # pass), so that the kill lands inside a unit; its serial bake is the reference.
    slow = tmp_path / "slow.onnx"
    vggt_model(
        slow,
        depth=DepthFn(**dataset["depth_fn"]),
        conf=ConfFn(channel=1, scale=3.0, offset=0.0),
        pose_enc="identity",
        work_layers=6,
        work_channels=8,
    )
    req = request(dataset, "vggt", tmp_path / "cache", weights=slow)
    req = BakeRequest(**{**req.__dict__, "scenes": SCENES[:1]})
    units = plan_bake(req)
    killed: list = []
    stop = threading.Event()
    watcher = threading.Thread(
        target=_kill_first_unit_worker, args=(tmp_path / "cache", killed, stop), daemon=True
    )
    watcher.start()
    try:
        results = run_ray(req, units, RayOptions(workers=1))
    finally:
        stop.set()
        watcher.join()
    assert len(killed) == 1
    assert all(not r.worker.endswith(f":{killed[0]}") for r in results)
    finish_done(units, always=True)
    serial = tmp_path / "serial.zarr"
    model = load_model("vggt", weights=slow, options=model_options("vggt"))
    bake(load_scene("dtu/scan1", dataset["data"]), model, serial)
    assert_stores_equal(tmp_path / "cache" / "dtu" / "scan1.zarr", serial)


def test_unreachable_address_is_one_line(dataset, tmp_path):
    import socket

    from click.testing import CliRunner

    from priorbake.cli import main

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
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
            "ray",
            "--ray-address",
            f"127.0.0.1:{port}",
        ],
    )
    assert result.exit_code == 2
    assert result.output.splitlines()[-1] == (
        f"Error: --ray-address 127.0.0.1:{port}: cannot reach a Ray cluster there "
        "(Connection refused); start one with `ray start --head` or check the address"
    )


def test_more_workers_than_the_cluster_fits_still_end(local_ray, dataset, tmp_path):
    """Three 1-CPU actors on 2 CPUs: the third is never placed, and must hold no unit
    (a unit handed to it waited forever)."""
    req = request(dataset, "depth-anything-v2", tmp_path / "c")
    units = plan_bake(req)
    assert len(units) >= 3
    done: list = []
    worker = threading.Thread(
        target=lambda: done.extend(run_ray(req, units, RayOptions(workers=3, cpus_per_worker=1)))
    )
    worker.start()
    worker.join(timeout=240)
    assert not worker.is_alive(), "the bake waited on an actor the cluster cannot place"
    assert [r.unit for r in done] == [u.key for u in units]
    assert len({r.worker for r in done}) <= 2


def test_an_actor_the_cluster_cannot_place_is_one_line(local_ray, dataset, tmp_path, monkeypatch):
    from priorbake.distributed import ray_executor
    from priorbake.errors import InputError

    monkeypatch.setattr(ray_executor, "START_WAIT_S", 2.0)
    req = request(dataset, "depth-anything-v2", tmp_path / "c")
    units = plan_bake(req)
    with pytest.raises(InputError) as caught:
        run_ray(req, units, RayOptions(workers=1, gpus_per_worker=1))
    assert str(caught.value) == (
        "no Ray worker started in 2 s: the cluster cannot place an actor of --cpus-per-worker 1 "
        "--gpus-per-worker 1 (it has CPU 2); lower them or add nodes"
    )


def test_a_worker_that_cannot_open_the_model_is_priorbake_s_one_line(local_ray, dataset, tmp_path):
    from priorbake.errors import InputError

    missing = tmp_path / "missing.onnx"
    req = request(dataset, "depth-anything-v2", tmp_path / "c", weights=missing)
    units = plan_bake(req)
    with pytest.raises(InputError) as caught:
        run_ray(req, units, RayOptions(workers=1))
    assert str(caught.value) == (
        f"weights not found: {missing}; put the ONNX file there or pass --weights (see "
        "`priorbake models --guide`)"
    )
