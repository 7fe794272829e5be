"""`priorbake inspect`: warnings that say a prior is not worth training with, strict JSON.

Caches are real bakes (tests/support scenes, onnxruntime stand-ins); the
CLI runs through click's CliRunner.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from priorbake.bake.pipeline import bake, prior_attrs
from priorbake.cache.writer import CacheWriter
from priorbake.cli import main
from priorbake.models.planesweep.model import PlaneSweepModel
from priorbake.models.registry import load_model
from priorbake.report.inspection import WARN_MIN_CONFIDENT, inspect_cache
from priorbake.scene import load_scene
from tests.support.onnx_builders import da2_model
from tests.support.scenes import write_colmap_scene

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _reject(value):
    raise ValueError(f"bare {value} in the JSON")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("inspect")
    info = write_colmap_scene(
        root / "scan", n_views=3, size=(48, 36), image_mode="inverse_depth", n_points=100
    )
    return root, load_scene(info.root)


def test_a_good_prior_validates_without_warnings_and_its_json_is_strict(scene):
    root, loaded = scene
    weights = root / "good.onnx"
    da2_model(weights, scale=2.0, offset=0.3)
    path = root / "good.zarr"
    bake(loaded, load_model("depth-anything-v2", weights=weights), path)
    result = run("inspect", path, "--strict")
    assert result.exit_code == 0, result.output
    assert "validate: no problems\n" in result.output and "warning:" not in result.output
    assert "depth: a value at 100.0% of all pixels of 3 views" in result.output
    report = json.loads(run("inspect", path, "--json").output, parse_constant=_reject)
    per_view = report["priors"]["depth-anything-v2"]["alignment"]["per_view"]
    assert [v["method"] for v in per_view] == ["sparse"] * 3


def test_rejected_fits_warn_and_strict_fails(scene):
    root, loaded = scene
    weights = root / "negative.onnx"
    da2_model(weights, scale=-2.0, offset=3.0)
    path = root / "negative.zarr"
    bake(loaded, load_model("depth-anything-v2", weights=weights), path)
    result = run("inspect", path, "--validate")
    assert result.exit_code == 0, result.output
    assert (
        "warning: depth-anything-v2: 3 of 3 views are not aligned to scene units (warned over 25%"
        in result.output
    )
    assert "validate: no problems, 1 warnings" in result.output
    strict = run("inspect", path, "--strict")
    assert strict.exit_code == 1
    assert strict.output.strip().splitlines()[-1] == (
        f"Error: 1 warnings in {path} (listed above; --strict)"
    )
    # NaN alignment of the unaligned views comes out as null, and the reasons with it
    text = run("inspect", path, "--json").output
    report = json.loads(text, parse_constant=_reject)
    view = report["priors"]["depth-anything-v2"]["alignment"]["per_view"][0]
    assert view["scale"] is None and view["method"] == "none"
    assert view["unaligned"].startswith("fit rejected: scale -")


def test_each_kind_of_poor_prior_warns(scene):
    """A plane-sweep prior written view by view with the real writer: constant
    depth, NaN over most of a view, few confident pixels, normals facing away."""
    root, loaded = scene
    path = root / "poor.zarr"
    model = PlaneSweepModel()
    with CacheWriter(path, loaded) as cache:
        prior = cache.prior("planesweep", prior_attrs(model), has_confidence=True)
        for i, view in enumerate(loaded.views):
            w, h = view.size
            depth = np.full((h, w), 3.0, np.float32)
            depth[:28] = np.nan  # NaN over 28 of the 36 rows
            confidence = np.zeros((h, w), np.float32)
            confidence[-2:, :10] = 0.9  # 20 of 1728 pixels confident
            normal = np.zeros((h, w, 3), np.float32)
            normal[..., 2] = 1.0  # along the viewing direction: facing away
            prior.write_view(
                i,
                depth=depth,
                depth_model=depth,
                confidence=confidence,
                confidence_raw=confidence,
                normal=normal,
                alignment=np.array([1.0, 0.0, np.nan]),
                alignment_method=6,
            )
        prior.finish()
        cache.finish()
    report = inspect_cache(path, validate=True)
    assert report["problems"] == []
    assert report["warnings"] == [
        f"planesweep: {100 * 60 / (3 * 1728):.1f}% of all pixels are confident "
        f"(C > 0.5; warned under {100 * WARN_MIN_CONFIDENT:.0f}%)",
        "planesweep/depth: NaN covers more than 75% of the pixels in 3 of 3 views "
        f"(worst 0000.png: {28 / 36:.0%})",
        "planesweep/depth: near-constant ((p95 - p5) / median under 0.05) in 3 of 3 views "
        "(worst 0000.png: 0)",
        "planesweep/normal: more than 10% of the normals face away from the camera in 3 of 3 "
        "views (worst 0000.png: 100%)",
    ]
    strict = run("inspect", path, "--strict")
    assert strict.exit_code == 1 and "4 warnings" in strict.output.strip().splitlines()[-1]


def test_run_says_why_views_are_not_aligned(scene, tmp_path, monkeypatch):
    root, loaded = scene
    weights = root / "negative_cli.onnx"
    da2_model(weights, scale=-2.0, offset=3.0)
    result = run(
        "run",
        "--model",
        "depth-anything-v2",
        "--scene",
        loaded.root,
        "--weights",
        weights,
        "--cache-dir",
        tmp_path / "cache",
    )
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if line.strip().startswith("not aligned")]
    assert len(lines) == 3 and "0000.png: fit rejected: scale -" in lines[0]


def test_validate_with_prior_checks_only_that_prior(tmp_path):
    """`--prior NAME` says "only these priors": problems of the others are not reported."""
    from click.testing import CliRunner

    from priorbake.cli import main
    from tests.export.builders import bake, write_scene

    info = write_scene(tmp_path / "s", "colmap", size=(24, 16), n_views=3)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info, views=2)  # every prior 2 of 3
    every = CliRunner().invoke(main, ["inspect", str(cache), "--validate"])
    assert every.exit_code == 1
    assert sum(line.startswith("problem:") for line in every.output.splitlines()) == 3
    one = CliRunner().invoke(main, ["inspect", str(cache), "--validate", "--prior", "vggt"])
    assert one.exit_code == 1
    problems = [line for line in one.output.splitlines() if line.startswith("problem:")]
    assert problems == ["problem: vggt: 1 of 3 views not done (rerun `priorbake run` to finish)"], (
        one.output
    )
    absent = CliRunner().invoke(main, ["inspect", str(cache), "--prior", "nope"])
    assert absent.exit_code == 2
    assert absent.output.splitlines()[-1] == (
        f"Error: --prior nope: not in {cache} (it has: mono, mono_aligned, vggt)"
    )


def test_an_image_path_under_a_file_names_its_option(tmp_path):
    """It said '<file>: File exists; ... rerun the same command to resume', naming neither
    option; eval said it after the whole evaluation."""
    from click.testing import CliRunner

    from priorbake.cli import main
    from tests.export.builders import bake, write_scene

    info = write_scene(tmp_path / "s", "colmap", size=(24, 16), n_views=3)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info)
    blocker = tmp_path / "eval.json"
    blocker.write_text("{}")
    for option, command in (("--preview", "inspect"), ("--plot", "eval")):
        args = [command, str(cache), option, str(blocker / "x.png")]
        if command == "eval":
            args += ["--prior", "vggt"]
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 2, result.output
        assert result.output.splitlines() == [
            f"Error: {option} {blocker / 'x.png'}: {blocker} is a file, not a folder; pass a .png "
            "path in a writable folder"
        ]
