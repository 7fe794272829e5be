"""Analytic checks of priorbake.geometry."""

from __future__ import annotations

import numpy as np
import pytest

from priorbake.errors import InputError, ShapeError
from priorbake.geometry.cameras import (
    backproject,
    camera_centers,
    pixel_offset,
    pixel_rays,
    project,
)
from priorbake.geometry.confidence import normalize_confidence
from priorbake.geometry.fitting import fit_scale_shift, robust_fit_scale_shift, umeyama_sim3
from priorbake.geometry.normals import normals_from_depth, orient_normals
from priorbake.geometry.resample import (
    resize_depth_edge_aware,
    resize_map,
    resize_normals,
    sample_bilinear,
    scale_intrinsics,
)

K = np.array([[80.0, 0.0, 31.0], [0.0, 90.0, 23.5], [0.0, 0.0, 1.0]])
SIZE = (64, 48)  # (w, h)


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    C = 1 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def _plane_depth(normal, offset, K=K, size=SIZE):
    """z-depth of the plane n . X = offset seen through K."""
    rays = pixel_rays(K, size)
    return offset / (rays @ normal)


def test_pixel_rays_hit_pixel_centres():
    rays = pixel_rays(K, SIZE)
    assert rays.shape == (48, 64, 3) and rays.dtype == np.float64
    np.testing.assert_allclose(rays[..., 2], 1.0)
    # Pixel (col 0, row 0) has its centre at (0.5, 0.5).
    np.testing.assert_allclose(rays[0, 0], [(0.5 - 31.0) / 80.0, (0.5 - 23.5) / 90.0, 1.0])
    np.testing.assert_allclose(rays[47, 63], [(63.5 - 31.0) / 80.0, (47.5 - 23.5) / 90.0, 1.0])


def test_backproject_project_round_trip():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 5.0, size=(48, 64)).astype(np.float32)
    R = _rotation([0.2, 1.0, -0.3], 0.4)
    t = np.array([0.3, -0.1, 2.0])
    cam_from_world = np.concatenate([R, t[:, None]], axis=1)
    points_cam = backproject(depth, K).reshape(-1, 3)
    points_world = (points_cam - t) @ R  # R^T (X - t)
    xy, z = project(points_world, K, cam_from_world)
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    np.testing.assert_allclose(xy, np.stack([u.ravel(), v.ravel()], axis=1), atol=1e-9)
    np.testing.assert_allclose(z, depth.ravel().astype(np.float64), rtol=1e-12)


def test_project_behind_camera_is_nan():
    xy, z = project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 2.0]]), K, np.eye(3, 4))
    assert np.isnan(xy[0]).all() and z[0] == -1.0
    np.testing.assert_allclose(xy[1], [31.0, 23.5])


def test_normals_from_depth_tilted_plane_is_exact():
    normal = np.array([0.3, -0.4, -1.0])
    normal /= np.linalg.norm(normal)  # faces the camera: n . (0, 0, 1) < 0
    depth = _plane_depth(normal, -3.0)
    assert (depth > 0).all()
    n = normals_from_depth(depth, K)
    assert n.shape == (48, 64, 3) and n.dtype == np.float32
    np.testing.assert_allclose(n[1:-1, 1:-1], np.broadcast_to(normal, (46, 62, 3)), atol=1e-6)
    assert np.isnan(n[0]).all() and np.isnan(n[-1]).all()
    assert np.isnan(n[:, 0]).all() and np.isnan(n[:, -1]).all()


def test_normals_from_depth_faces_camera_and_nan_neighbours():
    depth = np.full((10, 12), 2.0, dtype=np.float32)
    depth[5, 6] = np.nan
    n = normals_from_depth(depth, K)
    np.testing.assert_allclose(n[2, 2], [0, 0, -1], atol=1e-7)
    # The NaN pixel and its four neighbours are NaN, the diagonal ones are not.
    for i, j in [(5, 6), (4, 6), (6, 6), (5, 5), (5, 7)]:
        assert np.isnan(n[i, j]).all(), (i, j)
    assert np.isfinite(n[4, 5]).all()
    rays = pixel_rays(K, (12, 10))
    facing = np.einsum("hwc,hwc->hw", n, rays)
    assert (facing[np.isfinite(facing)] < 0).all()


def test_orient_normals_flips_away_facing():
    normal = np.zeros((4, 5, 3), dtype=np.float32)
    normal[..., 2] = 1.0  # points away from the camera everywhere
    normal[0, 0] = [0, 0, -1]
    normal[1, 1] = np.nan
    out = orient_normals(normal, K)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out[2, 2], [0, 0, -1])
    np.testing.assert_array_equal(out[0, 0], [0, 0, -1])
    assert np.isnan(out[1, 1]).all()


def test_resize_map_linear_does_not_bleed_nan():
    x = np.full((8, 8), 3.0, dtype=np.float32)
    x[:, :4] = np.nan
    out = resize_map(x, (16, 16), "linear")
    assert out.shape == (16, 16) and out.dtype == np.float32
    finite = np.isfinite(out)
    np.testing.assert_array_equal(out[finite], 3.0)  # no NaN-polluted or zero-pulled values
    assert finite[:, 9:].all() and not finite[:, :7].any()


def test_resize_map_linear_weights_only_valid_pixels():
    x = np.array([[1.0, 2.0], [np.nan, 4.0]])
    out = resize_map(x, (1, 1), "area")
    np.testing.assert_allclose(out, [[(1 + 2 + 4) / 3]])
    assert out.dtype == np.float64


def test_resize_map_nearest_and_channels():
    x = np.arange(16, dtype=np.int32).reshape(4, 4)
    np.testing.assert_array_equal(resize_map(x, (2, 2), "nearest"), [[5, 7], [13, 15]])
    np.testing.assert_array_equal(resize_map(x, (8, 8), "nearest")[::2, ::2], x)
    rgb = np.ones((6, 6, 1), dtype=np.float16)
    out = resize_map(rgb, (3, 3), "cubic")
    assert out.shape == (3, 3, 1) and out.dtype == np.float32
    with pytest.raises(InputError, match="interpolation"):
        resize_map(rgb, (3, 3), "lanczos")


def test_resize_depth_edge_aware_keeps_edges_sharp():
    depth = np.ones((20, 20), dtype=np.float32)
    depth[:, 10:] = 5.0
    depth[0, 0] = np.nan
    up = resize_depth_edge_aware(depth, (37, 41))
    assert up.shape == (41, 37) and up.dtype == np.float32
    finite = up[np.isfinite(up)]
    assert set(np.unique(finite)) == {1.0, 5.0}  # never a blend of the two sides
    down = resize_depth_edge_aware(depth, (7, 5))
    assert set(np.unique(down[np.isfinite(down)])) <= {1.0, 5.0}
    # Smooth areas are interpolated: a ramp stays a ramp.
    ramp = np.tile(np.linspace(2.0, 2.1, 16, dtype=np.float32), (16, 1))
    ramp_up = resize_depth_edge_aware(ramp, (32, 32))
    assert len(np.unique(ramp_up)) > 16


def test_resize_normals_renormalises():
    n = np.zeros((4, 4, 3), dtype=np.float32)
    n[:, :2] = [0, 0, -1]
    n[:, 2:] = [0, -1, 0]
    out = resize_normals(n, (8, 8))
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(out[0, 0], [0, 0, -1], atol=1e-6)


def test_scale_intrinsics_maps_pixel_centres():
    K2 = scale_intrinsics(K, (64, 48), (32, 24))
    np.testing.assert_allclose(K2, [[40.0, 0, 15.5], [0, 45.0, 11.75], [0, 0, 1]])
    # New pixel (0, 0) covers old pixels [0, 2) x [0, 2): its centre (0.5, 0.5) is the old point (1, 1).
    old_ray = np.linalg.inv(K) @ [1.0, 1.0, 1.0]
    np.testing.assert_allclose(pixel_rays(K2, (32, 24))[0, 0], old_ray, atol=1e-12)


def test_fit_scale_shift_exact_and_weighted():
    x = np.array([0.0, 1.0, 2.0, 3.0, np.nan])
    y = 2.5 * x - 1.0
    s, t = fit_scale_shift(x, y)
    assert s == pytest.approx(2.5) and t == pytest.approx(-1.0)
    y_bad = y.copy()
    y_bad[3] = 100.0
    s, t = fit_scale_shift(x, y_bad, weights=np.array([1.0, 1.0, 1.0, 0.0, 1.0]))
    assert s == pytest.approx(2.5) and t == pytest.approx(-1.0)
    with pytest.raises(InputError, match="need at least 2 finite points, got 1"):
        fit_scale_shift(np.array([1.0, np.nan]), np.array([1.0, 2.0]))


def test_robust_fit_scale_shift_with_30_percent_outliers():
    rng = np.random.default_rng(7)
    x = rng.uniform(0.5, 4.0, size=500)
    y = 1.7 * x + 0.3 + rng.normal(0, 1e-3, size=500)
    out = rng.choice(500, size=150, replace=False)
    y[out] = rng.uniform(-20, 20, size=150)
    s, t, rmse, inliers = robust_fit_scale_shift(x, y)
    assert s == pytest.approx(1.7, abs=2e-3) and t == pytest.approx(0.3, abs=5e-3)
    assert rmse < 3e-3
    assert inliers.dtype == np.bool_ and inliers.shape == (500,)
    truth = np.ones(500, dtype=bool)
    truth[out] = False
    assert (inliers & ~truth).sum() <= 3 and (truth & ~inliers).sum() <= 5
    again = robust_fit_scale_shift(x, y)
    assert again[:3] == (s, t, rmse)  # deterministic seed
    with pytest.raises(InputError, match="need at least 2 finite points"):
        robust_fit_scale_shift(np.array([1.0]), np.array([1.0]))


def test_normalize_confidence_with_mask():
    conf = np.array([[1.0, 2.0, 3.0], [5.0, np.nan, 100.0]])
    mask = np.array([[True, True, True], [True, True, False]])
    out = normalize_confidence(conf, mask)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[0.0, 0.25, 0.5], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(normalize_confidence(np.full((2, 2), 4.0)), np.ones((2, 2)))
    with pytest.raises(ShapeError, match=r"mask: expected shape \(2, 3\), got \(3, 2\)"):
        normalize_confidence(conf, mask.T)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(11)
    src = rng.normal(size=(20, 3))
    R = _rotation([1.0, -2.0, 0.5], 2.1)
    dst = 3.2 * src @ R.T + np.array([1.0, -4.0, 0.25])
    scale, R_fit, t_fit = umeyama_sim3(src, dst)
    assert scale == pytest.approx(3.2, rel=1e-12)
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, [1.0, -4.0, 0.25], atol=1e-12)
    assert np.linalg.det(R_fit) == pytest.approx(1.0)


def test_umeyama_degenerate_inputs():
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="collinear"):
        umeyama_sim3(line, line * 2)
    with pytest.raises(InputError, match="need at least 3 corresponding points, got 2"):
        umeyama_sim3(np.eye(3)[:2], np.eye(3)[:2])
    with pytest.raises(ShapeError, match=r"dst: expected shape \(4, 3\), got \(3, 3\)"):
        umeyama_sim3(np.ones((4, 3)), np.ones((3, 3)))


def test_sample_bilinear_matches_hand_values():
    img = np.array([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]])
    xy = np.array([[0.5, 0.5], [1.0, 0.5], [1.5, 1.0], [0.1, 0.2], [3.5, 1.0], [2.0, np.nan]])
    out = sample_bilinear(img, xy)
    np.testing.assert_allclose(out[:4], [0.0, 0.5, 6.0, 0.0])
    assert np.isnan(out[4]) and np.isnan(out[5])
    nan_img = img.copy()
    nan_img[0, 0] = np.nan
    # A NaN tap with zero weight does not matter; with weight it does.
    assert sample_bilinear(nan_img, np.array([[1.5, 0.5]]))[0] == 1.0
    assert np.isnan(sample_bilinear(nan_img, np.array([[1.0, 0.5]]))[0])
    rgb = np.stack([img, 2 * img], axis=-1)
    np.testing.assert_allclose(
        sample_bilinear(rgb, xy[:3]), np.stack([out[:3], 2 * out[:3]], axis=1)
    )


def test_shape_checks_name_the_argument():
    with pytest.raises(ShapeError, match=r"K: expected shape \(3, 3\), got \(3, 4\)"):
        pixel_rays(np.eye(3, 4), (4, 4))
    with pytest.raises(ShapeError, match=r"depth: expected shape \(H, W\), got \(2, 2, 1\)"):
        backproject(np.ones((2, 2, 1)), K)
    with pytest.raises(ShapeError, match="depth: expected a floating dtype, got int64"):
        normals_from_depth(np.ones((4, 4), dtype=np.int64), K)
    # camera_centers raises ShapeError like its siblings (it raised a bare ValueError).
    with pytest.raises(
        ShapeError, match=r"cam_from_world: expected shape \(V, 3, 4\), got \(4, 4\)"
    ):
        camera_centers(np.eye(4))


def test_look_at_points_the_optical_axis_and_keeps_up_up():
    from priorbake.geometry.cameras import look_at, project

    cam = look_at((3.0, 0.0, 1.0), (0.0, 0.0, 1.0))
    R = cam[:, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[2], [-1.0, 0.0, 0.0], atol=1e-12)  # looks along -x
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    xy, z = project(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]), K, cam)
    np.testing.assert_allclose(xy[0], [50.0, 50.0], atol=1e-9)  # the target is the image centre
    assert xy[1, 1] < 50.0 and z[0] == pytest.approx(3.0)  # higher in the world is up in the image
    with pytest.raises(InputError, match="parallel to the viewing direction"):
        look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))


def test_relative_pose_maps_one_camera_frame_to_another():
    from priorbake.geometry.cameras import look_at, relative_pose

    a, b = look_at((3.0, 1.0, 2.0), (0, 0, 0)), look_at((-1.0, 4.0, 1.0), (0.2, 0, 0))
    R, t = relative_pose(a, b)
    X = np.random.default_rng(0).normal(size=(5, 3))
    in_a = X @ a[:, :3].T + a[:, 3]
    in_b = X @ b[:, :3].T + b[:, 3]
    np.testing.assert_allclose(in_a @ R.T + t, in_b, atol=1e-12)


def test_pixel_offset_moves_index_coordinates_to_pixel_centres():
    # Index (j, i) = (2, 1) is the pixel whose centre is (2.5, 1.5).
    np.testing.assert_array_equal(pixel_offset(0.5) @ [2.0, 1.0, 1.0], [2.5, 1.5, 1.0])
    np.testing.assert_array_equal(pixel_offset(-0.5) @ pixel_offset(0.5), np.eye(3))
    # K for index coordinates: the principal point moves by half a pixel, nothing else.
    np.testing.assert_array_equal(pixel_offset(-0.5) @ K, K - [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_normals_of_overflowed_depth_are_nan_without_a_warning():
    # inf on the principal ray: 0 * inf there, inf - inf in the differences
    depth = np.full((9, 11), 2.0, np.float32)
    K = np.array([[10.0, 0.0, 5.5], [0.0, 10.0, 4.5], [0.0, 0.0, 1.0]])
    depth[4, 5] = np.inf
    normal = normals_from_depth(depth, K)
    for r, c in ((4, 5), (3, 5), (5, 5), (4, 4), (4, 6)):  # the pixel and its 4 neighbours
        assert np.isnan(normal[r, c]).all()
    assert np.isfinite(normal[1, 1]).all()
    flipped = orient_normals(np.where(np.isinf(depth)[..., None], np.inf, normal), K)
    assert np.isinf(flipped[4, 5]).all()


@pytest.mark.parametrize("n_views", [2, 7, 600])
def test_brute_force_neighbours_equal_the_kd_tree(monkeypatch, n_views):
    """Small scenes skip scipy's k-d tree (its import alone takes ~0.3 s): the same
    baseline and the same neighbours, ties (duplicate cameras) broken by index."""
    from priorbake.geometry import cameras

    rng = np.random.default_rng(n_views)
    centres = rng.normal(size=(n_views, 3))
    if n_views > 2:
        centres[1] = centres[0]  # a duplicate camera
    R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(n_views)])
    cam_from_world = np.concatenate([R, -(R @ centres[..., None])], axis=2)
    brute = (cameras.neighbour_baseline(centres), cameras.view_neighbours(cam_from_world, k=4))
    monkeypatch.setattr(cameras, "_BRUTE_FORCE_VIEWS", 0)
    tree = (cameras.neighbour_baseline(centres), cameras.view_neighbours(cam_from_world, k=4))
    assert brute[0] == pytest.approx(tree[0], rel=1e-12)
    np.testing.assert_array_equal(brute[1], tree[1])
    # hand-computed: centres on a line at 0, 1, 3 -> nearest distances 1, 1, 2 -> median 1
    line = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]])
    assert cameras.neighbour_baseline(line) == 1.0


@pytest.mark.parametrize("block_rows", [1, 5, 46, 1000])
def test_normals_in_blocks_of_rows_equal_the_whole_map(monkeypatch, block_rows):
    """The float32 kernel works in blocks of rows (cache-sized scratch): a NaN on
    a block's edge row spoils its four neighbours in the blocks on both sides, and
    every block gives the plane's exact normal and the general path's numbers."""
    from priorbake.geometry import normals as normals_module

    normal = np.array([0.3, -0.4, -1.0])
    normal /= np.linalg.norm(normal)
    depth = _plane_depth(normal, -3.0).astype(np.float32)
    depth[6, 20] = np.nan  # with 5-row blocks (rows 1-5, 6-10, ...), the first row of one
    monkeypatch.setattr(normals_module, "_BLOCK_PIXELS", block_rows * (SIZE[0] - 2))
    n = normals_from_depth(depth, K)
    bad = {(6, 20), (5, 20), (7, 20), (6, 19), (6, 21)}
    for i, j in bad:
        assert np.isnan(n[i, j]).all(), (i, j)
    good = np.ones((48, 64), bool)
    good[[0, -1]] = good[:, [0, -1]] = False
    for i, j in bad:
        good[i, j] = False
    # float32 depth of the plane is off by up to half an ulp: 100 x float32's eps
    tol = 100 * np.finfo(np.float32).eps
    np.testing.assert_allclose(n[good], np.broadcast_to(normal, (good.sum(), 3)), atol=tol)
    # float64 depth takes the general path (rays times depth, then the cross product)
    general = normals_from_depth(depth.astype(np.float64), K)
    np.testing.assert_array_equal(np.isnan(n), np.isnan(general))
    np.testing.assert_allclose(n[good], general[good], atol=tol)


@pytest.mark.parametrize("block_rows", [1, 7, 1000])
def test_normals_float32_kernel_equals_the_cross_product_on_a_curved_map(monkeypatch, block_rows):
    """The float32 kernel (flat rows, neighbour sums divided out) against the
    general path's cross product in float64 on a curved surface: the same NaN
    pixels (border, NaN, inf and 0-depth pixels and the NaN's neighbours) and
    the same normals within float32's precision. A sphere's normal is known in
    closed form, so both are also checked against it."""
    from priorbake.geometry import normals as normals_module

    # z-depth of a sphere of radius 3 centred 6 in front of the camera: the near side
    centre, radius = np.array([0.1, -0.05, 6.0]), 3.0
    rays = pixel_rays(K, SIZE)
    b = rays @ centre
    a = (rays * rays).sum(-1)
    t = (b - np.sqrt(b * b - a * (centre @ centre - radius**2))) / a
    assert np.isfinite(t).all()  # the sphere fills the 64 x 48 view
    depth = t.astype(np.float32)
    depth[10, 10] = np.nan
    depth[20, 30] = np.inf
    depth[30, 40] = 0.0
    monkeypatch.setattr(normals_module, "_BLOCK_PIXELS", block_rows * SIZE[0])
    n = normals_from_depth(depth, K)
    general = normals_from_depth(depth.astype(np.float64), K)
    assert n.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(n).any(-1), np.isnan(n).all(-1))
    np.testing.assert_array_equal(np.isnan(n), np.isnan(general))
    expected_nan = np.zeros((48, 64), bool)
    expected_nan[[0, -1]] = expected_nan[:, [0, -1]] = True
    for i, j in [(10, 10), (20, 30)]:  # NaN and inf spoil the pixel and its four neighbours
        expected_nan[[i, i - 1, i + 1, i, i], [j, j, j, j - 1, j + 1]] = True
    expected_nan[30, 40] = True  # depth 0: only the pixel itself
    np.testing.assert_array_equal(np.isnan(n[..., 0]), expected_nan)
    good = ~expected_nan
    # the inputs are float32, so both paths see the same numbers; differences of
    # neighbours lose ~1e-3 of their digits on a 64 x 48 sphere
    np.testing.assert_allclose(n[good], general[good], atol=2e-5)
    X = rays * depth.astype(np.float64)[..., None]
    sphere = (X - centre) / radius
    # the 0 is a value to the differences: its four neighbours are finite and wrong
    smooth = good.copy()
    smooth[[29, 31, 30, 30], [40, 40, 39, 41]] = False
    angle = np.degrees(np.arccos(np.clip((n[smooth] * sphere[smooth]).sum(-1), -1, 1)))
    assert angle.max() < 0.2  # central differences on a sphere: a small bias


@pytest.mark.parametrize("skew", [0.0, 3.0])  # the float32 kernel, and the general path
def test_normals_in_float16_are_the_bits_of_a_cast(skew):
    """float16 out (what the cache stores) rounds in the kernel's last pass: the
    same bits as casting the float32 result, NaN where it is NaN."""
    rng = np.random.default_rng(3)
    depth = (2.0 + rng.random((48, 64))).astype(np.float32)
    depth[7, 9] = np.nan
    skewed = K.copy()
    skewed[0, 1] = skew
    half = normals_from_depth(depth, skewed, dtype=np.float16)
    full = normals_from_depth(depth, skewed)
    assert half.dtype == np.float16 and full.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(half), np.isnan(full))
    finite = ~np.isnan(full)
    np.testing.assert_array_equal(
        half[finite].view(np.uint16), full[finite].astype(np.float16).view(np.uint16)
    )
    with pytest.raises(ShapeError) as err:
        normals_from_depth(depth, K, dtype=np.float64)
    assert str(err.value) == "dtype: expected float32 or float16, got float64"


def test_normals_float32_kernel_orients_negative_depth_and_nans_a_sign_change():
    """No z-depth is negative, but a disparity fit can make one: the float32
    kernel orients such a map as the cross product does (facing the camera),
    and a pixel whose neighbours cancel (d[j-1] = -d[j+1]) is NaN in every
    channel, not half a normal."""
    normal = np.array([0.3, -0.4, -1.0])
    normal /= np.linalg.norm(normal)
    behind = -_plane_depth(normal, -3.0).astype(np.float32)  # the plane mirrored behind the camera
    n = normals_from_depth(behind, K)
    general = normals_from_depth(behind.astype(np.float64), K)
    tol = 100 * np.finfo(np.float32).eps
    np.testing.assert_allclose(n[1:-1, 1:-1], general[1:-1, 1:-1], atol=tol)
    points = pixel_rays(K, SIZE) * behind[..., None]
    assert ((n[1:-1, 1:-1] * points[1:-1, 1:-1]).sum(-1) < 0).all()
    # at every pixel (7 x 12 = 84 interior values: vectorised steps and their
    # scalar tails both see one)
    for i in range(1, 8):
        for j in range(1, 11):
            depth = np.full((9, 12), 2.0, dtype=np.float32)
            depth[i, j - 1], depth[i, j + 1] = 1.5, -1.5
            n = normals_from_depth(depth, K)
            assert np.isnan(n[i, j]).all(), (i, j, n[i, j])
            assert np.isfinite(n[i + 1 if i < 7 else i - 1, j]).all()


def test_robust_fit_with_thousands_of_points_scores_a_subset_and_keeps_the_line():
    """A COLMAP view sees thousands of points: candidates are scored on 1,000 of them
    (geometry.fitting._SCORE_POINTS), the line is refit on the inliers of all. With
    45 % gross outliers the generating line comes back, and the outliers are out."""
    from priorbake.geometry import fitting

    rng = np.random.default_rng(7)
    n = 6000
    assert n > fitting._SCORE_POINTS
    x = rng.uniform(0.2, 1.0, n)
    y = 0.7 * x + 0.1 + rng.normal(0.0, 0.002, n)
    bad = np.zeros(n, bool)
    bad[: int(0.45 * n)] = True
    y[bad] += rng.choice([-1.0, 1.0], bad.sum()) * rng.uniform(0.05, 0.5, bad.sum())
    scale, shift, rmse, inliers = robust_fit_scale_shift(x, y)
    assert scale == pytest.approx(0.7, abs=2e-3) and shift == pytest.approx(0.1, abs=2e-3)
    assert rmse == pytest.approx(0.002, rel=0.2)
    assert not (inliers & bad).any() and inliers[~bad].mean() > 0.98
    # the scale-only fit (a pass's scale) scores the same way
    from priorbake.geometry.fitting import robust_fit_scale

    y0 = 0.7 * x + rng.normal(0.0, 0.002, n)
    y0[bad] += rng.choice([-1.0, 1.0], bad.sum()) * rng.uniform(0.05, 0.5, bad.sum())
    scale, rmse, inliers = robust_fit_scale(x, y0)
    assert scale == pytest.approx(0.7, abs=2e-3) and rmse == pytest.approx(0.002, rel=0.2)
    assert not (inliers & bad).any() and inliers[~bad].mean() > 0.98


def test_an_opencv_result_that_is_not_in_dst_is_copied_there():
    """OpenCV reallocates a ``dst=`` it cannot use instead of failing; the
    normals kernel then copies the result where it belongs (normals._into)."""
    from priorbake.geometry.normals import _into

    dst = np.zeros((2, 6), np.float32)
    _into(np.arange(12, dtype=np.float32), dst)  # a new array, flat
    np.testing.assert_array_equal(dst, np.arange(12, dtype=np.float32).reshape(2, 6))
    view = dst[:, :3]
    _into(view, view)  # already there: left as it is
    np.testing.assert_array_equal(dst, np.arange(12, dtype=np.float32).reshape(2, 6))


@pytest.mark.parametrize("weighted", [False, True])
def test_least_median_ranks_only_rows_that_can_win_and_picks_the_same_candidate(weighted):
    """After its first block, ``fitting._least_median`` takes the median only of
    rows with half their points (half the weight) below the best so far. The
    candidate is the first with the least median of all the rows, as a brute
    force ranking finds it, wherever it lies, ties included."""
    from priorbake.geometry import fitting

    rng = np.random.default_rng(11)
    for trial in range(200):
        n, p = int(rng.integers(1, 300)), int(rng.integers(1, 40))
        r = np.abs(rng.normal(size=(n, p))) * rng.uniform(0.5, 2.0, (n, 1))
        r = np.round(r, int(rng.integers(0, 3)))  # ties between rows and within a row
        w = rng.uniform(0.0, 1.0, p) ** 2 + 1e-3 if weighted else None
        full = fitting._weighted_median(r, w)
        assert fitting._least_median(lambda b, r=r: r[b], n, w) == int(np.argmin(full)), trial
    # the best candidate last, behind blocks of rows that cannot beat the first,
    # its median (1.3425) just below the first's (1.35)
    r = np.tile(np.linspace(1.0, 2.0, 9), (fitting._BLOCK * 3, 1))
    r[0] *= 0.9
    r[-1] *= 0.895
    assert fitting._least_median(lambda b: r[b], len(r), None) == len(r) - 1
    # a NaN median ranks last, as if the row were not there
    r[[0, -1]] = np.nan
    assert fitting._least_median(lambda b: r[b], len(r), None) == 1
    assert fitting._least_median(lambda b: r[b][:0], 0, None) is None
