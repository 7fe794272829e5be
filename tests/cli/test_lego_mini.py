"""The whole job on real NeRF-synthetic views (lego_mini in the test data folder, see
tests/support/paths.py), as a user runs it.

Skipped when the folder is absent: users of priorbake do not have it.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import priorbake
from priorbake.cli import main
from tests.support.onnx_builders import da2_model
from tests.support.paths import TEST_DATA, TEST_DATA_ENV
from tests.support.vggt_builders import ConfFn, DepthFn, vggt_model

LEGO = TEST_DATA / "lego_mini"
pytestmark = pytest.mark.skipif(
    not LEGO.is_dir(),
    reason=f"optional test data {LEGO} is absent (set ${TEST_DATA_ENV} to its folder)",
)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_vggt_windows_on_lego_zero_confidence_outside_the_alpha(tmp_path):
    weights = tmp_path / "vggt.onnx"
    # depth echoes red; confidence 1 + exp(3 * green): both follow the image.
    vggt_model(
        weights, depth=DepthFn(channel=0, scale=1.0, offset=1.0), conf=ConfFn(channel=1, scale=3.0)
    )
    cache = tmp_path / "cache"
    result = run(
        "run",
        "--model",
        "vggt",
        "--scene",
        LEGO,
        "--weights",
        weights,
        "--cache-dir",
        cache,
        "--max-frames",
        "8",
        "--context",
        "1",
        "--scale",
        "0.25",
    )
    assert result.exit_code == 0, result.output
    assert "17 written, 0 already done, 0 failed, 17 in scene" in result.output
    store = next(cache.rglob("lego_mini.zarr"))
    prior = priorbake.open_cache(store).prior("vggt")
    assert prior.done.all() and prior.attrs["preprocess"]["mode"] == "pad"
    # The identity pose_enc puts every camera at the origin: no similarity, VGGT units kept, and said.
    assert (
        prior.attrs["depth"]["aligned"] == "none" and "not aligned" in prior.attrs["depth"]["note"]
    )
    for i in (0, 8, 16):
        view = prior[i]
        assert view.size == (200, 200)
        image = cv2.imread(str(LEGO / view.name), cv2.IMREAD_UNCHANGED)
        alpha = cv2.resize(image[..., 3], (200, 200), interpolation=cv2.INTER_NEAREST) > 127
        inside = cv2.erode(alpha.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        outside = cv2.dilate(alpha.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
        assert np.all(view.confidence[outside] == 0)
        # Min-max over the object only: its maximum reaches 1, and the object is not blank.
        assert view.confidence[alpha].max() == pytest.approx(1.0, abs=1e-3)
        assert (view.confidence[inside] > 0).mean() > 0.9
        # Composited on white: depth_model = red + 1 = 2 on the background.
        np.testing.assert_allclose(view.depth_model[outside], 2.0, atol=2e-3)
    shown = run("inspect", store, "--validate", "--preview", tmp_path / "lego.png")
    assert shown.exit_code == 0, shown.output
    assert "validate: no problems" in shown.output and "windows:" in shown.output
    assert cv2.imread(str(tmp_path / "lego.png")) is not None


def test_depth_anything_on_lego_without_sparse_points(tmp_path):
    weights = tmp_path / "da2.onnx"
    da2_model(weights)
    result = run(
        "run",
        "--model",
        "depth-anything-v2",
        "--scene",
        LEGO,
        "--weights",
        weights,
        "--cache-dir",
        tmp_path / "cache",
        "--split",
        "test",
        "--scale",
        "0.25",
    )
    assert result.exit_code == 0, result.output
    assert "8 written" in result.output
    # The test split is its own store beside the train split's.
    store = next((tmp_path / "cache").rglob("lego_mini_test.zarr"))
    shown = run("inspect", store)
    assert "not aligned to scene units (no sparse points" in shown.output
    view = priorbake.open_cache(store).prior("depth-anything-v2")["test/r_0.png"]
    assert (
        np.isnan(view.depth).all()
        and np.isfinite(view.depth_model).all()
        and view.confidence is None
    )
