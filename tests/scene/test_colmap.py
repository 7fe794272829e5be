"""COLMAP scenes: round trips of real pycolmap models, resolution, layouts, bad input."""

from __future__ import annotations

import os

import numpy as np
import pycolmap
import pytest

from priorbake.errors import InputError
from priorbake.scene import load_image, load_scene, resolve_scene
from priorbake.scene.colmap import UNDISTORTED_DIR, read_model
from tests.support.scenes import write_colmap_scene


def _assert_matches(scene, info):
    assert [v.name for v in scene.views] == info.names
    np.testing.assert_allclose(scene.points3d, info.points3d, rtol=0, atol=1e-12)
    for i, view in enumerate(scene.views):
        assert view.size == info.size
        np.testing.assert_allclose(view.K, info.K[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(view.cam_from_world, info.cam_from_world[i], rtol=0, atol=1e-12)
        assert view.image_path == (info.image_dir / view.name).resolve()
        np.testing.assert_allclose(view.points2d, info.points2d[i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(view.points_depth, info.points_depth[i], rtol=1e-12)


@pytest.mark.parametrize(
    ("text", "sparse_subdir", "camera_model"),
    [
        (False, "sparse/0", "PINHOLE"),
        (True, "sparse", "SIMPLE_PINHOLE"),
        (True, "sparse/0", "PINHOLE"),
    ],
)
def test_round_trip(tmp_path, text, sparse_subdir, camera_model):
    info = write_colmap_scene(
        tmp_path / "mine" / "s1",
        n_views=4,
        text=text,
        sparse_subdir=sparse_subdir,
        camera_model=camera_model,
    )
    assert info.sparse_dir == tmp_path / "mine" / "s1" / sparse_subdir
    suffix = ".txt" if text else ".bin"
    assert (info.sparse_dir / f"images{suffix}").is_file()
    scene = load_scene(tmp_path / "mine" / "s1")
    assert scene.id == "mine/s1" and scene.layout == "colmap"
    assert scene.image_dir == (tmp_path / "mine" / "s1" / "images").resolve()
    _assert_matches(scene, info)
    if camera_model == "SIMPLE_PINHOLE":
        assert scene.views[0].K[0, 0] == scene.views[0].K[1, 1]


def test_sparse_points_are_the_analytic_projection(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=5, n_points=80, unmatched_keypoints=7)
    scene = load_scene(tmp_path / "d" / "s")
    rec = pycolmap.Reconstruction(str(info.sparse_dir))
    for i, view in enumerate(scene.views):
        # Every observation of a 3D point, and none of the unmatched keypoints.
        assert rec.images[i + 1].num_points2D() == len(view.points_depth) + 7
        assert view.has_sparse
        ids = [p.point3D_id for p in rec.images[i + 1].points2D if p.has_point3D()]
        world = np.array([rec.points3D[j].xyz for j in ids])
        cam = world @ info.cam_from_world[i, :, :3].T + info.cam_from_world[i, :, 3]
        uvw = cam @ info.K[i].T
        np.testing.assert_allclose(view.points2d, uvw[:, :2] / uvw[:, 2:], rtol=0, atol=1e-9)
        np.testing.assert_allclose(view.points_depth, cam[:, 2], rtol=1e-12)
        # The observed surface point is at the rendered depth of its pixel (within a pixel's slope).
        xy = view.points2d
        rendered = info.depth[i][np.floor(xy[:, 1]).astype(int), np.floor(xy[:, 0]).astype(int)]
        assert np.median(np.abs(rendered - view.points_depth) / view.points_depth) < 0.02
        assert np.all(view.points_depth > 0)


def test_outliers_point_at_wrong_depths(tmp_path):
    info = write_colmap_scene(
        tmp_path / "d" / "s", n_views=4, n_points=100, outlier_fraction=0.25, seed=3
    )
    scene = load_scene(tmp_path / "d" / "s")
    total = sum(int(o.sum()) for o in info.points_outlier)
    n_obs = sum(len(o) for o in info.points_outlier)
    assert 0.15 * n_obs < total < 0.35 * n_obs
    for i, view in enumerate(scene.views):
        xy = view.points2d
        true = info.depth[i][np.floor(xy[:, 1]).astype(int), np.floor(xy[:, 0]).astype(int)]
        rel = np.abs(true - view.points_depth) / view.points_depth
        assert np.all(rel[info.points_outlier[i]] > 0.05)
        assert np.median(rel[~info.points_outlier[i]]) < 0.02


def test_inverse_depth_images_decode_to_the_true_inverse_depth(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2, image_mode="inverse_depth")
    scene = load_scene(tmp_path / "d" / "s")
    assert info.inv_min < info.inv_max
    for i, view in enumerate(scene.views):
        rgb = load_image(view).rgb
        np.testing.assert_array_equal(rgb[..., 0], rgb[..., 2])
        np.testing.assert_allclose(
            info.decode_inverse_depth(rgb[..., 1]),
            1 / info.depth[i],
            rtol=0,
            atol=(info.inv_max - info.inv_min) / 65535 * 0.51 + 1e-7,
        )
        np.testing.assert_allclose(
            rgb[..., 0], info.encode_inverse_depth(info.depth[i]), rtol=0, atol=0.51 / 65535 + 1e-7
        )


def test_texture_images_load_at_camera_size(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2, size=(40, 30))
    view = load_scene(tmp_path / "d" / "s").views[1]
    image = load_image(view)
    assert image.size == (40, 30) and image.mask is None and not view.has_mask
    assert 0.2 < float(image.rgb.mean()) < 0.8
    assert info.depth.shape == (2, 30, 40) and np.all(np.isfinite(info.depth))


def test_dataset_names_pick_the_layout_and_masks_are_found(tmp_path):
    write_colmap_scene(tmp_path / "dtu" / "scan3", n_views=3, with_masks=True)
    write_colmap_scene(tmp_path / "tnt" / "Barn", n_views=3)
    dtu = load_scene("dtu/scan3", data_root=tmp_path)
    assert dtu.layout == "dtu" and dtu.id == "dtu/scan3"
    view = dtu.views[0]
    assert view.mask_path == tmp_path / "dtu" / "scan3" / "mask" / "0000.png" and view.has_mask
    assert load_image(view).mask.any()
    assert load_scene("dtu/3", data_root=tmp_path).id == "dtu/scan3"
    tnt = load_scene("tnt/Barn", data_root=tmp_path)
    assert tnt.layout == "tnt" and tnt.views[0].mask_path is None


def test_resolve_scene_sources(tmp_path, monkeypatch):
    write_colmap_scene(tmp_path / "root" / "ds" / "a", n_views=2)
    target = (tmp_path / "root" / "ds" / "a").resolve()
    assert resolve_scene("ds/a", data_root=tmp_path / "root") == (target, "ds/a")
    monkeypatch.setenv("PRIORBAKE_DATA", str(tmp_path / "root"))
    assert resolve_scene("ds/a") == (target, "ds/a")
    monkeypatch.delenv("PRIORBAKE_DATA")
    monkeypatch.chdir(tmp_path / "root" / "..")
    os.symlink(tmp_path / "root", tmp_path / "data")
    assert resolve_scene("ds/a")[1] == "ds/a"  # default ./data
    assert resolve_scene(str(target)) == (target, "ds/a")  # plain absolute path
    assert resolve_scene("root/ds/a") == (target, "ds/a")  # plain relative path


def test_unknown_scene_names_what_was_tried(tmp_path, monkeypatch):
    monkeypatch.delenv("PRIORBAKE_DATA", raising=False)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError) as err:
        load_scene("dtu/scan99")
    assert str(err.value) == (
        "scene 'dtu/scan99' not found (tried data/dtu/scan99, dtu/scan99; data root from the default ./data); "
        "pass --data-root or set PRIORBAKE_DATA to the folder holding <dataset>/<scene>"
    )
    with pytest.raises(InputError) as err:
        resolve_scene("x/y", data_root=tmp_path / "d")
    assert str(err.value) == (
        f"scene 'x/y' not found (tried {tmp_path / 'd' / 'x' / 'y'}, x/y; data root from --data-root); "
        "pass --data-root or set PRIORBAKE_DATA to the folder holding <dataset>/<scene>"
    )


def test_no_sparse_model(tmp_path):
    root = tmp_path / "d" / "s"
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "sparse" / "0" / "cameras.bin").write_bytes(b"")
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert str(err.value) == (
        f"{root.resolve()}: no sparse model (looked for sparse/0 and sparse with cameras, images and points3D "
        "as .bin or .txt); run COLMAP's mapper or copy the model there"
    )
    (root / "sparse").rename(tmp_path / "gone")
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert str(err.value) == (
        f"{root.resolve()}: not a scene folder (looked for transforms_*.json, sparse/0 or sparse with a COLMAP model, "
        "and cameras.npz); point --scene at a scene folder"
    )


def _unreadable(path):
    return (
        f"{path}: not a readable COLMAP model file (truncated or corrupt); "
        "re-export the model (colmap model_converter) or rerun the reconstruction"
    )


@pytest.mark.parametrize(
    "name", ["points3D.bin", "images.bin", "frames.bin", "rigs.bin", "cameras.bin"]
)
def test_garbage_binary_model_files(tmp_path, name):
    """Random bytes make pycolmap loop for ever or crash; they must be refused first."""
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2, n_points=10)
    path = info.sparse_dir / name
    path.write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(InputError) as err:
        load_scene(info.root)
    assert str(err.value) == _unreadable(path)


@pytest.mark.parametrize("name", ["points3D.bin", "images.bin", "frames.bin"])
def test_truncated_and_body_garbage_binary_files(tmp_path, name):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2, n_points=10)
    path = info.sparse_dir / name
    data = path.read_bytes()
    path.write_bytes(data[:-5])
    with pytest.raises(InputError) as err:
        load_scene(info.root)
    assert str(err.value) == _unreadable(path)
    # A plausible count followed by random records.
    path.write_bytes(data[:8] + np.random.default_rng(1).bytes(len(data) - 8))
    with pytest.raises(InputError) as err:
        read_model(info.sparse_dir)
    assert str(err.value).startswith(f"{info.sparse_dir}") or str(err.value).startswith(f"{path}")
    assert "COLMAP model" in str(err.value) and "\n" not in str(err.value)


def test_garbage_text_model_is_rewrapped(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2, n_points=10, text=True)
    (info.sparse_dir / "images.txt").write_text("hello world\nfoo\n")
    with pytest.raises(InputError) as err:
        load_scene(info.root)
    message = str(err.value)
    assert message.startswith(f"{info.sparse_dir}: cannot read the COLMAP model (ValueError: ")
    assert message.endswith(
        "); re-export it with colmap model_converter or rerun the reconstruction"
    )
    assert "\n" not in message


def test_legacy_model_without_rigs_and_frames(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=3)
    (info.sparse_dir / "rigs.bin").unlink()
    (info.sparse_dir / "frames.bin").unlink()
    _assert_matches(load_scene(info.root), info)


def test_image_named_by_the_model_missing(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=3)
    missing = info.image_dir / "0001.png"
    missing.unlink()
    with pytest.raises(InputError) as err:
        load_scene(info.root)
    assert str(err.value) == (
        f"{missing}: image named by the model {info.sparse_dir} is missing; copy it there or remove it from the model"
    )


def test_missing_image_folder(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2)
    (info.root / "images").rename(info.root / "imgs")
    with pytest.raises(InputError) as err:
        load_scene(info.root)
    assert str(err.value) == (
        f"{info.root.resolve() / 'images'}: image folder not found; put the scene's images in {info.root.resolve() / 'images'}"
    )


def test_distorted_model_refused_with_the_undistort_command(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2, camera_model="OPENCV")
    root = info.root.resolve()
    with pytest.raises(InputError) as err:
        load_scene(info.root)
    assert str(err.value) == (
        f"{root / 'sparse' / '0' / 'cameras.bin'}: camera 1 uses the distorted model OPENCV; undistort the scene "
        f"with `colmap image_undistorter --image_path {root / 'images'} --input_path {root / 'sparse' / '0'} "
        "--output_path OUT --output_type COLMAP` and use OUT, or pass --undistort"
    )


def test_zero_distortion_is_a_pinhole(tmp_path):
    info = write_colmap_scene(
        tmp_path / "d" / "s", n_views=2, camera_model="SIMPLE_RADIAL", text=True
    )
    cameras = info.sparse_dir / "cameras.txt"
    lines = cameras.read_text().splitlines()
    fields = lines[-1].split()
    fields[-1] = "0"
    cameras.write_text("\n".join(lines[:-1] + [" ".join(fields)]) + "\n")
    view = load_scene(info.root).views[0]
    np.testing.assert_allclose(view.K, info.K[0])


def test_undistort_writes_once_and_reuses(tmp_path, monkeypatch):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=3, camera_model="OPENCV", n_points=60)
    scene = load_scene(info.root, undistort=True)
    out = (info.root / UNDISTORTED_DIR).resolve()
    assert scene.image_dir == out / "images"
    assert (out / "images" / "0000.png").is_file()
    assert scene.extras["undistorted_from"] == str(info.root / "sparse" / "0")
    rec = pycolmap.Reconstruction(scene.extras["sparse_dir"])
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    for i, view in enumerate(scene.views):
        np.testing.assert_allclose(view.cam_from_world, info.cam_from_world[i], atol=1e-9)
        assert view.size == tuple(load_image(view).size)
        # Undistorted observations are the pinhole projection of their 3D points.
        ids = [
            p.point3D_id
            for p in rec.images[rec.find_image_with_name(view.name).image_id].points2D
            if p.has_point3D()
        ]
        world = np.array([rec.points3D[j].xyz for j in ids])
        cam = world @ view.cam_from_world[:, :3].T + view.cam_from_world[:, 3]
        uvw = cam @ view.K.T
        np.testing.assert_allclose(view.points2d, uvw[:, :2] / uvw[:, 2:], atol=1e-3)
    assert not list(info.root.glob(f"{UNDISTORTED_DIR}.tmp-*"))

    def refuse(*args, **kwargs):
        raise AssertionError("undistort_images called again")

    monkeypatch.setattr(pycolmap, "undistort_images", refuse)
    again = load_scene(info.root, undistort=True)
    assert [v.name for v in again.views] == [v.name for v in scene.views]


def test_undistort_leaves_pinhole_scenes_alone(tmp_path):
    info = write_colmap_scene(tmp_path / "d" / "s", n_views=2)
    scene = load_scene(info.root, undistort=True)
    assert scene.image_dir == info.image_dir.resolve()
    assert not (info.root / UNDISTORTED_DIR).exists()
