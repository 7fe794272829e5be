"""priorbake.train (numpy): weights, depth alignment, normals, L_geo, trainer cameras."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import priorbake.train as tr
from priorbake.errors import InputError, ShapeError
from priorbake.geometry.cameras import pixel_rays

K = np.array([[50.0, 0.0, 16.0], [0.0, 55.0, 12.0], [0.0, 0.0, 1.0]])
H, W = 24, 32


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _maps(rng, views=2):
    """Random but plausible maps for `views` views of H x W."""
    n_gs = _unit(rng.normal(size=(views, H, W, 3)))
    n_d = _unit(n_gs + 0.1 * rng.normal(size=n_gs.shape))
    d_gs = rng.uniform(1.0, 3.0, size=(views, H, W))
    return n_gs, n_d, d_gs


def test_import_needs_no_torch():
    code = "import sys, priorbake.train; assert 'torch' not in sys.modules, 'torch imported'"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_normals_from_depth_tilted_plane():
    normal = _unit(np.array([-0.2, 0.5, -1.0]))
    depth = -2.0 / (pixel_rays(K, (W, H)) @ normal)
    n = tr.normals_from_depth(depth, K)
    assert n.shape == (H, W, 3) and n.dtype == np.float32
    np.testing.assert_allclose(n[1:-1, 1:-1], np.broadcast_to(normal, (H - 2, W - 2, 3)), atol=1e-7)
    # float32 depth rounds the plane itself (relative 6e-8), which the differences amplify.
    n32 = tr.normals_from_depth(depth.astype(np.float32), K)
    np.testing.assert_allclose(n32[1:-1, 1:-1], n[1:-1, 1:-1], atol=1e-5)
    assert np.isnan(n[0]).all() and np.isnan(n[:, -1]).all()


def test_confidence_weight_is_c_to_the_schedule():
    conf = np.array([[0.0, 0.25, 0.5], [0.9, 1.0, np.nan]], dtype=np.float32)
    c = conf.astype(np.float64)
    np.testing.assert_array_equal(tr.confidence_weight(conf, 2999), np.zeros((2, 3)))
    np.testing.assert_array_equal(tr.confidence_weight(conf, 3000), [[1, 1, 1], [1, 1, 0]])
    for k, f in [(4500, 0.5), (6000, 1.0), (9000, 2.0), (12345, (12345 - 3000) / 3000)]:
        out = tr.confidence_weight(conf, k)
        assert out.dtype == np.float32
        np.testing.assert_allclose(out[np.isfinite(c)], c[np.isfinite(c)] ** f, rtol=1e-6)
        assert out[1, 2] == 0.0
    custom = tr.confidence_weight(c, 1500, start=1000, period=250)
    assert custom.dtype == np.float64
    np.testing.assert_allclose(custom[0, 1], 0.25**2.0)
    np.testing.assert_array_equal(tr.confidence_weight(conf, 6001, end=6000), np.zeros((2, 3)))
    np.testing.assert_allclose(tr.confidence_weight(conf, 6000, end=6000)[0, 2], 0.5)


def test_align_depth_recovers_affine_distortion_exactly():
    rng = np.random.default_rng(0)
    truth = rng.uniform(1.0, 4.0, size=(3, H, W))
    scales = np.array([2.5, 0.4, 1.0])
    shifts = np.array([-0.7, 1.3, 0.0])
    prior = (truth - shifts[:, None, None]) / scales[:, None, None]
    mask = rng.uniform(size=(3, H, W)) > 0.5
    aligned, scale, shift = tr.align_depth(prior, truth, mask)
    assert aligned.dtype == np.float64 and scale.shape == (3,) and shift.shape == (3,)
    np.testing.assert_allclose(scale, scales, rtol=1e-12)
    np.testing.assert_allclose(shift, shifts, atol=1e-12)
    np.testing.assert_allclose(aligned, truth, rtol=1e-12)
    one, s1, t1 = tr.align_depth(prior[0].astype(np.float32), truth[0].astype(np.float32), mask[0])
    assert one.dtype == np.float32 and float(s1) == pytest.approx(2.5, rel=1e-5)
    assert float(t1) == pytest.approx(-0.7, abs=1e-4)


def test_align_depth_masked_pixels_never_influence_the_fit():
    rng = np.random.default_rng(1)
    truth = rng.uniform(1.0, 4.0, size=(H, W))
    prior = (truth - 0.5) / 2.0
    mask = np.zeros((H, W), dtype=bool)
    mask[4:20, 3:29] = True
    results = []
    for garbage in (np.nan, np.inf, -1e30, 7.0):
        p = prior.copy()
        r = truth.copy()
        p[~mask] = garbage
        r[~mask] = rng.uniform(-1e6, 1e6, size=(~mask).sum())
        _, scale, shift = tr.align_depth(p, r, mask)
        results.append((float(scale), float(shift)))
    assert all(res == results[0] for res in results)
    assert results[0][0] == pytest.approx(2.0, rel=1e-12)
    assert results[0][1] == pytest.approx(0.5, rel=1e-12)


def test_align_depth_degenerate_view_keeps_prior():
    prior = np.full((2, 4, 4), 3.0)
    prior[1] = np.arange(16.0).reshape(4, 4)
    mask = np.ones((2, 4, 4), dtype=bool)
    mask[1] = False
    mask[1, 0, 0] = True
    aligned, scale, shift = tr.align_depth(prior, prior * 2 + 1, mask)
    np.testing.assert_array_equal(scale, [1.0, 1.0])
    np.testing.assert_array_equal(shift, [0.0, 0.0])
    np.testing.assert_array_equal(aligned, prior)


def test_loss_zero_for_perfect_prior_and_grows_with_error():
    rng = np.random.default_rng(2)
    n_gs, _, d_gs = _maps(rng)
    conf = rng.uniform(0.0, 1.0, size=d_gs.shape)
    assert tr.geometric_loss(n_gs, n_gs, d_gs, n_gs, d_gs, conf, 6000) == 0.0
    losses = []
    for eps in (0.01, 0.1, 1.0):
        loss = tr.geometric_loss(n_gs, n_gs, d_gs, n_gs, d_gs + eps, conf, 6000)
        # k = 6000: W = C ** 1, so the loss is lambda_d * eps * mean(C).
        assert loss == pytest.approx(0.1 * eps * conf.mean(), rel=1e-12)
        losses.append(loss)
    assert losses[0] < losses[1] < losses[2]


def test_loss_matches_hand_formula():
    rng = np.random.default_rng(3)
    n_gs, n_d, d_gs = _maps(rng)
    n_p = _unit(n_gs + 0.3 * rng.normal(size=n_gs.shape))
    d_p = d_gs + rng.normal(0, 0.1, size=d_gs.shape)
    conf = rng.uniform(0.0, 1.0, size=d_gs.shape)
    k = 7500
    w = conf ** ((k - 3000) / 3000)
    expected = 0.2 * np.mean(w * np.abs(n_gs - n_p).sum(-1) + w * np.abs(n_d - n_p).sum(-1))
    expected += 0.05 * np.mean(w * np.abs(d_gs - d_p))
    loss = tr.geometric_loss(
        n_gs, n_d, d_gs, n_p, d_p, conf, k, lambda_normal=0.2, lambda_depth=0.05
    )
    assert loss == pytest.approx(expected, rel=1e-12)
    mono = tr.geometric_loss(n_gs, n_d, d_gs, n_p, d_p, None, k)
    expected_mono = 0.1 * np.mean(np.abs(n_gs - n_p).sum(-1) + np.abs(n_d - n_p).sum(-1))
    expected_mono += 0.1 * np.mean(np.abs(d_gs - d_p))
    assert mono == pytest.approx(expected_mono, rel=1e-12)
    assert tr.geometric_loss(n_gs, n_d, d_gs, n_p, d_p, conf, 2999) == 0.0
    assert tr.geometric_loss(n_gs, n_d, d_gs, n_p, d_p, None, 2999) == 0.0


def test_loss_drops_invalid_and_masked_pixels():
    rng = np.random.default_rng(4)
    n_gs, n_d, d_gs = _maps(rng, views=1)
    d_p = d_gs + 0.5
    n_p = n_gs.copy()
    mask = np.ones(d_gs.shape, dtype=bool)
    mask[0, :, :5] = False
    n_p[0, 0, 10] = np.nan  # a hole in the prior
    d_p[~mask] = np.nan  # garbage under the mask
    loss = tr.geometric_loss(n_gs, n_gs, d_gs, n_p, d_p, None, 3000, mask=mask)
    assert loss == pytest.approx(0.1 * 0.5, rel=1e-12)


def test_loss_edge_weighting_follows_image_gradient():
    rng = np.random.default_rng(5)
    n_gs, _, d_gs = _maps(rng, views=1)
    image = np.zeros((1, H, W, 3))
    image[0, :, W // 2 :] = 1.0  # one vertical edge
    weight = tr.image_edge_weight(image)
    assert weight.shape == (1, H, W)
    # Border pixels and the two columns beside the edge weigh 0; flat areas weigh 1.
    np.testing.assert_array_equal(weight[0, 0], 0.0)
    np.testing.assert_array_equal(weight[0, 1:-1, W // 2 - 1 : W // 2 + 1], 0.0)
    np.testing.assert_array_equal(weight[0, 1:-1, 1 : W // 2 - 1], 1.0)
    loss = tr.geometric_loss(n_gs, n_gs, d_gs, n_gs, d_gs + 1.0, None, 3000, image=image)
    assert loss == pytest.approx(0.1 * weight.mean(), rel=1e-12)
    gradient = np.zeros((1, H, W, 3))
    gradient[0] = (np.arange(W) * 0.25)[None, :, None]  # exact steps: the span is exactly 0
    g = 1.0 - tr.image_edge_weight(gradient, power=1.0)
    np.testing.assert_allclose(g[0, 1:-1, 1:-1], 0.0, atol=1e-12)  # uniform gradient: span 0


def test_loss_shape_and_dtype_errors_name_the_argument():
    n = np.zeros((2, 4, 5, 3))
    d = np.ones((2, 4, 5))
    with pytest.raises(ShapeError) as err:
        tr.geometric_loss(n, n, d, n, d[0], None, 4000)
    assert str(err.value) == "prior_depth: expected shape (2, 4, 5), got (4, 5)"
    with pytest.raises(ShapeError) as err:
        tr.geometric_loss(n, n[..., :2], d, n, d, None, 4000)
    assert str(err.value) == "depth_normal: expected shape (2, 4, 5, 3), got (2, 4, 5, 2)"
    with pytest.raises(ShapeError) as err:
        tr.geometric_loss(n, n, d, n[:1], d, None, 4000)
    assert str(err.value) == "prior_normal: expected shape (2, 4, 5, 3), got (1, 4, 5, 3)"
    with pytest.raises(ShapeError) as err:
        tr.geometric_loss(n, n, d, n, d, d.astype(np.int64), 4000)
    assert str(err.value) == "confidence: expected a floating dtype, got int64"
    with pytest.raises(ShapeError) as err:
        tr.geometric_loss(n, n, d, n, d, None, 4000, mask=d.astype(np.float32))
    assert str(err.value) == "mask: expected dtype bool, got float32"
    with pytest.raises(ShapeError) as err:
        tr.align_depth(d, d[:, :3], d > 0)
    assert str(err.value) == "rendered: expected shape (2, 4, 5), got (2, 3, 5)"
    with pytest.raises(ShapeError) as err:
        tr.confidence_weight(np.ones(5), 4000)
    assert str(err.value) == "conf: expected shape (..., H, W), got (5,)"


def test_fov_helpers_invert_each_other():
    assert tr.focal2fov(500.0, 1000.0) == pytest.approx(math.pi / 2)
    assert tr.fov2focal(math.pi / 2, 1000.0) == pytest.approx(500.0)
    assert tr.fov2focal(tr.focal2fov(1234.5, 1600), 1600) == pytest.approx(1234.5, rel=1e-12)


@pytest.mark.parametrize(
    ("size", "r", "expected"),
    [
        ((1001, 750), 1, (1001, 750)),
        ((1001, 750), 2, (500, 375)),  # Python rounds 500.5 to even, as 3DGS does
        ((1600, 1200), 4, (400, 300)),
        ((1000, 750), 8, (125, 94)),
        ((3200, 2400), -1, (1600, 1200)),
        ((1600, 1200), -1, (1600, 1200)),
        ((1000, 750), 800, (800, 600)),
    ],
)
def test_training_size_follows_3dgs_resolution_option(size, r, expected):
    assert tr.training_size(size, r) == expected


def test_training_size_refuses_bad_option():
    with pytest.raises(InputError, match="resolution_scale"):
        tr.training_size((100, 100), 0)


def test_pgsr_camera_conventions():
    c, s = math.cos(0.3), math.sin(0.3)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.5, -1.0, 4.0])
    K_img = np.array([[1000.0, 0, 800.0], [0, 900.0, 600.0], [0, 0, 1]])
    cam = tr.pgsr_camera(
        K_img, np.concatenate([R, t[:, None]], 1), (1600, 1200), 2, name="a/b/0007.png"
    )
    np.testing.assert_array_equal(cam["R"], R.T)
    np.testing.assert_array_equal(cam["T"], t)
    assert cam["FoVx"] == pytest.approx(2 * math.atan(1600 / 2000))
    assert cam["FoVy"] == pytest.approx(2 * math.atan(1200 / 1800))
    assert (cam["width"], cam["height"]) == (800, 600)
    assert cam["image_name"] == "0007"
    np.testing.assert_allclose(cam["K"], [[500.0, 0, 400.0], [0, 450.0, 300.0], [0, 0, 1]])
    # The FoV does not change with -r: the focal at the training width gives it back.
    assert tr.focal2fov(cam["K"][0, 0], cam["width"]) == pytest.approx(cam["FoVx"])
    with pytest.raises(ShapeError, match=r"cam_from_world: expected shape \(3, 4\), got \(4, 4\)"):
        tr.pgsr_camera(K_img, np.eye(4), (1600, 1200))


def test_pgsr_cameras_from_a_real_cache(tmp_path):
    import cv2

    from priorbake import open_cache
    from priorbake.cache.writer import CacheWriter
    from priorbake.scene.types import Scene, View

    views = []
    for i, (w, h) in enumerate([(64, 48), (3200, 2400)]):
        path = tmp_path / "images" / f"{i:04d}.png"
        path.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(path), np.zeros((8, 8, 3), dtype=np.uint8))
        Ki = np.array([[w * 0.9, 0, w / 2], [0, w * 0.9, h / 2], [0, 0, 1.0]])
        pose = np.concatenate([np.eye(3), np.array([[i], [0.0], [2.0]])], axis=1)
        views.append(View(name=path.name, image_path=path, size=(w, h), K=Ki, cam_from_world=pose))
    scene = Scene(
        id="test/cams", layout="colmap", root=tmp_path, image_dir=tmp_path / "images", views=views
    )
    with CacheWriter(tmp_path / "cams.zarr", scene):
        pass
    cams = tr.pgsr_cameras(open_cache(tmp_path / "cams.zarr"), resolution_scale=-1)
    assert [c["image_name"] for c in cams] == ["0000", "0001"]
    assert [(c["width"], c["height"]) for c in cams] == [(64, 48), (1600, 1200)]
    np.testing.assert_array_equal(cams[1]["T"], [1.0, 0.0, 2.0])
    assert cams[1]["FoVx"] == pytest.approx(2 * math.atan(1 / 1.8))
    np.testing.assert_allclose(cams[1]["K"][0], [1440.0, 0, 800.0])


def test_pgsr_cameras_of_a_bake_at_scale_are_at_the_image_size(tmp_path):
    """3DGS's -r divides the image size: a cache baked at --scale 0.5 must give the same
    records as one baked at full size (it gave half the width at -r 1)."""
    from click.testing import CliRunner

    from priorbake import open_cache
    from priorbake.cli import main
    from tests.support.onnx_builders import da2_model
    from tests.support.scenes import write_colmap_scene

    write_colmap_scene(tmp_path / "data" / "dtu" / "scan1", n_views=3, size=(64, 48))
    da2_model(tmp_path / "da2.onnx", scale=2.0, offset=0.3)
    records = {}
    for scale in ("1", "0.5"):
        result = CliRunner().invoke(
            main,
            [
                "run",
                "--model",
                "depth-anything-v2",
                "--scene",
                "dtu/scan1",
                "--data-root",
                str(tmp_path / "data"),
                "--weights",
                str(tmp_path / "da2.onnx"),
                "--cache-dir",
                str(tmp_path / f"cache{scale}"),
                "--scale",
                scale,
            ],
        )
        assert result.exit_code == 0, result.output
        cache = open_cache(tmp_path / f"cache{scale}" / "dtu" / "scan1.zarr")
        records[scale] = {r: tr.pgsr_cameras(cache, resolution_scale=r) for r in (1, 2)}
    assert open_cache(tmp_path / "cache0.5" / "dtu" / "scan1.zarr").sizes.tolist()[0] == [32, 24]
    for r in (1, 2):
        for full, half in zip(records["1"][r], records["0.5"][r], strict=True):
            assert (
                (half["width"], half["height"])
                == (full["width"], full["height"])
                == (64 // r, 48 // r)
            )
            assert half["FoVx"] == pytest.approx(full["FoVx"], rel=1e-9)
            np.testing.assert_allclose(half["K"], full["K"], rtol=1e-9)
