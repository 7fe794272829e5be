"""Evaluation: metric values on constructed cases, ground-truth readers, cache reports, bad input."""

from __future__ import annotations

import json
import math
import shutil

import cv2
import numpy as np
import pytest

from priorbake.bake.pipeline import prior_attrs
from priorbake.cache.writer import CacheWriter
from priorbake.errors import InputError
from priorbake.evaluate.evaluation import TABLE_COLUMNS, evaluate_cache
from priorbake.evaluate.ground_truth import read_ground_truth
from priorbake.evaluate.metrics import (
    ause,
    depth_metrics,
    error_split,
    normal_angular_error,
    random_ause,
    sparsification,
)
from priorbake.models.planesweep.model import PlaneSweepModel
from priorbake.report.plots import plot_sparsification
from priorbake.scene import load_scene
from priorbake.scene.synthetic import generate_scene

SIZE = (48, 36)


def _rotate(normal: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    a = math.radians(degrees)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K
    return (normal @ R.T).astype(np.float32)


# --------------------------------------------------------------------------- metrics


def test_depth_metrics_perfect_and_scaled():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 5, (6, 8)).astype(np.float32)
    gt[0, 0] = np.nan
    m = depth_metrics(gt.copy(), gt)
    assert m == {"abs_rel": 0.0, "rmse": 0.0, "delta_1_25": 1.0, "pixels": 47}
    m = depth_metrics(1.1 * gt, gt)
    assert m["abs_rel"] == pytest.approx(0.1, rel=1e-6)
    assert m["rmse"] == pytest.approx(
        0.1 * np.sqrt(np.nanmean(gt.astype(np.float64) ** 2)), rel=1e-6
    )
    assert m["delta_1_25"] == 1.0
    assert depth_metrics(1.3 * gt, gt)["delta_1_25"] == 0.0
    mask = np.zeros(gt.shape, bool)
    mask[1] = True
    assert depth_metrics(2 * gt, gt, mask)["pixels"] == 8
    assert math.isnan(depth_metrics(gt, gt, np.zeros(gt.shape, bool))["abs_rel"])


def test_depth_metrics_shape_errors():
    from priorbake.errors import ShapeError

    with pytest.raises(ShapeError, match=r"^pred: expected shape \(6, 8\), got \(6, 7\)$"):
        depth_metrics(np.ones((6, 7), np.float32), np.ones((6, 8), np.float32))
    with pytest.raises(ShapeError, match=r"^gt: expected shape \(H, W\), got \(6, 8, 1\)$"):
        depth_metrics(np.ones((6, 8), np.float32), np.ones((6, 8, 1), np.float32))


@pytest.mark.parametrize("degrees", [0.0, 5.0, 30.0, 90.0])
def test_normal_angular_error_is_the_rotation_angle(degrees):
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(5, 6, 3))
    gt /= np.linalg.norm(gt, axis=-1, keepdims=True)
    # rotate each normal about an axis perpendicular to it: the angle between them is exactly `degrees`
    axis = np.cross(gt, np.array([0.3, -0.2, 0.9]))
    out = np.empty_like(gt)
    for idx in np.ndindex(5, 6):
        out[idx] = _rotate(gt[idx][None], axis[idx], degrees)[0]
    err = normal_angular_error(out.astype(np.float32), gt.astype(np.float32))
    np.testing.assert_allclose(err, degrees, atol=1e-3)
    gt[0, 0] = np.nan
    assert np.isnan(normal_angular_error(out, gt)[0, 0])


def test_sparsification_hand_computed():
    error = np.array([4.0, 3.0, 2.0, 1.0])
    fractions, curve, oracle = sparsification(error, -error, steps=4)  # confidence = oracle order
    np.testing.assert_allclose(fractions, [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(oracle, [2.5, 2.0, 1.5, 1.0])
    np.testing.assert_allclose(curve, oracle)
    assert ause(error, -error, steps=4) == 0.0
    # the worst ordering: the most confident pixel has the largest error
    _, curve, _ = sparsification(error, error, steps=4)
    np.testing.assert_allclose(curve, [2.5, 3.0, 3.5, 4.0])
    assert ause(error, error, steps=4) == pytest.approx(0.25 * (0.5 + 1.5 + 2.5))
    assert random_ause(error, steps=4) == pytest.approx(0.25 * (0.25 + 0.75 + 1.25))


def test_tied_confidence_is_the_random_baseline_exactly():
    rng = np.random.default_rng(2)
    error = rng.exponential(size=1000)
    assert ause(error, np.zeros(1000)) == pytest.approx(random_ause(error), rel=1e-12)


def test_shuffled_confidence_is_near_random_and_the_oracle_is_zero():
    rng = np.random.default_rng(3)
    error = rng.exponential(size=20000)
    shuffled = rng.permutation(-error)
    assert ause(error, shuffled) == pytest.approx(random_ause(error), rel=0.1)
    assert ause(error, -error) == pytest.approx(0.0, abs=1e-12)
    # a noisy but informative confidence lies in between
    noisy = -error + rng.normal(scale=1.0, size=error.shape)
    assert 0 < ause(error, noisy) < 0.7 * random_ause(error)


def test_error_split():
    error = np.array([1.0, 2.0, 3.0, 10.0])
    conf = np.array([0.9, 0.8, 0.5, 0.1])
    assert error_split(error, conf) == {"above": 1.5, "below": 6.5, "fraction_above": 0.5}


# --------------------------------------------------------------------------- ground truth


def test_read_shiny_blender_normals(tmp_path):
    # a world-space normal image (RGB = (n + 1) / 2, 16-bit, alpha = mask) of the world "up" direction
    h, w = 4, 5
    up = np.array([0.0, 0.0, 1.0])
    rgb = np.broadcast_to((up + 1) / 2, (h, w, 3))
    img = np.zeros((h, w, 4), np.uint16)
    img[..., :3] = np.round(rgb[..., ::-1] * 65535)
    img[..., 3] = 65535
    img[0, 0, 3] = 0
    (tmp_path / "test").mkdir()
    cv2.imwrite(str(tmp_path / "test" / "r_7_normal.png"), img)
    angle = math.radians(30)
    R = np.array(
        [[1, 0, 0], [0, math.cos(angle), -math.sin(angle)], [0, math.sin(angle), math.cos(angle)]]
    )
    cam_from_world = np.hstack([R, [[0.0], [0.0], [5.0]]])
    depth, normal = read_ground_truth(tmp_path, "test/r_7.png", cam_from_world)
    assert depth is None
    assert np.isnan(normal[0, 0]).all()
    np.testing.assert_allclose(
        normal[1:, 1:], np.broadcast_to(R @ up, (h - 1, w - 1, 3)), atol=1e-4
    )
    with pytest.raises(InputError, match="world-space normals need the view's camera"):
        read_ground_truth(tmp_path, "test/r_7.png")
    assert read_ground_truth(tmp_path, "test/r_8.png", cam_from_world) == (None, None)


# --------------------------------------------------------------------------- evaluating a cache


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate") / "tiny"
    generate_scene(root, n_views=3, size=SIZE, seed=1, points_per_view=30)
    return root


def _attrs(depth_kind: str) -> dict:
    attrs = prior_attrs(PlaneSweepModel())
    attrs["depth"] = {
        "kind": depth_kind,
        "units": "scene" if depth_kind == "scene" else "model",
        "aligned": "native" if depth_kind == "scene" else "none",
    }
    return attrs


def _write_cache(tiny, path, priors: dict):
    """priors: name -> (depth_kind, fn(i, gt_depth, gt_normal) -> write_view kwargs)."""
    scene = load_scene(str(tiny))
    with CacheWriter(path, scene) as cw:
        for name, (kind, maps) in priors.items():
            pw = cw.prior(name, _attrs(kind), has_confidence=True)
            for i, view in enumerate(scene.views):
                stem = view.name[:-4]
                gt = np.load(tiny / "depth_gt" / f"{stem}.npy")
                gt_n = np.load(tiny / "normal_gt" / f"{stem}.npy")
                pw.write_view(i, **maps(i, gt, gt_n))
            pw.finish()
        cw.finish()
    return path


def _conf_from_error(err):
    return np.clip(1.0 - err, 0.0, 1.0).astype(np.float32)


def test_evaluate_known_priors_side_by_side(tiny, tmp_path):
    rng = np.random.default_rng(0)

    def exact(i, gt, gt_n):
        c = rng.uniform(0.6, 1.0, gt.shape).astype(np.float32)
        return {
            "depth": gt,
            "depth_model": gt,
            "normal": gt_n,
            "confidence": c,
            "confidence_raw": c,
        }

    def scaled(i, gt, gt_n):
        c = rng.uniform(0.0, 1.0, gt.shape).astype(np.float32)
        axis = np.cross(gt_n, np.array([0.3, -0.2, 0.9], np.float32))
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # Rodrigues for a perpendicular axis: n cos a + (axis x n) sin a
        a = math.radians(10.0)
        rotated = gt_n * math.cos(a) + np.cross(axis, gt_n) * math.sin(a)
        return {
            "depth": 1.1 * gt,
            "depth_model": gt,
            "normal": rotated.astype(np.float32),
            "confidence": c,
            "confidence_raw": c,
        }

    def unaligned(i, gt, gt_n):
        # depth up to scale and shift only: eval fits them per view to the ground truth
        c = np.ones(gt.shape, np.float32)
        return {
            "depth": np.full(gt.shape, np.nan, np.float32),
            "depth_model": (2.0 * gt + 1.0).astype(np.float32),
            "confidence": c,
            "confidence_raw": c,
        }

    path = _write_cache(
        tiny,
        tmp_path / "c.zarr",
        {
            "exact": ("scene", exact),
            "scaled": ("scene", scaled),
            "unaligned": ("relative", unaligned),
        },
    )
    report = evaluate_cache(path, ["exact", "scaled", "unaligned"])
    assert report.scene_root == str(tiny.resolve())
    assert [r["prior"] for r in report.rows] == ["exact"] * 3 + ["scaled"] * 3 + ["unaligned"] * 3
    e, s, u = (report.summary[k] for k in ("exact", "scaled", "unaligned"))
    assert e["abs_rel"] == pytest.approx(0.0, abs=1e-6) and e["rmse"] == pytest.approx(
        0.0, abs=1e-5
    )
    assert e["delta_1_25"] == 1.0 and e["confident_fraction"] == pytest.approx(1.0)
    assert e["normal_median"] < 0.1  # float16 storage
    assert s["abs_rel"] == pytest.approx(0.1, rel=1e-3)
    assert s["normal_median"] == pytest.approx(10.0, abs=0.1)
    assert s["normal_mean"] == pytest.approx(10.0, abs=0.1)
    assert u["alignment"] == "per-view fit to ground truth"
    assert u["abs_rel"] == pytest.approx(0.0, abs=1e-5)
    assert e["alignment"] == "prior (native)"
    assert any("per-view fit to ground truth" in n for n in report.notes)
    # every foreground pixel once
    fg = sum(int(np.isfinite(np.load(tiny / "depth_gt" / f"{i:04d}.npy")).sum()) for i in range(3))
    assert e["foreground_pixels"] == fg
    # JSON and the table
    doc = json.loads(json.dumps(report.to_json(), allow_nan=False))
    assert doc["summary"]["scaled"]["abs_rel"] == pytest.approx(0.1, rel=1e-3)
    rows = report.table_rows()
    assert len(rows) == 9 + 3 and all(len(r) == len(TABLE_COLUMNS) for r in rows)
    assert rows[-3][:2] == ["exact", "scene"]
    png = plot_sparsification(report, tmp_path / "plot.png")
    img = cv2.imread(str(png))
    assert img.shape == (480, 720, 3) and (img < 250).any()


def test_confidence_quality(tiny, tmp_path):
    rng = np.random.default_rng(4)

    def noisy(i, gt, gt_n):
        err = np.abs(rng.normal(scale=0.05, size=gt.shape)).astype(np.float32)
        return {
            "depth": gt * (1 + err),
            "depth_model": gt,
            "normal": gt_n,
            "confidence": _conf_from_error(10 * err),
            "confidence_raw": _conf_from_error(10 * err),
        }

    def shuffled(i, gt, gt_n):
        err = np.abs(rng.normal(scale=0.05, size=gt.shape)).astype(np.float32)
        c = rng.uniform(0, 1, gt.shape).astype(np.float32)
        return {
            "depth": gt * (1 + err),
            "depth_model": gt,
            "normal": gt_n,
            "confidence": c,
            "confidence_raw": c,
        }

    path = _write_cache(
        tiny, tmp_path / "q.zarr", {"oracle": ("scene", noisy), "random": ("scene", shuffled)}
    )
    report = evaluate_cache(path, ["oracle", "random"])
    o, r = report.summary["oracle"], report.summary["random"]
    assert o["ause"] < 0.05 * o["ause_random"]  # float16 confidence ties aside, the oracle order
    assert r["ause_ratio"] == pytest.approx(1.0, abs=0.1)
    assert o["abs_rel_above"] < o["abs_rel_below"]
    assert o["abs_rel_confident"] < 0.05 < o["abs_rel_below"]
    curves = report.curves["oracle"]
    assert len(curves["fractions"]) == 20 and curves["curve"][0] == pytest.approx(o["abs_rel"])


def test_bad_inputs(tiny, tmp_path):
    def maps(i, gt, gt_n):
        return {
            "depth": gt,
            "depth_model": gt,
            "normal": gt_n,
            "confidence": np.ones_like(gt),
            "confidence_raw": np.ones_like(gt),
        }

    path = _write_cache(
        tiny, tmp_path / "b.zarr", {"alpha": ("scene", maps), "beta": ("scene", maps)}
    )
    with pytest.raises(
        InputError,
        match=rf"^{tmp_path / 'b.zarr'}: no prior 'vggt' \(the cache has: alpha, beta\); pick one with --prior$",
    ):
        evaluate_cache(path, ["alpha", "vggt"])
    empty = tmp_path / "no_gt"
    empty.mkdir()
    with pytest.raises(
        InputError,
        match=(
            rf"^{empty}: no ground truth for the cache's views \(looked for depth_gt/0000.npy, normal_gt/0000.npy, "
            r"0000_normal.png and the same for the other views\); eval needs ground-truth depth or normal maps beside the images$"
        ),
    ):
        evaluate_cache(path, ["alpha"], empty)
    other = tmp_path / "other"
    shutil.copytree(tiny, other)
    for i in range(3):
        np.save(other / "depth_gt" / f"{i:04d}.npy", np.ones((18, 24), np.float32))
        np.save(other / "normal_gt" / f"{i:04d}.npy", np.ones((18, 24, 3), np.float32))
    with pytest.raises(
        InputError,
        match=(
            rf"^{other / 'depth_gt' / '0000.npy'}: ground truth is 24x18 but prior 'alpha' stores 0000.png at 48x36; "
            r"evaluate a cache baked at the images' resolution \(--scale 1\)$"
        ),
    ):
        evaluate_cache(path, ["alpha"], other)
    with pytest.raises(InputError, match="name at least one --prior"):
        evaluate_cache(path, [])
