"""A real Depth-Anything V2 architecture (transformers, tiny, random weights) baked end to end.

Random weights predict nothing meaningful, so every view must be either
aligned believably (a positive scale whose depth explains the sparse points
far better than a constant) or written unaligned with a reason: never
labelled aligned with a negative or meaningless scale (issue 11). The export
returns maps of its example input's size whatever the input; priorbake
resamples them to each view.
"""

from __future__ import annotations

import numpy as np
import pytest

import priorbake
from priorbake.bake.align import MAX_RMSE_TO_SPREAD
from priorbake.bake.pipeline import bake
from priorbake.geometry.resample import sample_bilinear
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
from tests.support.real_models import EXAMPLE_SIZE, export_depth_anything
from tests.support.scenes import write_colmap_scene

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

CONVENTIONS = [("image", "depth"), ("pixel_values", "predicted_depth")]


@pytest.fixture(scope="session")
def real_exports(tmp_path_factory):
    """Both naming conventions, exported once per session."""
    pytest.importorskip("torch", reason="torch is not installed (the dev/torch extras)")
    pytest.importorskip("transformers", reason="transformers is not installed (the dev extra)")
    root = tmp_path_factory.mktemp("real_da2")
    return {
        names: export_depth_anything(root / f"{names[0]}.onnx", *names) for names in CONVENTIONS
    }


def test_the_export_has_the_frozen_output_size_pitfall(real_exports):
    import onnxruntime as ort

    session = ort.InferenceSession(str(real_exports[("pixel_values", "predicted_depth")]))
    for h, w in ((56, 84), (140, 112)):
        x = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
        (out,) = session.run(None, {"pixel_values": x})
        assert out.shape == (1, *EXAMPLE_SIZE)


@pytest.mark.parametrize("names", CONVENTIONS, ids=lambda n: n[0])
def test_real_architecture_is_aligned_believably_or_rejected(real_exports, tmp_path, names):
    info = write_colmap_scene(tmp_path / "scan", n_views=3, size=(64, 48), n_points=120)
    scene = load_scene(info.root)
    model = load_model("depth-anything-v2", weights=real_exports[names])
    path = tmp_path / "c.zarr"
    summary = bake(scene, model, path)
    assert summary.failed == {} and summary.written == 3
    prior = priorbake.open_cache(path).prior("depth-anything-v2")
    reasons = prior.attrs["depth"]["alignment"]["unaligned"]
    for i, view in enumerate(scene.views):
        got = prior[i]
        assert got.depth_model.shape == (48, 64) and np.isfinite(got.depth_model).all()
        scale, shift, _ = got.alignment
        if np.isnan(scale):
            assert reasons[view.name], f"{view.name}: unaligned without a reason"
            assert np.isnan(got.depth).all()
            continue
        # aligned: positive, and the depth explains the sparse points
        assert scale > 0 and view.name not in reasons
        at = sample_bilinear(got.depth, view.points2d)
        ok = np.isfinite(at)
        z = view.points_depth
        inlier = ok & (np.abs(at - z) < 3 * np.std(z))
        rmse = np.sqrt(np.mean((at[inlier] - z[inlier]) ** 2))
        assert inlier.mean() >= 0.5 and rmse < MAX_RMSE_TO_SPREAD * np.std(z[inlier]) * 1.5
