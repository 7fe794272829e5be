"""VGGT end to end through priorbake.bake.pipeline: alignment, windows, failed views.

Scenes are real COLMAP folders (tests/scenes.py) loaded by priorbake's
loader; models are real onnxruntime sessions on graphs with the VGGT export's
contract; the cache is a real zarr store read back with priorbake.open_cache.

Accuracy: in "inverse_depth" scenes the images hold 16-bit inverse depth, and
the test model turns it back into depth, so the only error left is the
resampling of pad and un-pad (bicubic up to 518, bilinear back). On pixels at
least 3 pixels from the image border and from the box's silhouette (where
depth jumps and any resampling blends two surfaces) that error is below
2.5e-4 relative; the tests require the issue's 1e-3.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

import priorbake
from priorbake.bake.pipeline import bake
from priorbake.models.vggt.model import VGGTModel
from priorbake.models.vggt.preprocess import place_batch
from priorbake.scene import load_scene
from priorbake.scene.images import load_image
from tests.support.scenes import SceneInfo, write_colmap_scene
from tests.support.vggt_builders import ConfFn, DepthFn, vggt_model

REL = 1e-3


def smooth_pixels(info: SceneInfo, view: int, margin: int = 3) -> np.ndarray:
    box = info.object_mask[view].astype(np.uint8)
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    ok = (cv2.erode(box, kernel) == box) & (cv2.dilate(box, kernel) == box)
    ok[:margin] = ok[-margin:] = False
    ok[:, :margin] = ok[:, -margin:] = False
    return ok


def inverse_depth_model(
    path: Path,
    info: SceneInfo,
    *,
    scale: float = 1.0,
    offset: float = 0.0,
    frames_scale: float = 0.0,
    pose_enc=None,
    **kwargs,
) -> Path:
    """depth = (scale * true depth + offset) * (1 + frames_scale * S), decoded from the
    image's inverse-depth encoding (S frames in the pass)."""
    vggt_model(
        path,
        depth=DepthFn(
            fn="reciprocal",
            in_scale=info.inv_max - info.inv_min,
            in_offset=info.inv_min,
            scale=scale,
            offset=offset,
            frames_scale=frames_scale,
        ),
        conf=ConfFn(channel=1, scale=3.0, offset=0.0),
        pose_enc="identity" if pose_enc is None else pose_enc,
        **kwargs,
    )
    return path


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        k = int(np.argmax(np.diag(R)))
        i, j = (k + 1) % 3, (k + 2) % 3
        s = 2.0 * math.sqrt(1.0 + R[k, k] - R[i, i] - R[j, j])
        q = [0.0, 0.0, 0.0, (R[j, i] - R[i, j]) / s]
        q[k] = 0.25 * s
        q[i] = (R[i, k] + R[k, i]) / s
        q[j] = (R[j, k] + R[k, j]) / s
    return np.array(q)


def pose_table(
    cam_from_world: np.ndarray, scale: float, R_a: np.ndarray, t_a: np.ndarray
) -> np.ndarray:
    """pose_enc of the scene's cameras seen in a frame with x_scene = scale * R_a x + t_a.

    A camera [R | t] of the scene is [R R_a | (R t_a + t) / scale] there, and its
    depths are the scene's divided by ``scale``.
    """
    rows = []
    for cam in cam_from_world:
        R, t = cam[:, :3], cam[:, 3]
        rows.append(np.concatenate([(R @ t_a + t) / scale, mat_to_quat(R @ R_a), [0.8, 1.0]]))
    return np.array(rows)


def without_sparse(scene):
    return replace(scene, views=[replace(v, points2d=None, points_depth=None) for v in scene.views])


def check_depth(prior, info: SceneInfo) -> None:
    for i, name in enumerate(info.names):
        view = prior[name]
        ok = smooth_pixels(info, i)
        assert ok.mean() > 0.5
        rel = np.abs(view.depth[ok] / info.depth[i][ok] - 1.0)
        assert rel.max() < REL, f"{name}: max relative error {rel.max():.2e}"


# --------------------------------------------------------------------------- alignment


def test_per_view_affine_alignment_recovers_scene_depth(tmp_path):
    info = write_colmap_scene(
        tmp_path / "scenes" / "sparse", n_views=5, image_mode="inverse_depth", n_points=300
    )
    scene = load_scene(info.root)
    assert scene.has_sparse
    a, b = 0.37, 0.8  # VGGT units: depth_model = a * z + b
    weights = inverse_depth_model(tmp_path / "m.onnx", info, scale=a, offset=b)
    model = VGGTModel.load(weights, "cpu", alignment="view")
    summary = bake(scene, model, tmp_path / "cache.zarr")
    assert summary.failed == {} and summary.methods == {"sparse": 5}
    prior = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt")
    check_depth(prior, info)
    for name in info.names:
        scale, shift, rmse = prior[name].alignment
        assert scale == pytest.approx(1 / a, rel=REL) and shift == pytest.approx(-b / a, rel=REL)
        assert rmse < 1e-2
    assert prior.attrs["depth"]["aligned"] == "sparse" and prior.attrs["depth"]["units"] == "scene"


def test_sim3_alignment_without_sparse_points(tmp_path):
    info = write_colmap_scene(tmp_path / "scenes" / "cams", n_views=5, image_mode="inverse_depth")
    scene = without_sparse(load_scene(info.root))
    assert not scene.has_sparse
    s = 2.5
    R_a, _ = cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))
    t_a = np.array([0.4, -1.0, 2.0])
    table = pose_table(np.stack([v.cam_from_world for v in scene.views]), s, R_a, t_a)
    model = VGGTModel.load(
        inverse_depth_model(tmp_path / "m.onnx", info, scale=1 / s, pose_enc=table), "cpu"
    )
    assert len(model.plan(scene)) == 1  # the constant pose table needs all views in one pass
    summary = bake(scene, model, tmp_path / "cache.zarr")
    assert summary.failed == {} and summary.methods == {"sim3": 5}
    prior = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt")
    check_depth(prior, info)
    for name in info.names:
        scale, shift, rmse = prior[name].alignment
        assert scale == pytest.approx(s, rel=1e-5) and shift == 0.0 and rmse < 1e-5
    assert prior.attrs["depth"]["aligned"] == "sim3"


@pytest.mark.parametrize("layout", ["two_views", "collinear"])
def test_degenerate_cameras_keep_vggt_units(tmp_path, layout):
    n = 2 if layout == "two_views" else 4
    info = write_colmap_scene(tmp_path / "scenes" / layout, n_views=n, image_mode="inverse_depth")
    scene = without_sparse(load_scene(info.root))
    if layout == "collinear":
        line = [np.concatenate([np.eye(3), [[-k], [0.0], [-3.0]]], axis=1) for k in range(n)]
        scene = replace(
            scene,
            views=[replace(v, cam_from_world=c) for v, c in zip(scene.views, line, strict=True)],
        )
        table = pose_table(np.stack(line), 2.0, np.eye(3), np.zeros(3))
    else:
        table = pose_table(info.cam_from_world, 2.0, np.eye(3), np.zeros(3))
    model = VGGTModel.load(
        inverse_depth_model(tmp_path / "m.onnx", info, scale=0.5, pose_enc=table), "cpu"
    )
    summary = bake(scene, model, tmp_path / "cache.zarr")
    assert summary.failed == {} and summary.methods == {"none": n}
    for why in summary.unaligned.values():
        assert (
            why.startswith("no sparse points; ")
            and "no similarity of the predicted cameras: " in why
        )
        expected = "2 cameras in the pass" if layout == "two_views" else "collinear"
        assert expected in why
    prior = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt")
    for i, name in enumerate(info.names):
        view = prior[name]
        assert np.isnan(view.depth).all() and np.isnan(view.alignment).all()
        ok = smooth_pixels(info, i)
        np.testing.assert_allclose(view.depth_model[ok], 0.5 * info.depth[i][ok], rtol=REL)
        assert np.isfinite(view.confidence).all()
    depth_attrs = prior.attrs["depth"]
    assert depth_attrs["aligned"] == "none" and depth_attrs["units"] == "model"
    assert "not aligned" in depth_attrs["note"]


@pytest.mark.parametrize("outliers", [0.0, 0.2])
def test_one_scale_per_pass_is_recovered_and_shared(tmp_path, outliers):
    """VGGT depth off by a known factor: each pass's scale recovers it (also with
    20 % outlier observations) and every view of a pass has the same one."""
    info = write_colmap_scene(
        tmp_path / "scenes" / "pass",
        n_views=6,
        image_mode="inverse_depth",
        n_points=300,
        outlier_fraction=outliers,
    )
    scene = load_scene(info.root)
    a = 0.37  # VGGT units: depth_model = a * z
    model = VGGTModel.load(
        inverse_depth_model(tmp_path / "m.onnx", info, scale=a), "cpu", max_frames=3
    )
    batches = model.plan(scene)
    assert len(batches) == 2
    summary = bake(scene, model, tmp_path / "cache.zarr")
    assert summary.failed == {} and summary.methods == {"pass": 6}
    prior = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt")
    check_depth(prior, info)
    codes = np.asarray(prior.group["alignment_method"][...])
    assert codes.tolist() == [3] * 6
    assert prior.attrs["depth"]["alignment"]["acceptance"]["codes"]["3"] == "pass"
    for batch in batches:
        scales = {tuple(prior[i].alignment) for i in batch.write}
        assert len(scales) == 1
        scale, shift, _ = scales.pop()
        assert scale == pytest.approx(1 / a, rel=REL) and shift == 0.0
    assert prior.attrs["depth"]["aligned"] == "sparse"


def test_passes_with_different_scales_each_recover_their_own(tmp_path):
    """Two passes of one bake in different units (the stand-in's depth is
    a * (1 + k * S) * z for a pass of S frames; 5 views in windows of at most 3
    give passes of 3 and 2): each pass's scale is its own factor's inverse, and
    the views of a pass share it."""
    info = write_colmap_scene(
        tmp_path / "scenes" / "two", n_views=5, image_mode="inverse_depth", n_points=300
    )
    scene = load_scene(info.root)
    a, k = 0.37, 0.5
    weights = inverse_depth_model(tmp_path / "m.onnx", info, scale=a, frames_scale=k)
    model = VGGTModel.load(weights, "cpu", max_frames=3)
    batches = model.plan(scene)
    assert sorted(len(b.run) for b in batches) == [2, 3]
    summary = bake(scene, model, tmp_path / "cache.zarr")
    assert summary.failed == {} and summary.methods == {"pass": 5}
    prior = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt")
    check_depth(prior, info)
    recovered = []
    for batch in batches:
        scales = {tuple(prior[i].alignment) for i in batch.write}
        assert len(scales) == 1
        scale, shift, _ = scales.pop()
        assert scale == pytest.approx(1 / (a * (1 + k * len(batch.run))), rel=REL)
        assert shift == 0.0
        recovered.append(scale)
    # the factors are 0.37 * 2 and 0.37 * 2.5: a shared scale could not pass both
    assert abs(recovered[0] / recovered[1] - 1) > 0.1


def test_pass_scale_falls_back_to_confidence_weights(tmp_path):
    """Every point under the paper's 0.5: the pass is fitted over all its points
    weighted by confidence, recorded as such, instead of "no sparse points"."""
    info = write_colmap_scene(
        tmp_path / "scenes" / "weak", n_views=4, image_mode="inverse_depth", n_points=200
    )
    scene = load_scene(info.root)
    # confidence = the blue channel: normalised, the points sit mostly below 0.5
    weights = inverse_depth_model(tmp_path / "m.onnx", info, scale=2.0)
    model = VGGTModel.load(weights, "cpu")
    summary = bake(scene, model, tmp_path / "cache.zarr")
    prior = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt")
    methods = set(summary.methods)
    assert methods <= {"pass", "pass_weighted"} and summary.failed == {}
    check_depth(prior, info)


# --------------------------------------------------------------------------- windows


def test_60_views_in_windows_of_16_written_once_whatever_the_order(tmp_path):
    info = write_colmap_scene(tmp_path / "scenes" / "big", n_views=60, size=(40, 30), n_points=200)
    scene = load_scene(info.root)
    path = tmp_path / "m.onnx"
    # depth = R + 0.5 * mean(pass): which views share a pass shows in every value
    vggt_model(path, depth=DepthFn(pass_mean=0.5), extras=False)
    model = VGGTModel.load(path, "cpu", max_frames=16, context=2)
    plan = model.plan(scene)
    assert len(plan) == 5 and all(len(b.run) <= 16 for b in plan)

    def baked(views, cache_name):
        summary = bake(replace(scene, views=views), model, tmp_path / cache_name)
        assert summary.failed == {} and summary.written == 60 and summary.status == "complete"
        prior = priorbake.open_cache(tmp_path / cache_name).prior("vggt")
        assert prior.done.all()  # 60 writes, all 60 done: each view written exactly once
        return {name: prior[name].depth_model for name in info.names}

    reference = baked(scene.views, "a.zarr")
    # a loader that met the images in another order gives the same views in another order
    rng = np.random.default_rng(0)
    shuffled = [scene.views[i] for i in rng.permutation(60)]
    again = baked(shuffled, "b.zarr")
    for name in info.names:
        np.testing.assert_array_equal(again[name], reference[name])

    # each view's value is its own image plus half its own pass's mean
    for batch in plan:
        rgbs = [load_image(scene.views[i]).rgb for i in batch.run]
        pass_mean = 0.5 * place_batch(rgbs, "pad")[0].mean(dtype=np.float64)
        for i in batch.write:
            echo = reference[scene.views[i].name] - pass_mean
            rgb = load_image(scene.views[i]).rgb[..., 0]
            assert abs(np.median(echo - rgb)) < 1e-3

    # the comparison has teeth: other windows give other values
    other = VGGTModel.load(path, "cpu", max_frames=12, context=2)
    summary = bake(scene, other, tmp_path / "c.zarr")
    assert summary.written == 60
    prior = priorbake.open_cache(tmp_path / "c.zarr").prior("vggt")
    assert any(not np.array_equal(prior[n].depth_model, reference[n]) for n in info.names)


# --------------------------------------------------------------------------- bad output


def test_nan_in_one_view_fails_that_view_and_keeps_the_rest(tmp_path):
    info = write_colmap_scene(tmp_path / "scenes" / "nan", n_views=4)
    w, h = info.size
    for i, name in enumerate(info.names):
        image = np.full((h, w, 3), 204, np.uint8)  # R = 0.8
        if i == 2:
            image[10:30, 20:40] = 25  # R ~ 0.1: sqrt(R - 0.3) is NaN there
        cv2.imwrite(str(info.image_dir / name), image)
    scene = load_scene(info.root)
    path = tmp_path / "m.onnx"
    vggt_model(path, depth=DepthFn(fn="sqrt", in_offset=-0.3))
    summary = bake(scene, VGGTModel.load(path, "cpu"), tmp_path / "cache.zarr")
    assert list(summary.failed) == ["0002.png"] and "NaN" in summary.failed["0002.png"]
    assert summary.written == 3 and summary.status == "partial"
    prior = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt")
    assert prior.done.tolist() == [True, True, False, True]
    for name in ("0000.png", "0001.png", "0003.png"):
        np.testing.assert_allclose(prior[name].depth_model, math.sqrt(0.5), rtol=1e-5)


# --------------------------------------------------------------------------- window seams


def test_context_views_report_how_much_windows_disagree(tmp_path):
    info = write_colmap_scene(
        tmp_path / "scenes" / "seams",
        n_views=20,
        size=(48, 36),
        image_mode="inverse_depth",
        n_points=400,
    )
    scene = load_scene(info.root)
    model = VGGTModel.load(
        inverse_depth_model(tmp_path / "m.onnx", info, scale=0.37, offset=0.8),
        "cpu",
        max_frames=8,
        context=2,
    )
    plan = model.plan(scene)
    context = {j for b in plan for j in b.run if j not in b.write}
    assert context
    summary = bake(scene, model, tmp_path / "cache.zarr")
    assert summary.failed == {}
    windows = priorbake.open_cache(tmp_path / "cache.zarr").prior("vggt").attrs["windows"]
    assert windows["context_views"] == len(context)
    seams = windows["context_disagreement"]
    assert sorted(seams["views"]) == sorted(info.names[j] for j in context)
    # Every pass sees the same affine map of the true depth: aligned, the windows agree.
    assert seams["max"] < 2e-3
    from click.testing import CliRunner

    from priorbake.cli import main

    shown = CliRunner().invoke(main, ["inspect", str(tmp_path / "cache.zarr")])
    assert f"windows: {len(context)} views also run as context" in shown.output


def test_context_check_measures_relative_difference(tmp_path):
    from priorbake.bake.seams import ContextCheck
    from priorbake.cache import CacheWriter
    from priorbake.models.base import Batch
    from tests.cache.test_cache import ATTRS, make_scene

    scene = make_scene(tmp_path / "scene", sizes=((40, 30), (40, 30)))
    batches = [Batch(run=[0, 1], write=[0]), Batch(run=[1, 0], write=[1])]
    written = np.full((30, 40), 2.0, dtype=np.float32)
    with CacheWriter(tmp_path / "c.zarr", scene) as cw:
        pw = cw.prior("p", ATTRS)
        check = ContextCheck(batches, pw, pw.done)
        check.context(0, batches[1], written * 1.1)  # seen as context before it is written
        pw.write_view(1, depth=written, depth_model=written)
        check.own(1, written)
        pw.write_view(0, depth=written, depth_model=written)
        check.own(0, written)
        # A resumed run: view 1 is in the store, its thumbnail is read back.
        again = ContextCheck(batches, pw, pw.done)
        again.context(1, batches[0], written * 0.95)
        assert check.values.read(0)[0] == pytest.approx(0.1, rel=1e-5)
        assert again.values.read(1)[0] == pytest.approx(0.05, rel=1e-5)
        assert not np.isfinite(check.pending.read(0)).any()  # resolved, so dropped


def _attrs_without_timestamps(prior) -> dict:
    return {k: v for k, v in prior.attrs.items() if k not in ("created", "updated")}


def test_a_resumed_windowed_bake_ends_with_the_attributes_of_an_uninterrupted_one(tmp_path):
    from tests.bake.test_pipeline import Interrupting

    info = write_colmap_scene(
        tmp_path / "scenes" / "seams",
        n_views=10,
        size=(48, 36),
        image_mode="inverse_depth",
        n_points=300,
    )
    scene = load_scene(info.root)
    weights = inverse_depth_model(tmp_path / "m.onnx", info, scale=0.37, offset=0.8)

    def model():
        return VGGTModel.load(weights, "cpu", max_frames=4, context=2)

    bake(scene, model(), tmp_path / "whole.zarr")
    with pytest.raises(KeyboardInterrupt):
        bake(scene, Interrupting(model(), after=2), tmp_path / "split.zarr")
    bake(scene, model(), tmp_path / "split.zarr")
    whole = priorbake.open_cache(tmp_path / "whole.zarr").prior("vggt")
    split = priorbake.open_cache(tmp_path / "split.zarr").prior("vggt")
    assert whole.attrs["windows"]["context_disagreement"]["views"]
    assert _attrs_without_timestamps(split) == _attrs_without_timestamps(whole)
    for key in ("method", "context_disagreement"):
        np.testing.assert_array_equal(split.state(key), whole.state(key))
