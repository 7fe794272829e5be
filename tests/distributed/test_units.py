"""Work units, shards, scene selection and many writers on one store (local executor)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

from priorbake.cache.reader import open_cache
from priorbake.cache.shared import SharedStore
from priorbake.cli import main
from priorbake.derive.consistency import compute_consistency
from priorbake.distributed.local import finish_done, run_local
from priorbake.distributed.plan import BakeRequest, plan_bake
from priorbake.distributed.units import parse_shard, select_shard
from priorbake.errors import CacheLockedError, InputError
from priorbake.models.vggt.windows import plan_windows
from priorbake.scene import expand_scenes, load_scene
from tests.distributed.conftest import SCENES, array_paths, assert_stores_equal, model_options

ROOT = Path(__file__).resolve().parents[2]


def request(dataset, model, cache, **kwargs) -> BakeRequest:
    return BakeRequest(
        model,
        SCENES,
        str(cache),
        str(dataset["data"]),
        str(dataset["weights"][model]),
        options=model_options(model),
        **kwargs,
    )


def test_plan_json_lists_windows_without_weights(dataset):
    result = CliRunner().invoke(
        main,
        [
            "plan",
            "--model",
            "vggt",
            "--scene",
            "dtu/*",
            "--data-root",
            str(dataset["data"]),
            "--max-frames",
            "3",
            "--context",
            "1",
            "--json",
            "--weights",
            "absent.onnx",
        ],
    )
    assert result.exit_code == 0, result.output
    units = [json.loads(line) for line in result.output.splitlines()]
    for name in SCENES:
        scene = load_scene(name, dataset["data"])
        names = [v.name for v in scene.views]
        cams = np.stack([v.cam_from_world for v in scene.views])
        expected = plan_windows(cams, 3, 1, names)
        mine = [u for u in units if u["scene"] == name]
        assert [u["unit"] for u in mine] == [f"{name}:vggt:{k:04d}" for k in range(len(expected))]
        for unit, batch in zip(mine, expected, strict=True):
            assert unit["write"] == [names[i] for i in batch.write]
            assert unit["run"] == [names[i] for i in batch.run]
            assert unit["store"].endswith(f"{name}.zarr")


def test_shards_partition_the_units(dataset):
    units = plan_bake(request(dataset, "depth-anything-v2", "c", unit_views=2))
    assert len(units) == 6
    keys = [[u.key for u in select_shard(units, (k, 4))] for k in range(1, 5)]
    assert sorted(sum(keys, [])) == sorted(u.key for u in units)
    assert keys[0] == [units[0].key, units[4].key]
    assert keys == [
        [
            u.key
            for u in select_shard(
                plan_bake(request(dataset, "depth-anything-v2", "c", unit_views=2)), (k, 4)
            )
        ]
        for k in range(1, 5)
    ]


@pytest.mark.parametrize("text", ["3", "0/4", "5/4", "a/b"])
def test_bad_shard(text):
    with pytest.raises(InputError, match="--shard"):
        parse_shard(text)


def test_scene_selection(dataset, tmp_path):
    listing = tmp_path / "scenes.txt"
    listing.write_text("# a dataset\ndtu/scan2\n\ndtu/scan1  # again\n")
    data = dataset["data"]
    assert expand_scenes(["dtu/*"], None, data) == ["dtu/scan1", "dtu/scan2"]
    assert expand_scenes(["dtu/scan2"], listing, data) == ["dtu/scan2", "dtu/scan1"]
    with pytest.raises(InputError, match=r"--scene 'tnt/\*': no scene folder matches"):
        expand_scenes(["tnt/*"], None, data)
    with pytest.raises(InputError, match="--scenes .*missing.txt: cannot read it"):
        expand_scenes([], tmp_path / "missing.txt", data)
    # One scene in two spellings is one scene.
    assert expand_scenes(["dtu/scan1", str(data / "dtu" / "scan1")], None, data) == ["dtu/scan1"]
    typo = tmp_path / "typo.txt"
    typo.write_text("dtu/scan1\ndtu/scna2\n")
    with pytest.raises(InputError) as caught:
        expand_scenes([], typo, data)
    assert str(caught.value) == (
        f"--scenes {typo} line 2: scene 'dtu/scna2' not found (tried {data / 'dtu' / 'scna2'}, "
        f"dtu/scna2; data root from --data-root); pass --data-root or set PRIORBAKE_DATA to the "
        "folder holding <dataset>/<scene>"
    )


@pytest.mark.parametrize("model", ["depth-anything-v2", "vggt"])
def test_cli_dataset_run_equals_serial(dataset, serial_stores, tmp_path, model):
    args = [
        "run",
        "--model",
        model,
        "--scene",
        "dtu/*",
        "--data-root",
        str(dataset["data"]),
        "--cache-dir",
        str(tmp_path),
        "--weights",
        str(dataset["weights"][model]),
    ]
    if model == "vggt":
        args += ["--max-frames", "3", "--context", "1"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    for name in SCENES:
        store = tmp_path / f"{name}.zarr"
        assert_stores_equal(store, serial_stores[(model, name)])
        prior = open_cache(store).prior(model)
        assert prior.attrs["status"] == "complete"
        serial = open_cache(serial_stores[(model, name)]).prior(model).attrs
        assert prior.attrs["depth"]["alignment"] == serial["depth"]["alignment"]


def test_shards_in_two_processes_at_once_equal_serial(dataset, serial_stores, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    base = [
        sys.executable,
        "-m",
        "priorbake",
        "run",
        "--model",
        "vggt",
        "--scene",
        "dtu/scan1",
        "--data-root",
        str(dataset["data"]),
        "--cache-dir",
        str(tmp_path),
        "--weights",
        str(dataset["weights"]["vggt"]),
        "--max-frames",
        "3",
        "--context",
        "1",
    ]
    procs = [
        subprocess.Popen([*base, "--shard", f"{k}/2"], env=env, stderr=subprocess.PIPE, text=True)
        for k in (1, 2)
    ]
    for proc in procs:
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
    store = tmp_path / "dtu" / "scan1.zarr"
    assert_stores_equal(store, serial_stores[("vggt", "dtu/scan1")])
    result = CliRunner().invoke(main, ["status", str(store), "--prior", "vggt", "--finish"])
    assert result.exit_code == 0 and "6/6 views done, complete" in result.output


def test_unit_lock_excludes_the_same_unit_only(dataset, tmp_path):
    req = request(dataset, "depth-anything-v2", tmp_path, unit_views=3)
    units = [u for u in plan_bake(req) if u.scene_id == "dtu/scan1"]
    store = SharedStore(units[0].store, load_scene("dtu/scan1", dataset["data"]))
    run_local(req, units[1:2])  # makes the store and the group
    with store.open().unit_lock(units[0].prior, units[0].key):
        with pytest.raises(CacheLockedError, match=f"unit {units[0].key} is being baked"):
            run_local(req, units[:1])
        assert run_local(req, units[1:])[0].skipped == 3  # another unit is free (and done)
    assert run_local(req, units[:1])[0].written == 3


def test_unit_run_twice_writes_identical_bytes(dataset, tmp_path):
    req = request(dataset, "vggt", tmp_path)
    units = plan_bake(req)[:2]
    run_local(req, units)
    store = Path(units[0].store)

    def files():
        return {p.relative_to(store): p.read_bytes() for p in store.rglob("*") if p.is_file()}

    before = files()
    for record in (store / "priors" / "vggt" / "units").glob("*.json"):
        record.unlink()  # a unit with no record runs again whole
    again = run_local(req, units)
    assert [r.written for r in again] == [len(u.write) for u in units]
    assert files() == before
    assert run_local(req, units)[0].skipped == len(units[0].write)


def test_finish_derives_the_summary_from_arrays(dataset, serial_stores, tmp_path):
    req = request(dataset, "depth-anything-v2", tmp_path, unit_views=2)
    units = [u for u in plan_bake(req) if u.scene_id == "dtu/scan1"]
    run_local(req, units[:2])
    assert finish_done(units) == {}  # not every view done: left to the last shard
    partial = finish_done(units, always=True)[(units[0].store, "depth-anything-v2")]
    assert (partial["status"], partial["done"]) == ("partial", 4)
    run_local(req, units[2:])
    info = finish_done(units)[(units[0].store, "depth-anything-v2")]
    assert (info["status"], info["done"], info["units"]) == ("complete", 6, 3)
    attrs = open_cache(units[0].store).prior("depth-anything-v2").attrs
    serial = (
        open_cache(serial_stores[("depth-anything-v2", "dtu/scan1")])
        .prior("depth-anything-v2")
        .attrs
    )
    for key in ("depth", "normal", "failed", "status"):
        assert attrs[key] == serial[key]


def test_force_is_refused_over_units(dataset, tmp_path):
    result = CliRunner().invoke(
        main,
        [
            "run",
            "--model",
            "depth-anything-v2",
            "--scene",
            "dtu/*",
            "--data-root",
            str(dataset["data"]),
            "--cache-dir",
            str(tmp_path),
            "--force",
        ],
    )
    assert result.exit_code == 2
    assert "Error: --force applies to a serial bake of one scene" in result.output


def test_ray_not_installed_is_one_line(dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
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
        ],
    )
    assert result.exit_code == 2
    assert result.output.splitlines()[-1] == (
        "Error: --executor ray needs Ray, which is not installed: pip install 'priorbake[ray]'"
    )


def test_status_table_over_every_store(dataset, tmp_path):
    req = request(dataset, "depth-anything-v2", tmp_path, unit_views=2)
    units = plan_bake(req)
    run_local(req, units[:4])  # scan1 whole, scan2 a third
    result = CliRunner().invoke(main, ["status", "--cache-dir", str(tmp_path), "--finish"])
    assert result.exit_code == 1, result.output
    rows = [line.split() for line in result.output.splitlines()[2:]]
    assert rows == [
        [str(tmp_path / "dtu" / "scan1.zarr"), "depth-anything-v2", "6/6", "complete"],
        [str(tmp_path / "dtu" / "scan2.zarr"), "depth-anything-v2", "2/6", "partial"],
    ]


def test_dry_run_over_units_writes_nothing(dataset, tmp_path):
    result = CliRunner().invoke(
        main,
        [
            "run",
            "--model",
            "vggt",
            "--scene",
            "dtu/*",
            "--data-root",
            str(dataset["data"]),
            "--cache-dir",
            str(tmp_path),
            "--max-frames",
            "3",
            "--context",
            "1",
            "--shard",
            "2/2",
            "--dry-run",
            "--weights",
            str(dataset["weights"]["vggt"]),
        ],
    )
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == "3 units over 2 stores, 6 views to write"
    assert [line.split(":")[0].strip() for line in lines[1:]] == [
        "dtu/scan1",
        "dtu/scan2",
        "dtu/scan2",
    ]
    assert not list(tmp_path.iterdir())


def test_a_shard_without_units_says_so(dataset, tmp_path):
    def run_shard(k: int):
        return CliRunner().invoke(
            main,
            [
                "run",
                "--model",
                "depth-anything-v2",
                "--scene",
                "dtu/scan1",
                "--data-root",
                str(dataset["data"]),
                "--cache-dir",
                str(tmp_path),
                "--weights",
                str(dataset["weights"]["depth-anything-v2"]),
                "--shard",
                f"{k}/2",
            ],
        )

    store = tmp_path / "dtu" / "scan1.zarr"
    empty = run_shard(2)  # before shard 1 ran: nothing of the store exists
    assert empty.exit_code == 0, empty.output
    assert empty.output.splitlines()[-2:] == [
        "  this shard had no units (the bake has fewer units than shards)",
        f"  {store} depth-anything-v2: 0/6 done, not started",
    ]
    assert run_shard(1).exit_code == 0
    empty = run_shard(2)
    assert empty.exit_code == 0, empty.output
    assert "other shards still to run" not in empty.output
    assert empty.output.splitlines()[-2:] == [
        "  this shard had no units (the bake has fewer units than shards)",
        f"  {store} depth-anything-v2: 6/6 done, complete",
    ]


def test_consistency_confidence_over_units_equals_serial(dataset, serial_stores, tmp_path):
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
            "--cache-dir",
            str(tmp_path / "units"),
            "--weights",
            str(dataset["weights"]["depth-anything-v2"]),
            "--shard",
            "1/1",
            "--confidence",
            "consistency",
        ],
    )
    assert result.exit_code == 0, result.output
    store = tmp_path / "units" / "dtu" / "scan1.zarr"
    assert result.output.splitlines()[-1] == (
        f"  {store} depth-anything-v2: consistency confidence in prior "
        f"'depth-anything-v2+consistency' (6 views written)"
    )
    serial = tmp_path / "serial.zarr"  # a copy: the session's serial store stays as baked
    shutil.copytree(serial_stores[("depth-anything-v2", "dtu/scan1")], serial)
    compute_consistency(serial, "depth-anything-v2")
    name = "priors/depth-anything-v2+consistency"
    got = array_paths(zarr.open_group(str(store / name), mode="r"))
    want = array_paths(zarr.open_group(str(serial / name), mode="r"))
    assert sorted(got) == sorted(want)
    for key, array in want.items():
        np.testing.assert_array_equal(np.asarray(got[key][...]), np.asarray(array[...]), key)

    def parameters(location):
        derived = open_cache(location).prior("depth-anything-v2+consistency").attrs["confidence"]
        return {k: v for k, v in derived["derived"].items() if k != "source_updated"}  # a time

    assert parameters(store) == parameters(serial)


def test_consistency_over_units_needs_a_local_cache(dataset):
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
            "--cache-dir",
            "s3://bucket/priors",
            "--confidence",
            "consistency",
        ],
    )
    assert result.exit_code == 2
    assert result.output.splitlines()[-1] == (
        "Error: --confidence consistency: the consistency confidence is derived into a local "
        "--cache-dir only; bake into a local folder, or drop the option"
    )


def _run_args(dataset, tmp_path, *more):
    return [
        "run",
        "--model",
        "depth-anything-v2",
        "--scene",
        "dtu/*",
        "--data-root",
        str(dataset["data"]),
        "--cache-dir",
        str(tmp_path / "cache"),
        "--weights",
        str(dataset["weights"]["depth-anything-v2"]),
        *more,
    ]


def test_an_empty_shard_is_refused_not_the_whole_bake(dataset, tmp_path):
    """A job script whose shard variable is empty passes --shard ''."""
    result = CliRunner().invoke(main, _run_args(dataset, tmp_path, "--shard", ""))
    assert result.exit_code == 2
    assert result.output.splitlines()[-1] == "Error: --shard: expected K/N such as 3/16, got ''"
    assert not (tmp_path / "cache").exists()


def test_shard_with_the_slurm_executor_is_refused(dataset, tmp_path):
    result = CliRunner().invoke(
        main, _run_args(dataset, tmp_path, "--executor", "slurm", "--shard", "1/2")
    )
    assert result.exit_code == 2
    assert result.output.splitlines()[-1] == (
        "Error: --shard applies to the local and Ray executors: --executor slurm runs every "
        "shard as an array task (--shards N); drop --shard"
    )


def test_weights_are_checked_once_before_any_worker(dataset, tmp_path):
    """Before Ray starts: a worker's failure was a 235-line traceback."""
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"garbage\n")
    args = _run_args(dataset, tmp_path, "--executor", "ray")
    args[args.index("--weights") + 1] = str(garbage)
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    line = result.output.splitlines()[-1]
    assert line.startswith(f"Error: {garbage} is not an ONNX model: ")
    assert line.endswith("; pass the .onnx file with --weights")
    for model in (["--model", "vggt"],):  # the window planner reads the graph: same line
        plan = CliRunner().invoke(
            main,
            [
                "plan",
                *model,
                "--scene",
                "dtu/scan1",
                "--data-root",
                str(dataset["data"]),
                "--weights",
                str(garbage),
            ],
        )
        assert plan.exit_code == 2, plan.output
        assert plan.output.splitlines()[-1].startswith(f"Error: {garbage} is not an ONNX model: ")


def test_sigterm_in_a_bake_over_units_is_143(dataset, tmp_path, monkeypatch):
    from priorbake.cli import scaleout
    from priorbake.errors import Terminated

    def terminated(*args, **kwargs):
        raise Terminated

    monkeypatch.setattr(scaleout, "_execute", terminated)
    result = CliRunner().invoke(main, _run_args(dataset, tmp_path))
    assert result.exit_code == 143
    assert result.output.splitlines()[-1] == (
        "Error: terminated (SIGTERM); the units written so far are kept: rerun the same command "
        "to resume"
    )


def test_a_store_whose_bake_was_not_finished_is_not_complete(dataset, tmp_path):
    """Every view done, the finishing step not run (a driver stopped after the last unit)."""
    from priorbake.distributed.local import run_local
    from priorbake.distributed.plan import BakeRequest, plan_bake

    req = BakeRequest(
        "depth-anything-v2",
        SCENES[:1],
        str(tmp_path / "cache"),
        str(dataset["data"]),
        str(dataset["weights"]["depth-anything-v2"]),
    )
    run_local(req, plan_bake(req))
    store = tmp_path / "cache" / f"{SCENES[0]}.zarr"
    result = CliRunner().invoke(main, ["status", str(store), "--prior", "depth-anything-v2"])
    assert result.exit_code == 1
    assert result.output.splitlines() == [
        "depth-anything-v2: 6/6 views done, partial",
        f"  every view is done but the bake was not finished: `priorbake status {store} --prior "
        "depth-anything-v2 --finish`",
    ]
    table = CliRunner().invoke(main, ["status", "--cache-dir", str(tmp_path / "cache")])
    assert table.exit_code == 1
    checked = CliRunner().invoke(main, ["inspect", str(store), "--validate"])
    assert checked.exit_code == 1, checked.output
    import warnings

    from priorbake.report.inspection import inspect_cache

    with warnings.catch_warnings():  # zarr warned of the units/ folder of records
        warnings.simplefilter("error")
        assert len(inspect_cache(store, validate=True)["problems"]) == 1
    assert (
        f"problem: depth-anything-v2: every view is done but the bake was not finished (status "
        f"'partial'): "
        f"`priorbake status {store} --prior depth-anything-v2 --finish`"
    ) in checked.output.splitlines(), checked.output
    finished = CliRunner().invoke(
        main, ["status", str(store), "--prior", "depth-anything-v2", "--finish"]
    )
    assert finished.exit_code == 0
    assert finished.output.splitlines() == ["depth-anything-v2: 6/6 views done, complete"]


def test_status_of_a_cache_dir_that_is_not_there_is_one_line(tmp_path):
    result = CliRunner().invoke(main, ["status", "--cache-dir", str(tmp_path / "nowhere")])
    assert result.exit_code == 2
    assert result.output.splitlines()[-1] == (
        f"Error: --cache-dir {tmp_path / 'nowhere'}: no such folder; pass the folder "
        "`priorbake run` baked into"
    )


def test_units_say_why_a_store_is_not_theirs(dataset, tmp_path):
    """A changed --scale is named as such (it was reported as changed images); changed image
    files are left to one serial bake, which finds the views whose images changed."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(dataset["data"] / SCENES[0], data / SCENES[0])
    args = _run_args(dataset, tmp_path, "--shard", "1/1")
    args[args.index("dtu/*")] = SCENES[0]
    args[args.index("--data-root") + 1] = str(data)
    assert CliRunner().invoke(main, args).exit_code == 0
    store = tmp_path / "cache" / f"{SCENES[0]}.zarr"
    scaled = CliRunner().invoke(main, [*args, "--scale", "0.8"])
    assert scaled.exit_code == 2
    assert scaled.output.splitlines()[-1] == (
        f"Error: {store}: it stores maps at --scale 1.0, not 0.8; rebake it serially with "
        "--force, or use another --cache-dir"
    )
    image = next((data / SCENES[0] / "images").iterdir())
    image.write_bytes(image.read_bytes() + b"\0")  # the same pixels, another file size
    changed = CliRunner().invoke(main, args)
    assert changed.exit_code == 2
    assert changed.output.splitlines()[-1] == (
        f"Error: {store}: the images changed since it was written; bake this scene serially "
        f"once (`priorbake run --scene {SCENES[0]} ...` without --shard or --executor), which "
        "bakes again the views whose images changed, then rerun"
    )
    serial = [a for a in args if a not in ("--shard", "1/1")]
    assert CliRunner().invoke(main, serial).exit_code == 0
    assert CliRunner().invoke(main, args).exit_code == 0


def test_units_over_a_store_a_serial_bake_completed_write_nothing(dataset, tmp_path):
    """A serial bake writes no unit records; its complete store is not baked again."""
    args = _run_args(dataset, tmp_path)
    args[args.index("dtu/*")] = SCENES[0]
    assert CliRunner().invoke(main, args).exit_code == 0  # serial
    store = tmp_path / "cache" / f"{SCENES[0]}.zarr"
    before = {p: p.stat().st_mtime_ns for p in (store / "priors").rglob("c/*/*/*") if p.is_file()}
    sharded = CliRunner().invoke(main, [*args, "--shard", "1/1"])
    assert sharded.exit_code == 0, sharded.output
    assert "0 views written, 6 already done, 0 failed" in sharded.output
    after = {p: p.stat().st_mtime_ns for p in (store / "priors").rglob("c/*/*/*") if p.is_file()}
    assert after == before and before
