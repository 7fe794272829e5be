"""The Makefile's bake targets: parallel under make -j, complete scenes skipped."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from priorbake.cache.reader import open_cache
from tests.support.paths import REPO as REPO_ROOT
from tests.support.scenes import write_colmap_scene

REPO = REPO_ROOT


@pytest.mark.skipif(shutil.which("make") is None, reason="GNU make is not installed")
def test_priors_target_bakes_in_parallel_and_skips_complete(tmp_path):
    for name in ("a", "b"):
        write_colmap_scene(tmp_path / "data" / "toy" / name, n_views=6, size=(48, 36), n_points=60)
    priorbake = str(Path(sys.executable).with_name("priorbake"))
    args = [
        "make",
        "-C",
        str(REPO),
        "-j2",
        "-o",
        ".venv/.installed",
        "priors",
        "MODEL=planesweep",
        "SCENES=toy/a toy/b",
        f"DATA_ROOT={tmp_path / 'data'}",
        f"CACHE_DIR={tmp_path / 'cache'}",
        f"PRIORBAKE={priorbake}",
        "RUN_ARGS=--num-planes 16 --neighbours 2",
    ]
    first = subprocess.run(args, capture_output=True, text=True)
    assert first.returncode == 0, first.stdout + first.stderr
    for name in ("a", "b"):
        prior = open_cache(tmp_path / "cache" / "toy" / f"{name}.zarr").prior("planesweep")
        assert prior.attrs["status"] == "complete" and prior.attrs["options"]["num_planes"] == 16
    second = subprocess.run(args, capture_output=True, text=True)
    assert second.returncode == 0
    assert "toy/a: planesweep complete, skipped" in second.stdout
    assert "toy/b: planesweep complete, skipped" in second.stdout


@pytest.mark.skipif(shutil.which("make") is None, reason="GNU make is not installed")
def test_benchmark_scene_lists_match_the_library():
    """The Makefile keeps its own lists (make needs them before priorbake is installed);
    priorbake.scene.datasets is the source they must agree with."""
    from priorbake.scene.datasets import benchmark_scenes

    recipe = (
        "print-benchmark-scenes: ; @echo $(DTU_SCENES); echo $(TNT_SCENES); echo $(SHINY_SCENES)"
    )
    out = subprocess.run(
        [
            "make",
            "-C",
            str(REPO),
            "--no-print-directory",
            "-s",
            "--eval",
            recipe,
            recipe.split(":")[0],
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    assert [line.split() for line in out] == [
        benchmark_scenes("dtu"),
        benchmark_scenes("tnt"),
        benchmark_scenes("shiny_blender"),
    ]
