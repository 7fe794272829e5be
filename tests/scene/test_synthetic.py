"""The synthetic demo scene: it loads, it is deterministic, its ground truth is self-consistent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from priorbake.geometry.cameras import backproject, pixel_rays, project
from priorbake.geometry.normals import normals_from_depth
from priorbake.geometry.resample import sample_bilinear
from priorbake.scene import load_scene
from priorbake.scene.synthetic import (
    DEMO_WORLD,
    cast_rays,
    generate_scene,
    render_view,
    ring_cameras,
)

SIZE = (96, 72)
N_VIEWS = 8


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "demo"
    generate_scene(root, n_views=N_VIEWS, size=SIZE, seed=0, points_per_view=60)
    return root


def _gt(root, stem):
    return np.load(root / "depth_gt" / f"{stem}.npy"), np.load(root / "normal_gt" / f"{stem}.npy")


def test_layout_and_metadata(demo):
    names = [f"{i:04d}" for i in range(N_VIEWS)]
    assert sorted(p.stem for p in (demo / "images").glob("*.png")) == names
    assert sorted(p.stem for p in (demo / "depth_gt").glob("*.npy")) == names
    assert sorted(p.stem for p in (demo / "normal_gt").glob("*.npy")) == names
    assert sorted(p.stem for p in (demo / "mask").glob("*.png")) == names
    assert {p.name for p in (demo / "sparse" / "0").iterdir()} >= {
        "cameras.bin",
        "images.bin",
        "points3D.bin",
    }
    meta = json.loads((demo / "synthetic.json").read_text())
    assert meta["n_views"] == N_VIEWS and meta["size"] == list(SIZE) and meta["seed"] == 0
    depth, normal = _gt(demo, "0000")
    assert depth.dtype == np.float32 and depth.shape == (SIZE[1], SIZE[0])
    assert normal.dtype == np.float32 and normal.shape == (SIZE[1], SIZE[0], 3)
    # sky at the top of the picture, surfaces below
    assert np.isnan(depth[0]).all() and np.isfinite(depth[-1]).all()


def test_loads_with_the_cameras_it_was_made_with(demo):
    scene = load_scene(str(demo))
    K, poses = ring_cameras(N_VIEWS, SIZE)
    assert scene.layout == "colmap"
    assert [v.name for v in scene.views] == [f"{i:04d}.png" for i in range(N_VIEWS)]
    for i, view in enumerate(scene.views):
        assert view.size == SIZE
        np.testing.assert_allclose(view.K, K, atol=1e-9)
        np.testing.assert_allclose(view.cam_from_world, poses[i], atol=1e-9)
        assert view.mask_path is not None and view.mask_path.name == f"{i:04d}.png"
        # every sparse observation is a surface point the view sees, at its projection
        assert view.has_sparse and len(view.points_depth) >= 30
    points = scene.points3d
    assert len(points) >= 60
    for i in (0, 5):
        view = scene.views[i]
        xy, z = project(points, view.K, view.cam_from_world)
        # the loader keeps observations in point2D order; match them to their 3-D points by projection
        d = np.linalg.norm(xy[None, :, :] - view.points2d[:, None, :], axis=-1)
        nearest = d.argmin(axis=1)
        assert d[np.arange(len(nearest)), nearest].max() < 1e-6
        np.testing.assert_allclose(view.points_depth, z[nearest], rtol=1e-9)
        centre = view.camera_center
        t, _, _ = cast_rays(centre, points[nearest] - centre, DEMO_WORLD)
        np.testing.assert_allclose(t, 1.0, atol=1e-6)
        depth, _ = _gt(demo, view.name[:-4])
        sampled = sample_bilinear(depth, view.points2d)
        finite = np.isfinite(sampled)
        assert (
            np.median(
                np.abs(sampled[finite] - view.points_depth[finite]) / view.points_depth[finite]
            )
            < 2e-3
        )


def test_deterministic(tmp_path):
    a = generate_scene(tmp_path / "a", n_views=3, size=(40, 30), seed=3, points_per_view=20)
    b = generate_scene(tmp_path / "b", n_views=3, size=(40, 30), seed=3, points_per_view=20)
    c = generate_scene(tmp_path / "c", n_views=3, size=(40, 30), seed=4, points_per_view=20)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 12
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "images" / "0000.png").read_bytes() != (c / "images" / "0000.png").read_bytes()


def test_depth_of_one_view_matches_another_where_visible(demo):
    K, poses = ring_cameras(N_VIEWS, SIZE)
    depth_a, _ = _gt(demo, "0000")
    depth_b, _ = _gt(demo, "0001")
    points_cam = backproject(depth_a, K)[np.isfinite(depth_a)]
    R, t = poses[0][:, :3], poses[0][:, 3]
    world = (points_cam - t) @ R
    xy, z = project(world, K, poses[1])
    inside = (
        (z > 0)
        & (xy[:, 0] > 1)
        & (xy[:, 0] < SIZE[0] - 1)
        & (xy[:, 1] > 1)
        & (xy[:, 1] < SIZE[1] - 1)
    )
    # visible in B: B's ray towards the point first hits the point itself (exact ray cast)
    centre_b = -poses[1][:, :3].T @ poses[1][:, 3]
    t, _, _ = cast_rays(centre_b, world[inside] - centre_b, DEMO_WORLD)
    visible = np.abs(t - 1.0) < 1e-5
    assert visible.mean() > 0.5
    sampled = sample_bilinear(depth_b, xy[inside][visible])
    z = z[inside][visible]
    finite = np.isfinite(sampled)
    assert finite.mean() > 0.95
    rel = np.abs(sampled[finite] - z[finite]) / z[finite]
    # bilinear interpolation between pixel centres only errs across edges and on curved surfaces
    assert np.median(rel) < 1e-3
    assert np.mean(rel < 1e-2) > 0.9


def test_points_of_one_view_are_hit_by_the_rays_of_another(demo):
    """Exact: B's GT points, seen along A's rays, are the surfaces A's ray caster hits."""
    K, poses = ring_cameras(N_VIEWS, SIZE)
    depth_b, _ = _gt(demo, "0003")
    world = (backproject(depth_b, K)[np.isfinite(depth_b)] - poses[3][:, 3]) @ poses[3][:, :3]
    R_a = poses[2][:, :3]
    centre_a = -R_a.T @ poses[2][:, 3]
    dirs = world - centre_a
    t, _, _ = cast_rays(centre_a, dirs, DEMO_WORLD)  # t = 1 means the first hit is the point itself
    visible = np.abs(t - 1.0) < 1e-5
    assert visible.mean() > 0.5
    # nothing is hit beyond the point's surface: a first hit is never behind it
    assert np.all(t[np.isfinite(t)] <= 1.0 + 1e-4)  # float32 depth, grazing rays


def test_normals_match_normals_from_depth_on_planar_regions(demo):
    K, _ = ring_cameras(N_VIEWS, SIZE)
    for stem in ("0000", "0005"):
        depth, normal = _gt(demo, stem)
        from_depth = normals_from_depth(depth, K)
        # planar: the GT normal is the same over the 3x3 neighbourhood the differences use
        same = np.ones(depth.shape, bool)
        same[[0, -1], :] = same[:, [0, -1]] = False
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                shifted = np.roll(np.roll(normal, dy, axis=0), dx, axis=1)
                same &= np.nan_to_num(np.einsum("hwc,hwc->hw", shifted, normal)) > 1 - 1e-6
                # and one surface, not two parallel ones (the box top over the ground)
                near = (
                    np.abs(np.roll(np.roll(depth, dy, axis=0), dx, axis=1) - depth) < 0.02 * depth
                )
                same &= np.nan_to_num(near).astype(bool)
        assert same.sum() > 0.3 * np.isfinite(depth).sum()
        cos = np.sum(from_depth[same] * normal[same], axis=-1)
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.5


def test_normals_are_unit_and_face_the_camera(demo):
    K, _ = ring_cameras(N_VIEWS, SIZE)
    depth, normal = _gt(demo, "0002")
    valid = np.isfinite(depth)
    assert (np.isfinite(normal).all(axis=-1) == valid).all()
    np.testing.assert_allclose(np.linalg.norm(normal[valid], axis=-1), 1.0, atol=1e-5)
    rays = pixel_rays(K, SIZE)
    assert (np.sum(normal[valid] * rays[valid], axis=-1) < 0).all()
    # the ground (world up) is the most common normal; in camera 2 it is R @ (0, 0, 1)
    _, poses = ring_cameras(N_VIEWS, SIZE)
    up = poses[2][:, :3] @ np.array([0.0, 0.0, 1.0])
    assert (np.sum(normal[valid] * up, axis=-1) > 1 - 1e-5).mean() > 0.3


def test_mask_is_the_foreground(demo):
    import cv2

    depth, _ = _gt(demo, "0004")
    mask = cv2.imread(str(demo / "mask" / "0004.png"), cv2.IMREAD_GRAYSCALE)
    assert ((mask > 0) == np.isfinite(depth)).all()


def test_render_view_checks_shapes():
    K, poses = ring_cameras(4, (32, 24))
    with pytest.raises(
        ValueError,
        match=r"expected K \(3, 3\) and cam_from_world \(3, 4\), got \(3, 3\) and \(4, 4\)",
    ):
        render_view(K, np.eye(4), (32, 24))
    with pytest.raises(ValueError, match="n_views must be at least 2, got 1"):
        generate_scene("/nonexistent/never", n_views=1)
