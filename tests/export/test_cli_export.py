"""`priorbake export` on the command line: its output, and one Error line with exit code 2."""

from __future__ import annotations

from click.testing import CliRunner

from priorbake.cli import main
from priorbake.cli.export import FORMAT_NAMES
from priorbake.export.registry import FORMATS
from tests.export.builders import bake, write_scene


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_format_choices_are_the_registry():
    assert FORMAT_NAMES == list(FORMATS)


def test_export_commands(tmp_path):
    info = write_scene(tmp_path / "s", "colmap", size=(24, 16), n_views=2)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info)
    ok = run("export", cache, "--prior", "vggt", "--format", "nerfstudio", "--out", tmp_path / "ns")
    assert ok.exit_code == 0, ok.output
    assert ok.output.splitlines() == [
        f"nerfstudio: 10 files for 2 views of 'vggt' -> {tmp_path / 'ns'}"
    ]
    ply = run(
        "export",
        cache,
        "--prior",
        "vggt",
        "--format",
        "ply",
        "--out",
        tmp_path / "p",
        "--voxel-size",
        "0.1",
    )
    assert ply.exit_code == 0 and ply.output.startswith("ply: 1 files for ")
    bad = run("export", cache, "--prior", "mono", "--format", "cmgs", "--out", tmp_path / "x")
    assert bad.exit_code == 2
    assert bad.output.splitlines() == [
        "Error: prior 'mono' has no confidence and CMGS needs one for every view; derive one with "
        f"`priorbake confidence {cache} --prior mono`, then export again"
    ]
    raw = run("export", cache, "--prior", "mono", "--format", "nerfstudio", "--out", tmp_path / "x")
    assert raw.exit_code == 2
    assert raw.output.splitlines() == [
        "Error: prior 'mono' is not in scene units (its depth is the model's raw disparity map); bake it "
        "on a scene with sparse points or cameras so it is aligned, or export the raw map by name with "
        f"`priorbake export {cache} --prior mono --format npy` (depth_model/)"
    ]
    assert not (tmp_path / "x").exists()
