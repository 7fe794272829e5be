"""DTU scenes: IDR cameras.npz (K and pose recovered, +0.5 pixel shift), 2DGS layout, dataset lists."""

from __future__ import annotations

import numpy as np
import pytest

from priorbake.errors import InputError
from priorbake.scene import load_image, load_scene
from priorbake.scene.datasets import (
    DTU_SCANS,
    NERF_SYNTHETIC_SCENES,
    SHINY_SCENES,
    TNT_SCENES,
    benchmark_scenes,
    detect_layout,
)
from priorbake.scene.dtu import decompose_projection
from tests.support.scenes import write_colmap_scene, write_dtu_idr_scene


def test_idr_cameras_recovered(tmp_path):
    info = write_dtu_idr_scene(tmp_path / "dtu" / "scan24", n_views=5)
    scene = load_scene("dtu/scan24", data_root=tmp_path)
    assert scene.layout == "dtu-idr" and scene.id == "dtu/scan24" and not scene.has_sparse
    assert [v.name for v in scene.views] == info.names
    np.testing.assert_allclose(
        scene.extras["scale_mat"], np.repeat(info.extras["scale_mat"][None], 5, axis=0)
    )
    for i, view in enumerate(scene.views):
        np.testing.assert_allclose(view.K, info.K[i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(view.cam_from_world, info.cam_from_world[i], rtol=0, atol=1e-10)
        assert view.size == info.size
        assert view.mask_path == (tmp_path / "dtu" / "scan24" / "mask" / f"{i:03d}.png")
        np.testing.assert_array_equal(load_image(view).mask, info.object_mask[i])


def test_idr_projection_matches_the_file_with_half_pixel_shift(tmp_path):
    """P of the file maps a point to integer-centred pixels; the loaded K to +0.5-centred ones."""
    info = write_dtu_idr_scene(tmp_path / "dtu" / "scan1", n_views=3)
    data = np.load(info.root / "cameras.npz")
    scene = load_scene(info.root)
    point_norm = np.array([0.2, -0.1, 0.4, 1.0])
    point_mm = data["scale_mat_1"] @ point_norm
    uvw = data["world_mat_1"][:3] @ point_mm
    view = scene.views[1]
    cam = view.cam_from_world @ point_norm
    xy = (view.K @ cam)[:2] / cam[2]
    np.testing.assert_allclose(xy, uvw[:2] / uvw[2] + 0.5, atol=1e-9)


def test_idr_without_scale_mat_images_dir_and_same_name_masks(tmp_path):
    info = write_dtu_idr_scene(
        tmp_path / "dtu" / "scan2",
        n_views=3,
        with_scale_mat=False,
        image_dir_name="images",
        mask_names="same",
    )
    scene = load_scene(info.root)
    assert scene.image_dir == (info.root / "images").resolve()
    for i, view in enumerate(scene.views):
        np.testing.assert_allclose(view.cam_from_world, info.cam_from_world[i], atol=1e-10)
        assert view.mask_path.name == info.names[i]


def test_decompose_projection_fixes_sign_and_scale():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.1, 0.2, 3.0])
    K_int = np.array([[500.0, 0.0, 319.5], [0.0, 510.0, 239.5], [0.0, 0.0, 1.0]])
    for factor in (1.0, -3.0, 0.002):
        K, cam_from_world = decompose_projection(factor * K_int @ np.c_[R, t])
        np.testing.assert_allclose(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]], atol=1e-9)
        np.testing.assert_allclose(cam_from_world, np.c_[R, t], atol=1e-12)


def test_sparse_model_wins_and_dtu_layout(tmp_path):
    root = tmp_path / "dtu" / "scan3"
    write_dtu_idr_scene(root, n_views=3, image_dir_name="images")
    info = write_colmap_scene(root, n_views=3, with_masks=True)  # overwrites images/, adds sparse/0
    assert detect_layout(root, "dtu") == "dtu"
    scene = load_scene(root)
    assert scene.layout == "dtu" and scene.has_sparse
    np.testing.assert_allclose(scene.views[0].cam_from_world, info.cam_from_world[0], atol=1e-12)


def test_idr_bad_files(tmp_path):
    root = tmp_path / "dtu" / "scan4"
    write_dtu_idr_scene(root, n_views=3)
    path = root / "cameras.npz"
    (root / "image" / "000002.png").unlink()
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert str(err.value) == (
        f"{path}: 3 cameras but 2 images in {root / 'image'}; the scan's images and cameras.npz must match"
    )
    path.write_bytes(b"not a zip file at all")
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert str(err.value).startswith(f"{path}: not a readable .npz file (")
    assert str(err.value).endswith("); re-download or regenerate it")
    np.savez(path, something=np.eye(3))
    with pytest.raises(InputError) as err:
        load_scene(root)
    assert (
        str(err.value)
        == f"{path}: no world_mat_<i> arrays in the file; use an IDR-style cameras.npz"
    )


def test_missing_scene_folder(tmp_path):
    with pytest.raises(InputError) as err:
        load_scene(tmp_path / "nowhere" / "scan1")
    path = tmp_path / "nowhere" / "scan1"
    assert str(err.value) == f"{path}: scene folder not found; check the path given to --scene"
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError) as err:
        load_scene(tmp_path / "file")
    assert (
        str(err.value)
        == f"{tmp_path / 'file'}: is a file, not a scene folder; pass the folder that holds the scene"
    )


def test_benchmark_lists():
    assert DTU_SCANS == (24, 37, 40, 55, 63, 65, 69, 83, 97, 105, 106, 110, 114, 118, 122)
    assert (
        benchmark_scenes("dtu")[:2] == ["dtu/scan24", "dtu/scan37"]
        and len(benchmark_scenes("dtu")) == 15
    )
    assert benchmark_scenes("tnt") == [f"tnt/{s}" for s in TNT_SCENES] and len(TNT_SCENES) == 6
    assert benchmark_scenes("shiny") == [f"shiny_blender/{s}" for s in SHINY_SCENES]
    assert len(NERF_SYNTHETIC_SCENES) == 8 and "lego" in NERF_SYNTHETIC_SCENES
    with pytest.raises(InputError) as err:
        benchmark_scenes("kitti")
    assert (
        str(err.value)
        == "unknown dataset 'kitti'; choose one of dtu, nerf_synthetic, shiny_blender, tnt"
    )
