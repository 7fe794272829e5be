"""Blender / NeRF-synthetic scenes: intrinsics, the OpenGL -> OpenCV conversion, lego_mini, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from priorbake.errors import InputError
from priorbake.scene import load_image, load_scene
from priorbake.scene.blender import blender_cam_from_world
from tests.support.paths import TEST_DATA, TEST_DATA_ENV
from tests.support.scenes import write_blender_scene

LEGO_MINI = TEST_DATA / "lego_mini"


def _nerf_pixel(transform_matrix, K, point):
    """Project a world point the way NeRF's ray generator defines the camera (OpenGL axes)."""
    c2w = np.asarray(transform_matrix, dtype=np.float64)
    p = np.linalg.inv(c2w) @ np.append(point, 1.0)  # camera frame: x right, y up, looking down -z
    x = K[0, 2] + K[0, 0] * p[0] / -p[2]
    y = K[1, 2] - K[1, 1] * p[1] / -p[2]
    return np.array([x, y]), -p[2]


def _project(view, point):
    cam = view.cam_from_world[:, :3] @ point + view.cam_from_world[:, 3]
    uvw = view.K @ cam
    return uvw[:2] / uvw[2], cam[2]


def test_camera_angle_x_with_extensions(tmp_path):
    info = write_blender_scene(
        tmp_path / "nerf_synthetic" / "box", n_views=4, size=(40, 32), intrinsics="angle"
    )
    scene = load_scene(tmp_path / "nerf_synthetic" / "box")
    assert scene.layout == "blender" and scene.split == "train" and scene.id == "nerf_synthetic/box"
    assert scene.points3d is None and not scene.has_sparse
    # Numbers compared as numbers: r_0, r_5, r_10, r_15 (plain string order would put r_10 first).
    assert [v.name for v in scene.views] == [
        "train/r_0.png",
        "train/r_5.png",
        "train/r_10.png",
        "train/r_15.png",
    ]
    fx = 0.5 * 40 / math.tan(0.25)
    point = np.array([0.3, -0.2, 0.5])
    for i, view in enumerate(scene.views):
        np.testing.assert_allclose(view.K, [[fx, 0, 20], [0, fx, 16], [0, 0, 1]], rtol=1e-12)
        assert view.size == (40, 32) and view.alpha_mask and view.mask_path is None
        expected_xy, expected_z = _nerf_pixel(info.extras["transforms"][i], view.K, point)
        xy, z = _project(view, point)
        np.testing.assert_allclose(xy, expected_xy, atol=1e-9)
        np.testing.assert_allclose(z, expected_z, rtol=1e-12)
        np.testing.assert_allclose(view.cam_from_world, info.cam_from_world[i], atol=1e-12)
        R = view.cam_from_world[:, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0


def test_fl_intrinsics_without_extension(tmp_path):
    info = write_blender_scene(
        tmp_path / "shiny_blender" / "toy",
        n_views=3,
        size=(36, 28),
        intrinsics="fl",
        with_extension=False,
    )
    meta = json.loads((info.root / "transforms_train.json").read_text())
    assert meta["frames"][0]["file_path"] == "./train/r_0"
    scene = load_scene(info.root)
    for i, view in enumerate(scene.views):
        assert view.image_path == (info.root / info.names[i]).resolve()
        np.testing.assert_allclose(
            view.K, [[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1]]
        )
        assert view.K[0, 0] != view.K[1, 1]
        point = np.array([-0.1, 0.25, 0.1])
        expected_xy, _ = _nerf_pixel(meta["frames"][i]["transform_matrix"], view.K, point)
        np.testing.assert_allclose(_project(view, point)[0], expected_xy, atol=1e-9)


def test_rgba_images_give_white_background_and_alpha_mask(tmp_path):
    info = write_blender_scene(tmp_path / "b" / "s", n_views=2, size=(30, 24))
    view = load_scene(info.root).views[1]
    image = load_image(view)
    np.testing.assert_array_equal(image.mask, info.object_mask[1])
    np.testing.assert_array_equal(image.rgb[~info.object_mask[1]], 1.0)
    assert image.mask.any() and not image.mask.all()


def test_rendered_depth_agrees_with_loaded_cameras(tmp_path):
    info = write_blender_scene(tmp_path / "b" / "s", n_views=2, size=(30, 24))
    view = load_scene(info.root).views[0]
    i, j = np.argwhere(info.object_mask[0])[0]
    d = info.depth[0, i, j]
    cam = np.linalg.inv(view.K) @ np.array([j + 0.5, i + 0.5, 1.0]) * d
    world = view.cam_from_world[:, :3].T @ (cam - view.cam_from_world[:, 3])
    lo, hi = np.array([-0.5, -0.4, 0.0]), np.array([0.5, 0.4, 0.7])
    assert np.all(world > lo - 1e-9) and np.all(world < hi + 1e-9)
    assert np.min(np.minimum(np.abs(world - lo), np.abs(world - hi))) < 1e-9  # on a face of the box


def test_other_split_and_missing_split(tmp_path):
    root = tmp_path / "b" / "s"
    write_blender_scene(root, n_views=2, split="train")
    test_info = write_blender_scene(root, n_views=3, split="test")
    scene = load_scene(root, split="test")
    assert scene.split == "test" and [v.name for v in scene.views] == test_info.names
    with pytest.raises(InputError) as err:
        load_scene(root, split="val")
    assert str(err.value) == (
        f"{root.resolve() / 'transforms_val.json'}: transforms file for split 'val' not found "
        "(splits here: transforms_test.json, transforms_train.json); pass --split or fix --scene"
    )


def test_malformed_transforms(tmp_path):
    root = tmp_path / "b" / "s"
    write_blender_scene(root, n_views=2)
    path = root.resolve() / "transforms_train.json"
    path.write_text('{"camera_angle_x": 0.5, "frames": [')
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert str(err.value) == (
        f"{path}: not valid JSON (Expecting value: line 1 column 36 (char 35)); fix or regenerate the file"
    )
    path.write_text('{"camera_angle_x": 0.5}')
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert str(err.value) == f"{path}: no 'frames' list in the file; fix or regenerate it"
    path.write_text(json.dumps({"camera_angle_x": 0.5, "frames": [{"file_path": "./train/r_0"}]}))
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert (
        str(err.value) == f"{path}: frame 0 needs 'file_path' and 'transform_matrix'; fix the file"
    )
    path.write_text(
        json.dumps(
            {
                "camera_angle_x": 0.5,
                "frames": [{"file_path": "./train/r_0", "transform_matrix": [[1, 0], [0, 1]]}],
            }
        )
    )
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert (
        str(err.value)
        == f"{path}: frame 0 has a transform_matrix that is not a finite 4x4 matrix; fix the file"
    )
    path.write_text(
        json.dumps(
            {"frames": [{"file_path": "./train/r_0", "transform_matrix": np.eye(4).tolist()}]}
        )
    )
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert (
        str(err.value)
        == f"{path}: no intrinsics (need camera_angle_x or fl_x/fl_y); add them to the file"
    )


def test_frame_image_missing(tmp_path):
    root = tmp_path / "b" / "s"
    write_blender_scene(root, n_views=2, with_extension=False)
    (root / "train" / "r_5.png").unlink()
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert str(err.value) == (
        f"{root.resolve() / 'train' / 'r_5'}: image named by {root.resolve() / 'transforms_train.json'} is missing "
        "(also tried .png/.jpg); copy the image there or fix its file_path"
    )


def test_blender_cam_from_world_axes():
    """A camera at (0, 0, 5) looking down -z in OpenGL terms: OpenCV z points to -z in the world."""
    c2w = np.eye(4)
    c2w[2, 3] = 5.0
    cam_from_world = blender_cam_from_world(c2w)
    np.testing.assert_allclose(cam_from_world[:, :3], np.diag([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(cam_from_world[:, 3], [0.0, 0.0, 5.0])
    # The world point (1, 2, 0): right of and above the axis -> x > 0, y < 0 (OpenCV y is down).
    np.testing.assert_allclose(cam_from_world @ [1.0, 2.0, 0.0, 1.0], [1.0, -2.0, 5.0])


@pytest.mark.skipif(
    not LEGO_MINI.is_dir(),
    reason=f"optional test data {LEGO_MINI} is absent (set ${TEST_DATA_ENV} to its folder)",
)
def test_lego_mini():
    scene = load_scene(LEGO_MINI)
    assert scene.layout == "blender" and len(scene.views) == 17
    assert scene.views[0].name == "train/r_0.png"
    meta = json.loads((LEGO_MINI / "transforms_train.json").read_text())
    assert sorted(v.name for v in scene.views) == sorted(
        f["file_path"][2:] + ".png" for f in meta["frames"]
    )
    for view in scene.views:
        assert view.size == (800, 800) and view.alpha_mask
        xy, z = _project(view, np.zeros(3))
        assert z > 0  # the origin is in front of every camera
        assert np.all(np.abs(xy - 400.0) < 40.0)  # and near the image centre
    # Points inside lego project onto its alpha mask in every view (a wrong axis flip breaks this),
    # and a point well above it falls outside the mask in some views.
    masks = [load_image(view).mask for view in scene.views]

    def on_mask(point):
        hits = []
        for view, mask in zip(scene.views, masks, strict=True):
            xy, _ = _project(view, np.asarray(point, dtype=np.float64))
            hits.append(bool(mask[int(xy[1]), int(xy[0])]))
        return hits

    for point in ([0, 0, 0], [0, 0, 0.3], [0.3, 0, 0]):
        assert all(on_mask(point)), point
    assert not all(on_mask([0, 0, 1.6]))
    image = load_image(scene.views[0])
    assert image.size == (800, 800) and image.mask is not None
    assert 0.05 < image.mask.mean() < 0.6
    np.testing.assert_array_equal(image.rgb[0, 0], 1.0)  # transparent corner composited on white
    test = load_scene(LEGO_MINI, split="test")
    assert len(test.views) == 8 and test.split == "test"
