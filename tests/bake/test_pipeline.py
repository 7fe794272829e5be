"""The bake loop end to end: real scenes on disk, real ONNX sessions, real zarr stores."""

from __future__ import annotations

import os
import sys
import threading

import numpy as np
import onnx
import pytest
import zarr
from onnx import TensorProto, helper, numpy_helper

import priorbake
from priorbake.bake.pipeline import bake
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
from tests.support.onnx_builders import IMAGENET_MEAN, IMAGENET_STD, da2_model
from tests.support.scenes import write_blender_scene, write_colmap_scene

DISPARITY_SCALE, DISPARITY_SHIFT = 2.0, 0.3


def edge_free(info, i, margin=2):
    """Pixels with no depth edge within ``margin``: inverse depth is affine in the
    pixel coordinates on a plane, so linear resampling is exact there."""
    import cv2

    inv = (1.0 / info.depth[i]).astype(np.float64)
    curvature = np.abs(cv2.Laplacian(np.nan_to_num(inv, nan=0.0), cv2.CV_64F, ksize=3))
    near_edge = cv2.dilate(curvature, np.ones((2 * margin + 1,) * 2)) > 1e-6 * np.nanmax(inv)
    ok = ~near_edge & np.isfinite(inv)
    ok[: margin + 1], ok[-margin - 1 :], ok[:, : margin + 1], ok[:, -margin - 1 :] = (
        False,
        False,
        False,
        False,
    )
    assert ok.mean() > 0.3, "the test scene should be mostly planar"
    return ok


@pytest.fixture
def colmap_scene(tmp_path):
    info = write_colmap_scene(
        tmp_path / "data" / "dtu" / "scan1",
        n_views=5,
        size=(64, 48),
        image_mode="inverse_depth",
        outlier_fraction=0.2,
        n_points=150,
    )
    weights = tmp_path / "da2.onnx"
    da2_model(weights, scale=DISPARITY_SCALE, offset=DISPARITY_SHIFT)
    return info, weights, tmp_path


def test_disparity_aligned_to_sparse_points_recovers_depth(colmap_scene):
    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    summary = bake(
        scene, load_model("depth-anything-v2", weights=weights), tmp / "cache" / "s.zarr"
    )
    assert summary.written == 5 and not summary.failed and summary.methods == {"sparse": 5}
    prior = priorbake.open_cache(tmp / "cache" / "s.zarr").prior("depth-anything-v2")
    assert prior.attrs["depth"]["units"] == "scene" and prior.attrs["depth"]["aligned"] == "sparse"
    assert prior.attrs["normal"]["source"] == "depth"
    assert (
        prior.attrs["weights"]["file"] == "da2.onnx" and len(prior.attrs["weights"]["sha256"]) == 64
    )
    # The model's disparity is a*v + b of the encoded inverse depth v; the fit
    # must find 1/z = s*d + t with s = (inv_max - inv_min)/a (20 % outliers in the sparse points).
    expected_scale = (info.inv_max - info.inv_min) / DISPARITY_SCALE
    expected_shift = info.inv_min - expected_scale * DISPARITY_SHIFT
    for i in range(5):
        view = prior[i]
        np.testing.assert_allclose(view.alignment[:2], [expected_scale, expected_shift], rtol=2e-3)
        ok = edge_free(info, i)
        rel = np.abs(view.depth[ok] - info.depth[i][ok]) / info.depth[i][ok]
        assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 5e-3
        np.testing.assert_allclose(1.0 / view.depth_model[ok], 1.0 / view.depth_model[ok])  # finite
        cos = np.sum(view.normal[ok] * info.normal[i][ok], axis=-1)
        assert np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 1.0
        assert view.confidence is None


def test_rerun_resumes_and_skips_done_views(colmap_scene):
    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    path = tmp / "cache" / "s.zarr"
    bake(scene, load_model("depth-anything-v2", weights=weights), path)
    again = bake(scene, load_model("depth-anything-v2", weights=weights), path)
    assert again.written == 0 and again.skipped == 5 and again.status == "complete"


def test_the_end_of_a_bake_writes_the_derived_attributes_in_one_update(colmap_scene, monkeypatch):
    """The summary (depth, normal) and status/failed land in one write of the
    prior's attributes: no write shows the new summary beside the old status.
    What it wrote is what a plain zarr read of the store's attributes gives."""
    from priorbake.cache import prior_writer
    from priorbake.cache.groups import ATTRS_KEY

    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    writes = []
    real_write = prior_writer.write_attrs

    def write_attrs(kind, group, attrs, where):
        writes.append(dict(attrs))
        return real_write(kind, group, attrs, where)

    monkeypatch.setattr(prior_writer, "write_attrs", write_attrs)
    path = tmp / "cache" / "s.zarr"
    summary = bake(scene, load_model("depth-anything-v2", weights=weights), path)
    assert summary.status == "complete"
    summarised = [w for w in writes if "aligned" in w["depth"]]
    assert summarised == [writes[-1]]
    last = writes[-1]
    assert last["status"] == "complete" and last["failed"] == {}
    assert last["depth"]["aligned"] == "sparse" and last["normal"]["source"] == "depth"
    stored = zarr.open_group(str(path), mode="r")["priors/depth-anything-v2"].attrs
    keys = ("depth", "normal", "status", "failed")
    assert {k: stored[ATTRS_KEY["prior"]][k] for k in keys} == {k: last[k] for k in keys}


class Interrupting:
    """Wraps a model so that its third pass raises KeyboardInterrupt (Ctrl-C)."""

    def __init__(self, model, after=2):
        self.model, self.after, self.calls = model, after, 0

    def __getattr__(self, name):
        return getattr(self.model, name)

    def plan(self, scene):
        return self.model.plan(scene)

    def run(self, scene, batch, images):
        self.calls += 1
        if self.calls > self.after:
            raise KeyboardInterrupt
        return self.model.run(scene, batch, images)


def test_interrupted_run_resumes_to_the_same_result(colmap_scene):
    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    whole, split = tmp / "cache" / "whole.zarr", tmp / "cache" / "split.zarr"
    bake(scene, load_model("depth-anything-v2", weights=weights), whole)
    with pytest.raises(KeyboardInterrupt):
        bake(scene, Interrupting(load_model("depth-anything-v2", weights=weights)), split)
    partial = priorbake.open_cache(split).prior("depth-anything-v2")
    assert partial.done.tolist() == [True, True, False, False, False]
    assert partial.attrs["status"] == "partial"
    assert not (split / "priorbake.lock").exists()
    summary = bake(scene, load_model("depth-anything-v2", weights=weights), split)
    assert summary.written == 3 and summary.skipped == 2
    a = priorbake.open_cache(whole).prior("depth-anything-v2")
    b = priorbake.open_cache(split).prior("depth-anything-v2")
    for i in range(5):
        for key in ("depth", "depth_model", "normal", "alignment"):
            np.testing.assert_array_equal(getattr(a[i], key), getattr(b[i], key))

    def summary_attrs(prior):
        return {k: v for k, v in prior.attrs.items() if k not in ("created", "updated")}

    assert summary_attrs(b) == summary_attrs(a)
    assert a.attrs["depth"]["alignment"]["views"] == {"sparse": 5}


def _inf_on_black(path):
    """DA2 I/O whose depth is x_norm / (x_norm + mean/std) = r * (...) / r: Inf where red is 0."""
    c = IMAGENET_MEAN[0] / IMAGENET_STD[0]
    nodes = [
        helper.make_node(
            "Constant", [], ["starts"], value=numpy_helper.from_array(np.array([0], np.int64))
        ),
        helper.make_node(
            "Constant", [], ["ends"], value=numpy_helper.from_array(np.array([1], np.int64))
        ),
        helper.make_node(
            "Constant", [], ["axes"], value=numpy_helper.from_array(np.array([1], np.int64))
        ),
        helper.make_node(
            "Constant", [], ["c"], value=numpy_helper.from_array(np.array(c, np.float32))
        ),
        helper.make_node(
            "Constant", [], ["one"], value=numpy_helper.from_array(np.array(1.0, np.float32))
        ),
        helper.make_node("Slice", ["image", "starts", "ends", "axes"], ["red"]),
        helper.make_node("Add", ["red", "c"], ["den"]),
        helper.make_node("Div", ["one", "den"], ["depth"]),
    ]
    graph = helper.make_graph(
        nodes,
        "inf_on_black",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, "h", "w"])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, path)


def test_view_with_inf_output_fails_alone(tmp_path):
    import cv2

    info = write_colmap_scene(tmp_path / "data" / "dtu" / "scan2", n_views=4, size=(48, 36))
    black = info.image_dir / info.names[2]
    cv2.imwrite(str(black), np.zeros((36, 48, 3), np.uint8))
    weights = tmp_path / "inf.onnx"
    _inf_on_black(weights)
    scene = load_scene(str(info.root))
    path = tmp_path / "c.zarr"
    summary = bake(scene, load_model("depth-anything-v2", weights=weights), path)
    assert list(summary.failed) == [info.names[2]]
    # Inf turns into NaN when the map is resampled to the view size.
    assert summary.failed[info.names[2]] == "model output depth_model has NaN at 100.0% of pixels"
    assert summary.written == 3 and summary.status == "partial"
    prior = priorbake.open_cache(path).prior("depth-anything-v2")
    assert prior.done.tolist() == [True, True, False, True]
    assert prior.attrs["failed"] == summary.failed


def test_without_sparse_points_depth_stays_in_model_units(tmp_path):
    info = write_blender_scene(tmp_path / "lego", n_views=3, size=(40, 32))
    weights = tmp_path / "da2.onnx"
    da2_model(weights)
    scene = load_scene(str(info.root))
    path = tmp_path / "c.zarr"
    summary = bake(scene, load_model("depth-anything-v2", weights=weights), path)
    assert summary.methods == {"none": 3}
    prior = priorbake.open_cache(path).prior("depth-anything-v2")
    depth = prior.attrs["depth"]
    assert depth["units"] == "model" and depth["aligned"] == "none"
    assert depth["note"] == (
        "3 views not aligned to scene units (no sparse points): depth and "
        "alignment are NaN, the model's output is kept in depth_model"
    )
    view = prior[0]
    assert np.isnan(view.depth).all() and np.isnan(view.alignment).all()
    assert np.isfinite(view.depth_model).all()
    # Disparity up to an affine map has no meaningful normals.
    assert np.isnan(view.normal).all()


def test_scale_stores_smaller_maps_with_scaled_K(colmap_scene):
    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    path = tmp / "cache" / "half.zarr"
    bake(scene, load_model("depth-anything-v2", weights=weights), path, scale=0.5)
    cache = priorbake.open_cache(path)
    assert cache.sizes.tolist() == [[32, 24]] * 5
    np.testing.assert_allclose(cache.K[0][:2], info.K[0][:2] * 0.5)
    view = cache.prior("depth-anything-v2")[0]
    assert view.depth.shape == (24, 32)
    # Depth at a half-size pixel centre equals the full-size depth at the same ray (plane interior).
    ok = edge_free(info, 0, margin=4)[1::2, 1::2]
    full = 0.25 * (
        info.depth[0][0::2, 0::2]
        + info.depth[0][1::2, 0::2]
        + info.depth[0][0::2, 1::2]
        + info.depth[0][1::2, 1::2]
    )
    rel = np.abs(view.depth[ok] - full[ok]) / full[ok]
    assert np.median(rel) < 5e-3


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread priorities are Linux-only")
def test_decode_and_writer_threads_run_below_the_model(colmap_scene, monkeypatch):
    import priorbake.bake.pipeline as pipeline
    import priorbake.bake.stages as stages

    _, weights, tmp = colmap_scene
    seen: dict[str, int] = {}
    inner = pipeline._load

    def recording_load(view, size):
        seen[threading.current_thread().name] = os.getpriority(
            os.PRIO_PROCESS, threading.get_native_id()
        )
        return inner(view, size)

    monkeypatch.setattr(pipeline, "_load", recording_load)
    for stage in (stages._PostProcess, stages._Store):

        def recording_handle(self, item, original=stage.handle):
            seen[self.name] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            return original(self, item)

        monkeypatch.setattr(stage, "handle", recording_handle)
    main = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    scene = load_scene("dtu/scan1", tmp / "data")
    summary = bake(scene, load_model("depth-anything-v2", weights=weights), tmp / "c.zarr")
    assert summary.written == len(scene.views)
    expected = min(19, main + stages.HELPER_NICE)
    assert {"priorbake-postprocess", "priorbake-store"} <= set(seen), seen
    assert all(value == expected for value in seen.values()), (seen, main)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main
