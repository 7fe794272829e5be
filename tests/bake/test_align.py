"""Acceptance of sparse fits: exact stand-ins are recovered, bad models are rejected.

Scenes are real COLMAP folders whose images encode true inverse depth
(tests/support/scenes.py, ``image_mode="inverse_depth"``), so a Depth-Anything
contract model that returns an image channel returns an exact affine map of
inverse depth: the disparity stand-in is exactly right, and the only error
left is the model's resize (bicubic to 518 and back). Bad models are real
onnxruntime graphs whose output is negatively correlated with inverse depth,
constant, or pseudo-random per pixel.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from onnx import helper, numpy_helper

import priorbake
from priorbake.bake.align import (
    CONFIDENT,
    MAX_RMSE_TO_SPREAD,
    MIN_SPARSE_POINTS,
    Alignment,
    FitRejected,
    PassAlignment,
    accept_fit,
    align_to_sparse,
    align_view,
)
from priorbake.bake.pipeline import bake
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
from priorbake.scene.types import View
from tests.support.onnx_builders import constant_model, da2_model, make_model
from tests.support.scenes import SceneInfo, write_colmap_scene


def smooth_pixels(info: SceneInfo, view: int, margin: int = 4) -> np.ndarray:
    """Pixels away from the border and from the box's silhouette (depth jumps)."""
    box = info.object_mask[view].astype(np.uint8)
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    ok = (cv2.erode(box, kernel) == box) & (cv2.dilate(box, kernel) == box)
    ok[:margin] = ok[-margin:] = False
    ok[:, :margin] = ok[:, -margin:] = False
    return ok


def random_model(path: Path) -> None:
    """Depth-Anything I/O whose output is a pseudo-random function of each pixel's colour."""
    nodes = [
        helper.make_node("ReduceSum", ["image", "axis"], ["sum"], keepdims=0),
        helper.make_node("Mul", ["sum", "freq"], ["arg"]),
        helper.make_node("Sin", ["arg"], ["wave"]),
        helper.make_node("Mul", ["wave", "amp"], ["big"]),
        helper.make_node("Floor", ["big"], ["whole"]),
        helper.make_node("Sub", ["big", "whole"], ["depth"]),
    ]
    inits = [
        numpy_helper.from_array(np.array([1], np.int64), "axis"),
        numpy_helper.from_array(np.array(9301.7, np.float32), "freq"),
        numpy_helper.from_array(np.array(43758.5453, np.float32), "amp"),
    ]
    make_model(
        [("image", "float32", [1, 3, "height", "width"])],
        [("depth", "float32", [1, "height", "width"])],
        nodes,
        path=path,
        initializers=inits,
    )


@pytest.fixture(scope="module")
def inverse_depth_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("align")
    return root, {
        outliers: write_colmap_scene(
            root / f"scene{int(outliers * 100)}",
            n_views=3,
            size=(64, 48),
            image_mode="inverse_depth",
            n_points=200,
            outlier_fraction=outliers,
        )
        for outliers in (0.0, 0.2)
    }


@pytest.mark.parametrize("outliers", [0.0, 0.2])
def test_exact_disparity_is_recovered_within_half_a_percent(inverse_depth_scene, outliers):
    root, infos = inverse_depth_scene
    info = infos[outliers]
    if outliers:
        assert np.mean(np.concatenate(info.points_outlier)) > 0.15
    weights = root / f"da2_{outliers}.onnx"
    # disparity = 2.5 x (stored inverse depth) + 0.3: an affine map of 1/z
    da2_model(weights, scale=2.5, offset=0.3)
    scene = load_scene(info.root)
    path = root / f"exact{outliers}.zarr"
    summary = bake(scene, load_model("depth-anything-v2", weights=weights), path)
    assert summary.failed == {} and summary.methods == {"sparse": 3}
    prior = priorbake.open_cache(path).prior("depth-anything-v2")
    assert prior.attrs["depth"]["aligned"] == "sparse"
    assert prior.attrs["depth"]["alignment"]["unaligned"] == {}
    assert np.asarray(prior.group["alignment_method"][...]).tolist() == [1, 1, 1]
    for i in range(3):
        ok = smooth_pixels(info, i)
        rel = np.abs(prior[i].depth[ok] / info.depth[i][ok] - 1.0)
        assert rel.max() < 5e-3, f"view {i}: max relative depth error {rel.max():.2e}"


@pytest.mark.parametrize("kind", ["negative", "constant", "random"])
def test_bad_models_leave_each_view_unaligned_with_the_reason(inverse_depth_scene, kind):
    root, infos = inverse_depth_scene
    info = infos[0.0]
    weights = root / f"{kind}.onnx"
    if kind == "negative":
        da2_model(weights, scale=-2.5, offset=3.0)
    elif kind == "constant":
        constant_model(weights, outputs={"depth": np.full((1, 48, 64), 0.7, np.float32)})
    else:
        random_model(weights)
    scene = load_scene(info.root)
    path = root / f"{kind}.zarr"
    summary = bake(scene, load_model("depth-anything-v2", weights=weights), path)
    assert summary.failed == {} and summary.methods == {"none": 3}
    prior = priorbake.open_cache(path).prior("depth-anything-v2")
    depth = prior.attrs["depth"]
    assert depth["aligned"] == "none" and depth["units"] == "model"
    reasons = depth["alignment"]["unaligned"]
    assert sorted(reasons) == sorted(info.names)
    for i, why in enumerate(reasons.values()):
        if kind == "negative":
            assert why.startswith("fit rejected: scale -") and "(must be > 0)" in why
        elif kind == "constant":
            assert why.startswith("the model's output is constant (0.7) at the ")
        else:
            assert why.startswith("fit rejected: ")
            assert f"(needs < {MAX_RMSE_TO_SPREAD})" in why
        assert np.isnan(prior[i].depth).all() and np.isnan(prior[i].alignment).all()
    assert np.asarray(prior.group["alignment_method"][...]).tolist() == [0, 0, 0]
    assert depth["alignment"]["acceptance"]["max_rmse_to_spread"] == MAX_RMSE_TO_SPREAD


# ----------------------------------------------------------------------- unit level


def _view(xy: np.ndarray, z: np.ndarray, size=(40, 30)) -> View:
    K = np.array([[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]])
    return View(
        name="v.png",
        image_path=Path("v.png"),
        size=size,
        K=K,
        cam_from_world=np.eye(3, 4),
        points2d=xy,
        points_depth=z,
    )


def _plane(seed=0, n=60):
    """A tilted plane's depth map (30, 40) and n sparse points on it."""
    rows, cols = np.mgrid[0:30, 0:40]
    depth = (2.0 + 0.05 * cols + 0.02 * rows).astype(np.float32)
    rng = np.random.default_rng(seed)
    xy = rng.uniform([1, 1], [38, 28], size=(n, 2))
    z = 2.0 + 0.05 * (xy[:, 0] - 0.5) + 0.02 * (xy[:, 1] - 0.5)
    return depth, xy, z


def test_reasons_are_exact_about_sparse_points():
    depth, xy, z = _plane()
    with pytest.raises(FitRejected, match=r"^no sparse points$"):
        align_to_sparse(depth, "relative", _view(None, None), None)
    outside = xy + 100.0
    with pytest.raises(FitRejected, match=r"none of the view's 60 sparse points lies inside"):
        align_to_sparse(depth, "relative", _view(outside, z), None)
    few = MIN_SPARSE_POINTS - 1
    with pytest.raises(FitRejected, match=rf"^{few} sparse points usable \(needs 8\)$"):
        align_to_sparse(depth, "relative", _view(xy[:few], z[:few]), None)


def test_few_confident_points_fall_back_to_confidence_weights():
    depth, xy, z = _plane()
    model = 0.5 * depth + 0.1  # relative depth, affine in z
    confidence = np.full(depth.shape, 0.3, np.float32)  # every point under the paper's 0.5
    got, alignment = align_to_sparse(model, "relative", _view(xy, z), confidence)
    assert alignment.method == "sparse_weighted" and alignment.points == 60
    assert alignment.scale == pytest.approx(2.0, rel=1e-6)
    assert alignment.shift == pytest.approx(-0.2, abs=1e-6)
    np.testing.assert_allclose(got, depth, rtol=1e-5)
    # enough confident points: the paper's mask alone
    confidence[:, :20] = 0.9
    _, alignment = align_to_sparse(model, "relative", _view(xy, z), confidence)
    in_left = int((xy[:, 0] < 20).sum())
    assert CONFIDENT < 0.9 and alignment.method == "sparse" and alignment.points == in_left
    # confidence 0 everywhere: nothing to weight
    with pytest.raises(FitRejected, match=r"^0 sparse points with confidence > 0 \(needs 8\)$"):
        align_to_sparse(model, "relative", _view(xy, z), np.zeros(depth.shape, np.float32))


def test_weighted_fit_ignores_low_weight_outliers():
    depth, xy, z = _plane(n=80)
    z_bad = z.copy()
    z_bad[:30] *= 3.0  # outliers, at low confidence
    confidence = np.full(depth.shape, 0.4, np.float32)
    cols = np.clip(xy[:30, 0].astype(int), 0, 39)
    rows = np.clip(xy[:30, 1].astype(int), 0, 29)
    confidence[rows, cols] = 0.02
    _, alignment = align_to_sparse(depth, "metric", _view(xy, z_bad), confidence)
    assert alignment.method == "sparse_weighted"
    assert alignment.scale == pytest.approx(1.0, rel=1e-5)


def test_accept_fit_names_every_number():
    target = np.linspace(1.0, 2.0, 20)
    inliers = np.ones(20, bool)
    accept_fit(1.0, 0.01, target, inliers)  # believable: no exception
    spread = float(np.std(target))
    with pytest.raises(FitRejected) as err:
        accept_fit(-3.0, 0.4 * spread, target, inliers)
    assert str(err.value) == (
        f"fit rejected: scale -3 (must be > 0), 20/20 inliers, inlier rmse {0.4 * spread:.3g} = "
        f"0.40 x the spread {spread:.3g} of the depth targets"
    )
    few = np.zeros(20, bool)
    few[:6] = True
    with pytest.raises(FitRejected, match=r"6/20 inliers \(needs 50%\)"):
        accept_fit(1.0, 0.0001, target, few)
    with pytest.raises(FitRejected, match=r"0.90 x the spread .* \(needs < 0.5\)"):
        accept_fit(1.0, 0.9 * spread, target, inliers)


def test_pass_scale_is_used_before_a_per_view_fit():
    depth, xy, z = _plane()
    offered = PassAlignment(mode="pass", scale=Alignment("pass", 4.0, 0.0, 0.0, 100, 100))
    got, alignment = align_view(_view(xy, z), depth / 4.0, "relative", None, offered)
    assert alignment.method == "pass" and alignment.scale == 4.0
    np.testing.assert_allclose(got, depth, rtol=1e-6)
    # per-view mode: the view's own affine fit comes first
    _, alignment = align_view(_view(xy, z), depth / 4.0, "relative", None, PassAlignment())
    assert alignment.method == "sparse" and alignment.scale == pytest.approx(4.0, rel=1e-6)
    # nothing believable: the reasons of every attempt
    offered = PassAlignment(mode="pass", reasons=["per-pass scale fit rejected: x"])
    _, alignment = align_view(_view(None, None), depth, "relative", None, offered)
    assert alignment.method == "none"
    assert alignment.reason == "no sparse points; per-pass scale fit rejected: x"


def test_scene_depth_is_positive_finite_or_nan_by_hand():
    """A fitted disparity inverts to depth; a fit that is not positive (0, negative,
    NaN), a disparity so small that its inverse overflows float32, and an infinite
    disparity (depth 0) are NaN. Depth kinds are the affine map, kept where in (0, inf)."""
    from priorbake.geometry.affine_depth import apply_scale_shift, fitted_depth, positive_depth

    d = np.array([[2.0, 0.0, -1.0, np.nan, np.inf, 1e-39, 6.0]], np.float32)
    nan = np.nan
    # 1 / (0.5 d): 1, 1/0, 1/-0.5, NaN, 1/inf = 0, 1/(5e-40) = inf, 1/3
    np.testing.assert_array_equal(
        fitted_depth(d, 0.5, 0.0, "disparity"),
        np.array([[1.0, nan, nan, nan, nan, nan, np.float32(1) / np.float32(3)]], np.float32),
    )
    # 2 d - 1: 3, -1, -3, NaN, inf, -1, 11
    np.testing.assert_array_equal(
        fitted_depth(d, 2.0, -1.0, "relative"),
        np.array([[3.0, nan, nan, nan, nan, nan, 11.0]], np.float32),
    )
    rng = np.random.default_rng(3)
    noisy = rng.normal(0.0, 2.0, (37, 41)).astype(np.float32)
    noisy.flat[:6] = [0.0, -0.0, np.inf, -np.inf, np.nan, 1e-45]
    for kind in ("disparity", "relative", "metric"):
        for scale, shift in ((0.7, 0.2), (-0.3, 0.1), (1e30, 0.0)):
            got = fitted_depth(noisy, scale, shift, kind)
            assert got.dtype == np.float32
            want = positive_depth(apply_scale_shift(noisy, scale, shift, kind))
            np.testing.assert_array_equal(got, want)
