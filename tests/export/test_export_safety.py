"""An export that fails or is stopped leaves its folder as it was; options and views that an
export cannot honour are refused in one line, not ignored."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from priorbake.cli import main
from priorbake.cli.common import EXPORT_FAILURE, os_error_line
from priorbake.export import common
from priorbake.export.common import STAGING_DIR
from tests.export.builders import bake, write_scene

REPO = Path(__file__).resolve().parents[2]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones included) by relative path -> bytes."""
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def colmap(tmp_path):
    info = write_scene(tmp_path / "s", "colmap", size=(24, 16), n_views=3)
    return info, bake(tmp_path / "s", tmp_path / "c.zarr", info)


@pytest.mark.parametrize("fmt", ["nerfstudio", "npy", "cmgs"])
def test_a_full_disk_part_way_leaves_the_folder_as_it_was(colmap, tmp_path, monkeypatch, fmt):
    info, cache = colmap
    out = tmp_path / "out"
    first = run("export", cache, "--prior", "vggt", "--format", fmt, "--out", out)
    assert first.exit_code == 0, first.output
    before = snapshot(out)
    real = common.write_bytes
    calls = []

    def fills_up(path, data):
        calls.append(path)
        if len(calls) == 3:  # the third file: the two before it are written aside
            with open(path, "wb") as f:
                f.write(bytes(data)[:10])  # what a full disk leaves
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(path, data)

    for module in ("common", "cmgs", "nerfstudio"):
        monkeypatch.setattr(f"priorbake.export.{module}.write_bytes", fills_up)
    again = run("export", cache, "--prior", "vggt", "--format", fmt, "--out", out, "--overwrite")
    assert again.exit_code == 2, again.output
    target = out / calls[2].relative_to(out / STAGING_DIR)
    assert again.output.splitlines() == [
        f"Error: {target}: {os.strerror(errno.ENOSPC)}; the disk is full: free space, then rerun "
        "the same command (nothing in the folder was changed)"
    ]
    assert snapshot(out) == before  # no half file, no staging folder, the old files whole
    monkeypatch.setattr("priorbake.export.common.write_bytes", real)
    for module in ("cmgs", "nerfstudio"):
        monkeypatch.setattr(f"priorbake.export.{module}.write_bytes", real)
    assert (
        run(
            "export", cache, "--prior", "vggt", "--format", fmt, "--out", out, "--overwrite"
        ).exit_code
        == 0
    )


def test_an_interrupted_export_writes_nothing_and_its_rerun_is_not_refused(
    colmap, tmp_path, monkeypatch
):
    info, cache = colmap
    out = tmp_path / "scene_copy"
    out.mkdir()
    (out / "mine.txt").write_text("the user's own file")
    real = common.write_bytes
    calls = []

    def stopped(path, data):
        calls.append(path)
        if len(calls) == 4:
            raise KeyboardInterrupt
        real(path, data)

    monkeypatch.setattr("priorbake.export.common.write_bytes", stopped)
    monkeypatch.setattr("priorbake.export.nerfstudio.write_bytes", stopped)
    stop = run("export", cache, "--prior", "vggt", "--format", "nerfstudio", "--out", out)
    assert stop.exit_code == 130
    assert stop.output.splitlines()[-1] == (
        "Error: interrupted; nothing in the folder was changed: rerun the same command"
    )
    assert snapshot(out) == {"mine.txt": b"the user's own file"}
    monkeypatch.setattr("priorbake.export.common.write_bytes", real)
    monkeypatch.setattr("priorbake.export.nerfstudio.write_bytes", real)
    again = run("export", cache, "--prior", "vggt", "--format", "nerfstudio", "--out", out)
    assert again.exit_code == 0, again.output
    assert len(json.loads((out / "transforms.json").read_text())["frames"]) == 3


def test_a_file_size_limit_is_one_line_for_torch_s_writer_too(colmap, tmp_path):
    """A real OS refusal (``ulimit -f``) in a fresh process: torch.save and np.save report a
    short write without errno, so each map is saved to memory and written with plain writes."""
    info, cache = colmap
    for fmt in ("cmgs", "npy"):
        out = tmp_path / f"limited_{fmt}"
        code = (
            "import resource, signal, sys\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (600, 600))\n"
            "from priorbake.cli import main\n"
            f"main([{str(cache)!r}, '--prior', 'vggt', '--format', {fmt!r}, '--out', {str(out)!r}],"
            " prog_name='priorbake export')\n"
        ).replace("main([", "main(['export', ", 1)
        proc = subprocess.run(
            [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        line = proc.stderr.strip().splitlines()[-1]
        assert line.startswith(f"Error: {out}/"), line
        assert line.endswith(
            f": {os.strerror(errno.EFBIG)}; the file grew past the size this process may write "
            "(ulimit -f) (nothing in the folder was changed)"
        ), line
        assert not out.exists()  # the folder it made is gone with what it wrote


def test_a_read_only_destination_names_out():
    exc = OSError(errno.EROFS, os.strerror(errno.EROFS), "/mnt/ro/x_npy")
    assert os_error_line(exc, EXPORT_FAILURE) == (
        f"/mnt/ro/x_npy: {os.strerror(errno.EROFS)}; the file system is read-only: pass a "
        "writable --out (nothing in the folder was changed)"
    )


def test_a_prior_with_views_not_done_is_refused_unless_partial(tmp_path):
    info = write_scene(tmp_path / "s", "colmap", size=(24, 16), n_views=3)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info, views=2)
    for fmt in ("nerfstudio", "npy", "ply"):
        refused = run("export", cache, "--prior", "vggt", "--format", fmt, "--out", tmp_path / fmt)
        assert refused.exit_code == 2, refused.output
        assert refused.output.splitlines() == [
            "Error: prior 'vggt' has 1 of 3 views not done (e.g. '0002.png'), which a trainer would "
            "then train without; finish the bake (rerun `priorbake run`), or pass --partial to "
            "export the 2 done views"
        ]
        assert not (tmp_path / fmt).exists()
    ok = run(
        "export",
        cache,
        "--prior",
        "vggt",
        "--format",
        "nerfstudio",
        "--out",
        tmp_path / "ns",
        "--partial",
    )
    assert ok.exit_code == 0, ok.output
    assert ok.output.splitlines()[-1] == (
        "note: --partial: 1 of 3 views are not done and were left out (e.g. '0002.png')"
    )
    assert len(json.loads((tmp_path / "ns" / "transforms.json").read_text())["frames"]) == 2


def test_options_that_do_not_apply_are_refused(colmap, tmp_path):
    info, cache = colmap
    cases = [
        (
            ("--format", "npy", "--voxel-size", "0.1"),
            "Error: --voxel-size applies to --format nerfstudio or ply, not npy; drop it",
        ),
        (
            ("--format", "cmgs", "--min-confidence", "0.7"),
            "Error: --min-confidence applies to --format nerfstudio or ply, not cmgs; drop it",
        ),
        (
            ("--format", "npy", "--split", "test"),
            f"Error: --split applies to Blender scenes, and {cache} is colmap; drop it",
        ),
    ]
    for args, line in cases:
        result = run("export", cache, "--prior", "vggt", "--out", tmp_path / "x", *args)
        assert result.exit_code == 2, result.output
        assert result.output.splitlines() == [line]
    no_conf = run(
        "export",
        cache,
        "--prior",
        "mono_aligned",
        "--format",
        "nerfstudio",
        "--out",
        tmp_path / "x",
        "--min-confidence",
        "0.9",
    )
    assert no_conf.exit_code == 2
    assert no_conf.output.splitlines() == [
        f"Error: --min-confidence: prior 'mono_aligned' has no confidence; drop it, or run "
        f"`priorbake confidence {cache} --prior mono_aligned` and export 'mono_aligned+consistency'"
    ]
    assert not (tmp_path / "x").exists()


def test_a_split_other_than_the_cache_s_is_refused(tmp_path):
    """Both splits have an r_0: test cameras must not get the train maps of the same name."""
    info = write_scene(tmp_path / "s", "blender", size=(24, 16), n_views=2, split="train")
    cache = bake(tmp_path / "s", tmp_path / "train.zarr", info, split="train")
    result = run(
        "export",
        cache,
        "--prior",
        "vggt",
        "--format",
        "cmgs",
        "--split",
        "test",
        "--out",
        tmp_path / "o",
    )
    assert result.exit_code == 2, result.output
    assert result.output.splitlines() == [
        f"Error: --split test: {cache} holds the train split; export the cache that "
        "`priorbake run ... --split test` writes, or drop --split"
    ]
    assert not (tmp_path / "o").exists()
    same = run(
        "export",
        cache,
        "--prior",
        "vggt",
        "--format",
        "cmgs",
        "--split",
        "train",
        "--out",
        tmp_path / "o",
    )
    assert same.exit_code == 0, same.output


def test_overwriting_with_a_prior_without_confidence_removes_the_old_confidences(colmap, tmp_path):
    info, cache = colmap
    out = tmp_path / "ns"
    assert (
        run("export", cache, "--prior", "vggt", "--format", "nerfstudio", "--out", out).exit_code
        == 0
    )
    assert len(list((out / "confidences").glob("*.npy"))) == 3
    result = run(
        "export",
        cache,
        "--prior",
        "mono_aligned",
        "--format",
        "nerfstudio",
        "--out",
        out,
        "--overwrite",
    )
    assert result.exit_code == 0, result.output
    assert list((out / "confidences").glob("*.npy")) == []
    depth = np.load(out / "depths" / "0000.npy")
    assert depth.dtype == np.float32 and depth.shape == (16, 24)
