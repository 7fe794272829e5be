"""Plane-sweep stereo: homographies, ranges, aggregation, and depth on a generated scene."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from priorbake.errors import InputError
from priorbake.evaluate.metrics import (
    depth_metrics,
    normal_angular_error,
    random_ause,
    sparsification,
)
from priorbake.geometry.cameras import project
from priorbake.geometry.confidence import normalize_confidence
from priorbake.geometry.normals import normals_from_depth
from priorbake.models.planesweep.cost import (
    _plane_maps,
    _winner,
    band_winner,
    coarse_size,
    coarse_window,
    fill_holes,
    peak_values,
    sweep_volume,
)
from priorbake.models.planesweep.model import (
    PlaneSweepModel,
    depth_range_from_cameras,
    depth_range_from_points,
    neighbour_groups,
    plane_homographies,
)
from priorbake.scene import load_image, load_scene
from priorbake.scene.synthetic import generate_scene, ring_cameras

SIZE = (96, 72)
N_VIEWS = 16


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("planesweep") / "demo"
    generate_scene(root, n_views=N_VIEWS, size=SIZE, seed=0, points_per_view=60)
    return root


def test_homography_maps_plane_points_to_their_projection():
    K, poses = ring_cameras(8, (64, 48))
    depths = np.array([2.5, 4.0, 7.0])
    H = plane_homographies(K, poses[0], K, poses[1], depths)
    assert H.shape == (3, 3, 3)
    rng = np.random.default_rng(0)
    pix = rng.uniform(0, 64, (20, 2))
    for d, Hd in zip(depths, H, strict=True):
        cam = np.c_[pix, np.ones(20)] @ np.linalg.inv(K).T * d  # z = d in the reference camera
        world = (cam - poses[0][:, 3]) @ poses[0][:, :3]
        xy, _ = project(world, K, poses[1])
        # the homography works in OpenCV's pixel-centre coordinates (COLMAP's minus 0.5)
        src = np.c_[pix - 0.5, np.ones(20)] @ Hd.T
        np.testing.assert_allclose(src[:, :2] / src[:, 2:], xy - 0.5, atol=1e-8)


def test_warp_of_a_fronto_parallel_plane_reproduces_the_reference():
    """A textured plane z = d rendered in two views: warping by H_d gives the reference back."""
    w, h = 64, 48
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    ref = np.hstack([np.eye(3), np.zeros((3, 1))])
    src = np.hstack([np.eye(3), np.array([[-0.3], [0.1], [0.0]])])
    d = 3.0

    def render(pose):
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = (
            np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ pose[:, :3]
        )  # world dirs
        centre = -pose[:, :3].T @ pose[:, 3]
        t = (d - centre[2]) / rays[..., 2]
        p = centre + t[..., None] * rays
        return (0.5 + 0.25 * np.sin(7 * p[..., 0]) * np.cos(5 * p[..., 1])).astype(np.float32)

    H = plane_homographies(K, ref, K, src, np.array([d]))[0]
    warped = cv2.warpPerspective(
        render(src), H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    )
    inner = np.s_[4:-4, 12:-4]  # away from the part the source does not see
    np.testing.assert_allclose(warped[inner], render(ref)[inner], atol=5e-3)


def test_depth_ranges():
    z = np.linspace(2.0, 6.0, 201)
    near, far = depth_range_from_points(z, margin=0.25)
    lo, hi = np.percentile(z, [0.5, 99.5])
    assert near == pytest.approx(lo / 1.25) and far == pytest.approx(hi * 1.25)
    assert depth_range_from_points(np.array([1.0, 2.0, np.nan])) is None
    # cameras on a ring looking at one point: its depth +- 0.75 x the median camera distance to it
    K, poses = ring_cameras(12, (64, 48))
    near, far = depth_range_from_cameras(poses, 0)
    target = np.array([0.0, 0.0, 0.35])
    z = poses[0][2, :3] @ target + poses[0][2, 3]
    centres = -np.einsum("vji,vj->vi", poses[:, :, :3], poses[:, :, 3])
    extent = 0.75 * np.median(np.linalg.norm(centres - target, axis=1))
    assert far == pytest.approx(z + extent, rel=1e-6)
    assert near == pytest.approx(max(z - extent, 0.25 * z), rel=1e-6)


def test_neighbour_groups_split_the_ring_by_side():
    K, poses = ring_cameras(12, (64, 48))
    centres = -np.einsum("vji,vj->vi", poses[:, :, :3], poses[:, :, 3])
    nbrs = [1, 11, 2, 10]  # both sides of view 0, interleaved
    groups = neighbour_groups(poses[0], centres[nbrs], 2)
    assert sorted(sorted(nbrs[i] for i in g) for g in groups) == [[1, 2], [10, 11]]
    # odd counts: the middle neighbour belongs to both sides
    groups = neighbour_groups(poses[0], centres[[1, 11, 2]], 2)
    assert len(groups) == 2 and len(set(groups[0]) & set(groups[1])) == 1
    assert neighbour_groups(poses[0], centres[[1, 11]], 2) == [[0, 1]]
    with pytest.raises(ValueError):
        neighbour_groups(poses[0], centres[:0], 1)


def _box(x, n):
    return cv2.boxFilter(
        x.astype(np.float64), -1, (n, n), normalize=False, borderType=cv2.BORDER_CONSTANT
    )


@pytest.mark.parametrize("groups", [[[0, 1], [2, 3]], [[0, 1], [1, 2]], [[0, 1, 2]]])
def test_sweep_volume_is_the_pooled_ncc_of_each_side(groups):
    rng = np.random.default_rng(3)
    h, w, n, planes = 20, 26, 5, 4
    ref = rng.normal(size=(h, w)).astype(np.float32)
    ref[:, :6] = 0.0  # no texture: correlates with nothing
    n_src = 1 + max(max(g) for g in groups)
    sources = []
    for _ in range(n_src):
        img = rng.normal(size=(h + 4, w + 4)).astype(np.float32)
        Hs = np.stack(
            [
                np.array([[1.0, 0.02 * d, d - 1.5], [0.0, 1.0, 0.5 * d], [0.0, 0.0, 1.0]])
                for d in range(planes)
            ]
        )
        sources.append((img, Hs))
    volume, best, scale = sweep_volume(ref, sources, groups, n)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    expected = np.full((planes, h, w), -np.inf)
    self_sum = _box(ref * ref, n)
    for d in range(planes):
        for g in groups:
            warped = [
                cv2.warpPerspective(sources[s][0], sources[s][1][d], (w, h), flags=flags).astype(
                    np.float64
                )
                for s in g
            ]
            cross = sum(_box(ref * x, n) for x in warped)
            energy = sum(_box(x * x, n) for x in warped)
            with np.errstate(invalid="ignore", divide="ignore"):
                ncc = cross / np.sqrt(len(g) * self_sum * np.maximum(energy, 1e-4 * n * n))
            expected[d] = np.maximum(expected[d], ncc)
    textured = self_sum > 1e-2 * n * n
    assert not textured[:, :3].any() and textured[:, 9:].all()
    assert (scale[~textured] == 0).all()
    got = volume * scale
    np.testing.assert_allclose(got[:, textured], expected[:, textured], atol=2e-5)
    assert np.abs(expected[:, textured]).max() <= 1.0 + 1e-9
    np.testing.assert_array_equal(best, volume.argmax(axis=0))


def test_winner_refines_a_parabola_and_measures_the_margin():
    inv_depths = np.linspace(1.0, 0.2, 9)
    planes = np.arange(9, dtype=np.float64)[:, None, None]
    peak = 4.3  # between planes 4 and 5
    volume = (0.9 - 0.05 * (planes - peak) ** 2) * np.ones((1, 2, 3))
    volume[0, 0, 0] = 0.95  # a rival peak far from the winner at one pixel
    volume[:, 1, 2] = -0.1  # nothing correlates
    inv, conf = _winner(volume.astype(np.float32), inv_depths)
    step = inv_depths[1] - inv_depths[0]
    np.testing.assert_allclose(inv[0, 1], inv_depths[0] + peak * step, rtol=1e-5)
    c1 = 0.9 - 0.05 * 0.3**2
    c2 = 0.9 - 0.05 * (7 - peak) ** 2  # the best plane outside 4 +- 2: plane 7
    np.testing.assert_allclose(conf[0, 1], c1 * (c1 - c2) / (1 - c2), rtol=1e-5)
    # the rival wins at plane 0, the first plane: not a valid depth
    assert np.isnan(inv[0, 0]) and conf[0, 0] == 0
    assert np.isnan(inv[1, 2]) and conf[1, 2] == 0
    # a positive scale per pixel changes neither the depth nor, multiplied back, the confidence
    inv2, conf2 = _winner(
        (volume / 2).astype(np.float32), inv_depths, scale=np.full((2, 3), 2.0, np.float32)
    )
    np.testing.assert_allclose(inv2, inv, rtol=1e-6)
    np.testing.assert_allclose(conf2, conf, rtol=1e-5)


def test_plane_maps_are_the_homographies_affine_in_inverse_depth():
    K, poses = ring_cameras(8, (40, 30))
    inv_depths = np.linspace(1 / 2.0, 1 / 8.0, 7)
    H = plane_homographies(K, poses[0], K, poses[2], 1.0 / inv_depths)
    P, e = _plane_maps(H, inv_depths, (40, 30))
    assert P.shape == (3, 30, 40) and P.dtype == np.float32
    ys, xs = np.mgrid[0:30, 0:40]
    pix = np.stack([xs, ys, np.ones_like(xs)], -1).astype(np.float64)
    for rho, Hd in zip(inv_depths, H, strict=True):
        want = pix @ Hd.T
        got = np.moveaxis(P, 0, -1) + rho * e
        np.testing.assert_allclose(
            got[..., :2] / got[..., 2:], want[..., :2] / want[..., 2:], atol=2e-3
        )


def _textured_sources(rng, n, size):
    w, h = size
    out = []
    for _ in range(n):
        noise = rng.normal(size=(h, w)).astype(np.float32)
        out.append(cv2.GaussianBlur(noise, (0, 0), 1.2))
    return out


def test_a_band_over_every_plane_is_the_full_sweep():
    """The fine level's per-pixel remaps and winner agree with the warps and _winner."""
    w, h = 48, 36
    K, poses = ring_cameras(12, (w, h))
    inv_depths = np.linspace(1 / 2.5, 1 / 6.0, 9)
    rng = np.random.default_rng(5)
    ref, *imgs = _textured_sources(rng, 3, (w, h))
    sources = [
        (img, plane_homographies(K, poses[0], K, poses[j], 1.0 / inv_depths))
        for img, j in zip(imgs, (1, 11), strict=True)
    ]
    groups = [[0], [1]]
    volume, best, scale = sweep_volume(ref, sources, groups, 5)
    inv_full, conf_full = _winner(volume, inv_depths, best=best, scale=scale)
    _, c2 = peak_values(volume, best, scale)
    # centre 4 +- 4: every plane, for every pixel
    centre = np.full((h, w), 4, np.int32)
    inv_band, conf_band = band_winner(ref, sources, groups, 5, inv_depths, centre, c2, 4)
    both = np.isfinite(inv_full) & np.isfinite(inv_band)
    assert both.mean() > 0.5
    assert (np.isfinite(inv_full) == np.isfinite(inv_band)).mean() > 0.99
    step = abs(inv_depths[1] - inv_depths[0])
    diff = np.abs(inv_full - inv_band)[both]
    assert np.mean(diff < 0.01 * step) > 0.99
    assert np.mean(np.abs(conf_full - conf_band) < 0.01) > 0.99


def test_coarse_level_sizes():
    assert coarse_size((96, 72)) == (48, 36)
    assert coarse_size((30, 20)) is None  # under 16 pixels a side: single level
    assert [coarse_window(n) for n in (3, 5, 7, 9)] == [3, 3, 5, 5]


def test_coarse_to_fine_agrees_with_the_single_level(small):
    scene = load_scene(str(small))
    i = 5
    fine = _run_view(scene, PlaneSweepModel(num_planes=48), i)
    single = _run_view(scene, PlaneSweepModel(num_planes=48, coarse_to_fine=False), i)
    gt = np.load(small / "depth_gt" / f"{i:04d}.npy")
    both = np.isfinite(gt) & np.isfinite(fine.depth_model) & np.isfinite(single.depth_model)
    both &= (fine.confidence_raw > 0.2) & (single.confidence_raw > 0.2)
    assert both.sum() > 0.2 * np.isfinite(gt).sum()
    rel = np.abs(fine.depth_model - single.depth_model)[both] / gt[both]
    assert np.median(rel) < 0.01


def test_plan_attrs_and_options(small):
    scene = load_scene(str(small))
    model = PlaneSweepModel(num_planes=32, neighbours=3)
    batches = model.plan(scene)
    assert len(batches) == N_VIEWS
    for i, b in enumerate(batches):
        assert b.write == [i] and b.run[0] == i and len(b.run) == 4 and i not in b.run[1:]
    # ring neighbours: the two sides come first
    assert set(batches[0].run[1:3]) == {1, N_VIEWS - 1}
    attrs = model.attrs()
    assert attrs["model"] == "planesweep" and attrs["weights"] is None
    assert set(attrs["runtime"]) == {"numpy", "opencv"}
    assert attrs["options"]["num_planes"] == 32 and attrs["options"]["neighbours"] == 3
    assert set(attrs["options"]) >= {
        "resolution",
        "window",
        "depth_range",
        "top_k",
        "smooth",
        "smooth_range",
        "coarse_to_fine",
        "band",
        "levels",
    }
    assert attrs["options"]["coarse_to_fine"] is True and attrs["options"]["band"] == 1
    assert "3 planes around the coarse winner" in attrs["options"]["levels"]
    single = PlaneSweepModel(coarse_to_fine=False).options()
    assert single["levels"].startswith("single")
    assert (model.name, model.kind, model.depth_kind) == ("planesweep", "multiview", "scene")
    assert model.has_confidence and model.allows_nan


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_planes": 2}, "--num-planes: need at least 3 planes, got 2"),
        ({"neighbours": 0}, "--neighbours: need at least 1 neighbour view, got 0"),
        ({"window": 4}, "--window: the NCC window must be an odd number >= 3, got 4"),
        ({"resolution": 8}, "--resolution: the largest side must be at least 16 pixels, got 8"),
        ({"band": 0}, "band: expected at least 1 plane on either side, got 0"),
        ({"depth_range": (5.0, 2.0)}, r"--depth-range: expected 0 < near < far, got \(5.0, 2.0\)"),
    ],
)
def test_bad_options(kwargs, message):
    with pytest.raises(InputError, match=f"^{message}$"):
        PlaneSweepModel(**kwargs)


def _slanted_plane(h=40, w=50):
    """Inverse depth of a slanted plane (linear in the pixel), confidence rising to 0.9."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    inv = (0.5 + 0.001 * xx + 0.0005 * yy).astype(np.float32)  # 1.1 % over 5 x 5
    conf = (0.6 + 0.3 * xx / (w - 1)).astype(np.float32)
    return inv, conf


def _holed(inv, conf, region):
    inv, conf = inv.copy(), conf.copy()
    inv[region], conf[region] = np.nan, 0.0
    return inv, conf


FILL = {"radius": 2, "max_area": 16, "tolerance": 0.02}


def test_fill_holes_fills_a_small_hole_on_one_surface_below_its_support():
    truth, conf0 = _slanted_plane()
    region = (slice(20, 23), slice(30, 33))  # 9 pixels
    inv, conf = _holed(truth, conf0, region)
    out, c, filled = fill_holes(inv, conf, **FILL)
    assert filled.sum() == 9 and filled[region].all()
    # a weighted mean of a linear field within 2 pixels: within 0.5 % of the plane
    np.testing.assert_allclose(out[region], truth[region], rtol=5e-3)
    # the rest untouched
    np.testing.assert_array_equal(out[~filled], inv[~filled])
    np.testing.assert_array_equal(c[~filled], conf[~filled])
    # no higher than the least confident support pixel (columns 28..34), at most half the largest
    assert (c[region] <= conf0[18:25, 28:35].min()).all()
    assert (c[region] <= 0.5 * conf.max()).all() and (c[region] > 0).all()
    # normalised per view, a fill is never confident (C > 0.5)
    assert (normalize_confidence(c)[filled] <= 0.5).all()


def test_fill_holes_leaves_edges_large_holes_and_the_border_alone():
    truth, conf0 = _slanted_plane()
    # a depth edge through the hole: two surfaces 20 % apart
    step = truth.copy()
    step[:, 31:] *= 1.2
    inv, conf = _holed(step, conf0, (slice(20, 23), slice(30, 33)))
    assert not fill_holes(inv, conf, **FILL)[2].any()
    # 25 pixels > max_area
    inv, conf = _holed(truth, conf0, (slice(20, 25), slice(30, 35)))
    assert not fill_holes(inv, conf, **FILL)[2].any()
    assert fill_holes(inv, conf, **{**FILL, "max_area": 25})[2].sum() == 25 - 1  # centre: 3 px off
    # touching the border: nothing beyond it says what is there
    inv, conf = _holed(truth, conf0, (slice(0, 2), slice(30, 33)))
    assert not fill_holes(inv, conf, **FILL)[2].any()
    # no support of positive confidence
    inv, conf = _holed(truth, np.zeros_like(conf0), (slice(20, 23), slice(30, 33)))
    assert not fill_holes(inv, conf, **FILL)[2].any()


def test_fill_holes_option_only_adds_low_confidence_depth(small):
    scene = load_scene(str(small))
    assert PlaneSweepModel().fill_holes is False  # off by default: see the README's figures
    on = PlaneSweepModel(num_planes=48, fill_holes=True)
    assert on.options()["fill_holes"] is True and "NaN holes" in on.options()["hole_filling"]
    assert PlaneSweepModel().options()["hole_filling"] == "none"
    before = _run_view(scene, PlaneSweepModel(num_planes=48), 1)
    after = _run_view(scene, on, 1)
    was = np.isfinite(before.depth_model)
    assert (np.isfinite(after.depth_model) >= was).all()
    np.testing.assert_array_equal(after.depth_model[was], before.depth_model[was])
    np.testing.assert_array_equal(after.confidence_raw[was], before.confidence_raw[was])
    added = np.isfinite(after.depth_model) & ~was
    assert added.any()
    C = normalize_confidence(after.confidence_raw)
    assert (C[added] <= 0.5).all()


def _run_view(scene, model, i):
    batch = model.plan(scene)[i]
    images = {j: load_image(scene.views[j]) for j in batch.run}
    return model.run(scene, batch, images).predictions[i]


def test_depth_and_confidence_on_a_small_scene(small):
    scene = load_scene(str(small))
    model = PlaneSweepModel(num_planes=48)
    errors, confs, coverage, angles = [], [], [], []
    for i in (0, 5, 10):
        pred = _run_view(scene, model, i)
        gt = np.load(small / "depth_gt" / f"{i:04d}.npy")
        gt_n = np.load(small / "normal_gt" / f"{i:04d}.npy")
        assert pred.depth_model.shape == gt.shape and pred.depth_model.dtype == np.float32
        assert pred.confidence_raw.shape == gt.shape
        assert (pred.confidence_raw >= 0).all() and (pred.confidence_raw <= 1).all()
        fg = np.isfinite(gt)
        C = normalize_confidence(pred.confidence_raw, fg)
        ok = fg & np.isfinite(pred.depth_model)
        confident = ok & (C > 0.5)
        coverage.append(confident.sum() / fg.sum())
        errors.append((np.abs(pred.depth_model - gt) / gt)[ok])
        confs.append(C[ok])
        ang = normal_angular_error(normals_from_depth(pred.depth_model, scene.views[i].K), gt_n)
        angles.append(ang[confident & np.isfinite(ang)])
        # the sky has no texture: nothing there is confident
        assert (C[~fg] == 0).all()
        m = depth_metrics(pred.depth_model, gt, confident)
        assert m["abs_rel"] < 0.05
    err, conf = np.concatenate(errors), np.concatenate(confs)
    assert np.mean(coverage) > 0.3
    assert err[conf > 0.5].mean() < 0.035
    assert np.median(np.concatenate(angles)) < 30.0
    fractions, curve, oracle = sparsification(err, conf)
    ours = np.trapezoid(curve - oracle, fractions)
    assert ours < 0.5 * random_ause(err)


def test_reduced_resolution_returns_maps_at_the_view_size(small):
    scene = load_scene(str(small))
    pred = _run_view(
        scene, PlaneSweepModel(num_planes=24, neighbours=2, resolution=48, window=5, smooth=2), 3
    )
    assert pred.depth_model.shape == (SIZE[1], SIZE[0])
    gt = np.load(small / "depth_gt" / "0003.npy")
    ok = np.isfinite(gt) & np.isfinite(pred.depth_model)
    assert ok.mean() > 0.5
    assert np.median(np.abs(pred.depth_model[ok] - gt[ok]) / gt[ok]) < 0.1


def test_fixed_depth_range_limits_the_depths(small):
    scene = load_scene(str(small))
    pred = _run_view(
        scene, PlaneSweepModel(num_planes=16, neighbours=2, depth_range=(3.0, 4.0), smooth=0), 0
    )
    d = pred.depth_model[np.isfinite(pred.depth_model)]
    assert len(d) > 0 and d.min() >= 3.0 - 1e-4 and d.max() <= 4.0 + 1e-4


def test_image_size_mismatch_is_an_input_error(small):
    scene = load_scene(str(small))
    model = PlaneSweepModel(num_planes=8, neighbours=1)
    batch = model.plan(scene)[0]
    images = {j: load_image(scene.views[j]) for j in batch.run}
    j = batch.run[1]
    images[j] = type(images[j])(rgb=images[j].rgb[:-1])
    with pytest.raises(
        InputError, match=rf"^{scene.views[j].name}: image is 96x71 but the camera says 96x72$"
    ):
        model.run(scene, batch, images)


def test_bake_and_evaluate(small, tmp_path):
    from priorbake.bake.pipeline import bake
    from priorbake.evaluate.evaluation import evaluate_cache

    scene = load_scene(str(small))
    summary = bake(scene, PlaneSweepModel(), tmp_path / "demo.zarr")
    assert summary.written == N_VIEWS and not summary.failed
    report = evaluate_cache(tmp_path / "demo.zarr", ["planesweep"])
    s = report.summary["planesweep"]
    assert s["alignment"] == "prior (native)"
    assert s["confident_fraction"] > 0.3
    assert s["abs_rel_confident"] < 0.035
    assert s["normal_median_confident"] < 30.0
    assert s["ause_ratio"] < 0.5
    assert s["abs_rel_above"] < s["abs_rel_below"]
    assert math.isfinite(s["rmse"]) and 0 < s["delta_1_25"] <= 1


def test_stereo_neighbours_drop_views_too_far_apart():
    from priorbake.geometry.cameras import look_at
    from priorbake.models.planesweep.model import stereo_neighbours

    def ring(degrees):
        return np.stack(
            [
                look_at((4 * math.cos(math.radians(a)), 4 * math.sin(math.radians(a)), 1.0))
                for a in degrees
            ]
        )

    # a dense ring (15 degrees apart) keeps every neighbour asked for
    dense = stereo_neighbours(ring(range(0, 360, 15)), 4)
    assert all(len(n) == 4 for n in dense) and set(dense[0]) == {1, 23, 2, 22}
    # sparse views: the 2 nearest always, then only within 2.05 x the nearest's angle
    sparse = stereo_neighbours(ring([0, 10, 40, 45, 50, 100]), 4)
    assert sparse[0] == [1, 2]
    # views within 10 degrees are always kept (forward-facing captures)
    close = stereo_neighbours(ring([0, 1, 2, 3, 4, 5]), 4)
    assert len(close[0]) == 4
