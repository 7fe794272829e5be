"""A bake into object storage (moto's S3 server on 127.0.0.1) reads back equal to the local bake."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

from priorbake.cache.reader import open_cache
from priorbake.cli import main
from tests.distributed.conftest import SCENES, assert_stores_equal

pytest.importorskip("s3fs", reason="s3fs is not installed (the 's3' extra)")
moto_server = pytest.importorskip(
    "moto.server", reason="moto[server] is not installed (the 'test-s3' extra)"
)


@pytest.fixture
def s3_bucket(monkeypatch, request):
    """A moto S3 server on 127.0.0.1 (a free port) with an empty bucket; stopped after."""
    import s3fs

    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    for key, value in {
        "AWS_ENDPOINT_URL": f"http://{host}:{port}",
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }.items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("AWS_ENDPOINT_URL_S3", raising=False)
    s3fs.S3FileSystem.clear_instance_cache()
    fs = s3fs.S3FileSystem(endpoint_url=f"http://{host}:{port}")
    # moto keeps its buckets per process, across servers: one bucket per test.
    bucket = "priors-" + "".join(c for c in request.node.name.lower() if c.isalnum())[-40:]
    fs.mkdir(bucket)
    yield f"s3://{bucket}/priors"
    s3fs.S3FileSystem.clear_instance_cache()
    server.stop()


@pytest.mark.parametrize("model", ["vggt"])
def test_bake_into_s3_reads_back_like_the_local_bake(dataset, serial_stores, s3_bucket, model):
    from priorbake.cache.remote import zarr_store

    args = [
        "run",
        "--model",
        model,
        "--scene",
        SCENES[0],
        "--data-root",
        str(dataset["data"]),
        "--cache-dir",
        s3_bucket,
        "--weights",
        str(dataset["weights"][model]),
    ]
    if model == "vggt":
        args += ["--max-frames", "3", "--context", "1"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    url = f"{s3_bucket}/{SCENES[0]}.zarr"
    assert_stores_equal(zarr_store(url, read_only=True), serial_stores[(model, SCENES[0])])
    remote, local = (
        open_cache(url).prior(model),
        open_cache(serial_stores[(model, SCENES[0])]).prior(model),
    )
    assert remote.attrs["status"] == "complete"
    for i in range(len(local)):
        for name in ("depth", "confidence", "normal"):
            a, b = getattr(remote[i], name), getattr(local[i], name)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
    status = CliRunner().invoke(main, ["status", url, "--prior", model])
    assert status.exit_code == 0 and "6/6 views done, complete" in status.output


def test_remote_units_wait_for_the_scene_s_first_unit(dataset, serial_stores, s3_bucket):
    import threading

    from priorbake.cache.remote import zarr_store
    from priorbake.distributed.local import finish_done, run_local
    from priorbake.distributed.plan import BakeRequest, plan_bake

    request = BakeRequest(
        "vggt",
        SCENES[:1],
        s3_bucket,
        str(dataset["data"]),
        str(dataset["weights"]["vggt"]),
        options={"max_frames": 3, "context": 1},
    )
    units = plan_bake(request)
    later: list = []
    waiter = threading.Thread(target=lambda: later.extend(run_local(request, units[1:])))
    waiter.start()  # no lock on object storage: it must not create the store itself
    time.sleep(1.5)
    assert waiter.is_alive() and not later
    first = run_local(request, units[:1])
    waiter.join(timeout=60)
    assert [r.written for r in first + later] == [len(u.write) for u in units]
    finish_done(units, always=True)
    url = f"{s3_bucket}/{SCENES[0]}.zarr"
    assert_stores_equal(zarr_store(url, read_only=True), serial_stores[("vggt", SCENES[0])])


def test_a_unit_that_waited_for_the_store_does_not_create_it_again(dataset, s3_bucket, monkeypatch):
    """A later unit that found no store waits for the first; once the first made it, the
    later one must only read it. Rewriting it would race the first unit's reads of the
    cameras (a CI run once read view sizes of (0, 0) from a half-rewritten ``sizes``)."""
    from priorbake.cache import shared
    from priorbake.cache.remote import zarr_store
    from priorbake.scene import load_scene

    scene = load_scene(SCENES[0], dataset["data"])
    url = f"{s3_bucket}/{SCENES[0]}.zarr"
    stamps = iter(f"2026-01-01T00:00:{s:02d}+00:00" for s in range(60))
    monkeypatch.setattr(shared, "_now", lambda: next(stamps))
    slept = []

    def first_unit_creates_it(seconds):
        # The waiting unit's first poll: the scene's first unit makes the store meanwhile.
        if not slept:
            shared.SharedStore(url, scene, creator=True).open()
        slept.append(seconds)

    monkeypatch.setattr(shared.time, "sleep", first_unit_creates_it)
    later = shared.SharedStore(url, scene, creator=False).open()
    assert len(slept) == 1
    root = zarr.open_group(zarr_store(url, read_only=True), mode="r").attrs["priorbake"]
    assert root["created"] == "2026-01-01T00:00:00+00:00"
    assert root["updated"] == "2026-01-01T00:00:00+00:00"
    np.testing.assert_array_equal(later.info.sizes, [v.size for v in scene.views])


def _run_args(dataset, cache_dir: str) -> list[str]:
    return [
        "run",
        "--model",
        "depth-anything-v2",
        "--scene",
        SCENES[0],
        "--data-root",
        str(dataset["data"]),
        "--cache-dir",
        cache_dir,
        "--weights",
        str(dataset["weights"]["depth-anything-v2"]),
    ]


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_missing_bucket_is_one_line_naming_it(dataset, s3_bucket):
    missing = "s3://priors-no-such-bucket/priors"
    result = CliRunner().invoke(main, _run_args(dataset, missing))
    assert result.exit_code == 2, result.output
    endpoint = __import__("os").environ["AWS_ENDPOINT_URL"]
    assert result.output.splitlines()[-1] == (
        f"Error: {missing}/{SCENES[0]}.zarr/zarr.json: bucket 'priors-no-such-bucket' does not "
        f"exist at {endpoint}; create it or check the URL (and AWS_ENDPOINT_URL)"
    )
    inspect = CliRunner().invoke(main, ["inspect", f"{missing}/{SCENES[0]}.zarr"])
    assert inspect.exit_code == 2
    assert "bucket 'priors-no-such-bucket' does not exist" in inspect.output.splitlines()[-1]


def test_an_endpoint_that_does_not_answer_is_one_line(dataset, monkeypatch):
    pytest.importorskip("s3fs", reason="s3fs is not installed (the 's3' extra)")
    endpoint = f"http://127.0.0.1:{_closed_port()}"  # nothing listens: refused at once
    for key, value in {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_MAX_ATTEMPTS": "1",  # botocore's retries would take ~10 s
    }.items():
        monkeypatch.setenv(key, value)
    result = CliRunner().invoke(main, _run_args(dataset, "s3://priors-unreachable/priors"))
    assert result.exit_code == 2, result.output
    line = result.output.splitlines()[-1]
    assert line.startswith(
        f"Error: s3://priors-unreachable/priors/{SCENES[0]}.zarr/zarr.json: cannot reach the "
        f"object store at {endpoint} (Could not connect to the endpoint URL: "
    ), line
    assert line.endswith(
        "check AWS_ENDPOINT_URL and the network, then rerun the same command (what is written is kept)"
    )
    assert "Traceback" not in result.output


def test_missing_credentials_are_one_line(dataset, s3_bucket, monkeypatch, tmp_path):
    import s3fs

    for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_PROFILE", "AWS_SESSION_TOKEN"):
        monkeypatch.delenv(key, raising=False)
    # No credentials file, and never the instance-metadata address (169.254.169.254).
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    s3fs.S3FileSystem.clear_instance_cache()
    result = CliRunner().invoke(main, _run_args(dataset, s3_bucket))
    assert result.exit_code == 2, result.output
    assert result.output.splitlines()[-1] == (
        f"Error: {s3_bucket}/{SCENES[0]}.zarr/zarr.json: no credentials for object storage "
        f"(Unable to locate credentials); set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY "
        f"(or AWS_PROFILE), then rerun the same command (what is written is kept)"
    )


def test_a_connection_lost_part_way_is_one_line_and_other_errors_pass_through(monkeypatch):
    import click
    from botocore.exceptions import EndpointConnectionError

    from priorbake.cli.common import user_errors

    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    url = "http://127.0.0.1:9/b/s.zarr/priors/p/depth/c/3/0/0"
    with pytest.raises(click.ClickException) as caught:
        with user_errors():
            raise EndpointConnectionError(endpoint_url=url)
    assert caught.value.exit_code == 2
    assert caught.value.message == (
        f"cannot reach the object store at http://127.0.0.1:9 (Could not connect to the endpoint "
        f'URL: "{url}"); check AWS_ENDPOINT_URL and the network, then rerun the same command '
        f"(what is written is kept)"
    )
    with pytest.raises(ZeroDivisionError):
        with user_errors():
            raise ZeroDivisionError("not a storage error")


def test_credentials_that_may_not_read_the_bucket_s_root_still_bake(
    dataset, s3_bucket, monkeypatch
):
    """A policy may grant a prefix and not the bucket itself: the bucket check's denial is
    left to the store's own calls, which here succeed."""
    import s3fs

    from priorbake.cache import remote

    real_info = s3fs.S3FileSystem._info
    bucket = s3_bucket.split("://", 1)[1].split("/", 1)[0]
    denied = []

    async def info(self, path, *args, **kwargs):
        if path.strip("/") == bucket:
            denied.append(path)
            raise PermissionError(13, "Access Denied", path)
        return await real_info(self, path, *args, **kwargs)

    # The async method: fsspec makes each instance's sync `info` from it.
    monkeypatch.setattr(s3fs.S3FileSystem, "_info", info)
    s3fs.S3FileSystem.clear_instance_cache()
    monkeypatch.setattr(remote, "_REACHED", set())
    result = CliRunner().invoke(main, _run_args(dataset, s3_bucket))
    assert result.exit_code == 0, result.output
    assert denied
    status = CliRunner().invoke(
        main, ["status", f"{s3_bucket}/{SCENES[0]}.zarr", "--prior", "depth-anything-v2"]
    )
    assert status.exit_code == 0 and "6/6 views done, complete" in status.output
