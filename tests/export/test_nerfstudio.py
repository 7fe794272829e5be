"""nerfstudio / dn-splatter export, read back the way their code reads it.

nerfstudio-project/nerfstudio at ef0d2c31:
- ``nerfstudio/data/dataparsers/nerfstudio_dataparser.py``: frames sorted by
  ``np.argsort`` of their resolved image paths (``_generate_dataparser_outputs``),
  ``depth_unit_scale_factor: float = 1e-3`` (the config), ``ply_file_path``
  joined to the data folder and read by ``_load_3D_points`` (nerfstudio 1.1.5).
- ``nerfstudio/data/utils/data_utils.py`` ``get_depth_image_from_path``: a
  ``.npy`` depth is ``np.load(...) * scale_factor`` then ``cv2.resize`` nearest,
  with ``scale_factor = depth_unit_scale_factor * dataparser_scale``
  (``depth_dataset.py`` ``get_metadata``).
maturk/dn-splatter:
- ``dn_splatter/data/normal_nerfstudio.py`` ``get_normal_filepaths``:
  ``natsorted(glob(normals_from_pretrain/*.png))``, paired with the sorted
  images by position (``[Path(normal_filenames[i]) for i in indices]``, then
  only ``assert name.stem in stems``); ``normal_format = "opengl"``.
- ``dn_splatter/data/dn_dataset.py`` ``get_normal_image_from_path``:
  ``np.array(Image.open(path))[..., :3] / 255``, ``2 x - 1``, ``@ diag(1, -1, -1)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from natsort import natsorted
from PIL import Image
from plyfile import PlyData

import priorbake
from priorbake.errors import InputError
from priorbake.export.nerfstudio import ordered_stems
from priorbake.export.registry import export_cache
from tests.export.builders import bake, write_scene


@pytest.fixture(scope="module")
def colmap(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ns_colmap")
    info = write_scene(tmp / "scene", "colmap", size=(40, 28))
    cache = bake(tmp / "scene", tmp / "c.zarr", info)
    result = export_cache(cache, "vggt", "nerfstudio", tmp / "ns")
    return tmp, info, cache, result


@pytest.fixture(scope="module")
def blender(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ns_blender")
    info = write_scene(tmp / "scene", "blender", size=(32, 24), n_views=3)
    cache = bake(tmp / "scene", tmp / "c.zarr", info)
    result = export_cache(cache, "vggt", "nerfstudio", tmp / "ns")
    return tmp, info, cache, result


def ns_frames(data_dir: Path):
    """nerfstudio's frame order: np.argsort of the resolved image paths."""
    meta = json.loads((data_dir / "transforms.json").read_text())
    fnames = [data_dir / Path(f["file_path"]) for f in meta["frames"]]
    order = np.argsort(fnames)
    return meta, [meta["frames"][k] for k in order], [fnames[k] for k in order]


def ns_depth(path: Path, w: int, h: int, scale: float) -> np.ndarray:
    """get_depth_image_from_path for a .npy file."""
    image = np.load(path).astype(np.float32) * scale
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_NEAREST)


def dn_normal(path: Path) -> np.ndarray:
    """dn-splatter's opengl camera-frame decoding, returned in OpenCV axes in [-1, 1]."""
    rgb = np.array(Image.open(path), dtype="uint8")[..., :3].astype(np.float32) / 255.0
    return (2 * rgb - 1) @ np.diag([1.0, -1.0, -1.0]).astype(np.float32)


def test_depth_reads_back_in_scene_units_with_the_default_factor(colmap):
    tmp, info, cache, _ = colmap
    data = tmp / "ns"
    meta, frames, fnames = ns_frames(data)
    prior = priorbake.open_cache(cache).prior("vggt")
    dataparser_scale = 0.25  # any pose scale; nerfstudio multiplies depth by it too
    for frame, fname in zip(frames, fnames, strict=True):
        i = prior.names.index(fname.name)
        depth = ns_depth(
            data / frame["depth_file_path"], meta["w"], meta["h"], 1e-3 * dataparser_scale
        )
        truth = prior[i].depth * dataparser_scale
        valid = np.isfinite(truth)
        np.testing.assert_allclose(depth[valid], truth[valid], rtol=1e-6)
        assert (depth[~valid] == 0).all() and (~valid).any()


def test_frames_cameras_and_points(colmap):
    tmp, info, cache, result = colmap
    data = tmp / "ns"
    meta, frames, fnames = ns_frames(data)
    c = priorbake.open_cache(cache)
    assert (meta["fl_x"], meta["cx"], meta["w"], meta["h"]) == (
        c.K[0][0, 0],
        c.K[0][0, 2],
        40,
        28,
    )
    assert meta["applied_transform"] == np.eye(4)[:3].tolist()
    for frame, fname in zip(frames, fnames, strict=True):
        assert fname.resolve() == (tmp / "scene" / "images" / fname.name).resolve()
        i = c.names.index(fname.name)
        c2w = np.asarray(frame["transform_matrix"])
        back = np.linalg.inv(c2w @ np.diag([1.0, -1.0, -1.0, 1.0]))[:3]
        np.testing.assert_allclose(back, c.cam_from_world[i], atol=1e-12)
    ply = PlyData.read(str(data / meta["ply_file_path"]))["vertex"]
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], axis=1)
    np.testing.assert_allclose(xyz, info.points3d, rtol=1e-6, atol=1e-6)
    assert result.metadata["notes"] == []


def test_normals_are_unit_everywhere_and_pair_with_their_images(colmap):
    tmp, info, cache, _ = colmap
    data = tmp / "ns"
    _, _, fnames = ns_frames(data)
    normals = natsorted(str(p) for p in (data / "normals_from_pretrain").glob("*.png"))
    prior = priorbake.open_cache(cache).prior("vggt")
    assert [Path(n).stem for n in normals] == [f.stem for f in fnames]
    for path, fname in zip(normals, fnames, strict=True):
        view = prior[prior.names.index(fname.name)]
        n = dn_normal(Path(path))
        norm = np.linalg.norm(n, axis=-1)
        assert np.abs(norm - 1).max() < 0.02  # every pixel a unit normal: no grey 128
        valid = np.isfinite(view.normal).all(axis=-1)
        assert (~valid).sum() > 0
        np.testing.assert_allclose(n[valid], view.normal[valid], atol=1 / 127.5 + 1e-6)
        mask = cv2.imread(str(data / "normal_masks" / Path(path).name), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(mask == 255, valid)


def test_blender_names_are_linked_so_both_orders_agree(blender):
    tmp, info, cache, result = blender
    data = tmp / "ns"
    assert [Path(n).stem for n in info.names] == ["r_0", "r_5", "r_10"]
    _, frames, fnames = ns_frames(data)
    normals = natsorted(str(p) for p in (data / "normals_from_pretrain").glob("*.png"))
    assert [f.stem for f in fnames] == ["r_00", "r_05", "r_10"]
    assert [Path(n).stem for n in normals] == [f.stem for f in fnames]
    prior = priorbake.open_cache(cache).prior("vggt")
    for fname, frame, original in zip(fnames, frames, ["r_0", "r_5", "r_10"], strict=True):
        assert fname.resolve() == (tmp / "scene" / "train" / f"{original}.png").resolve()
        view = prior[f"train/{original}.png"]
        depth = np.load(data / frame["depth_file_path"]) * 1e-3
        valid = np.isfinite(view.depth)
        np.testing.assert_allclose(depth[valid], view.depth[valid], rtol=1e-6)
    assert any("linked them as images_ordered/" in n for n in result.metadata["notes"])


def test_blender_copies_the_split_transforms_and_fuses_prior_points(blender):
    tmp, info, cache, result = blender
    meta = json.loads((tmp / "ns" / "transforms.json").read_text())
    original = json.loads((tmp / "scene" / "transforms_train.json").read_text())
    assert meta["camera_angle_x"] == original["camera_angle_x"]
    for frame, orig in zip(meta["frames"], original["frames"], strict=True):
        assert frame["transform_matrix"] == orig["transform_matrix"]
    ply = PlyData.read(str(tmp / "ns" / "sparse_pc.ply"))["vertex"]
    n_points = len(ply["x"])
    assert n_points > 0
    assert (
        f"sparse_pc.ply: the scene has no sparse points, so it holds the prior's {n_points} "
        "confident points (confidence >= 0.5)" in result.metadata["notes"]
    )


def test_min_confidence_writes_depth_zero(colmap, tmp_path):
    _, _, cache, _ = colmap
    export_cache(cache, "vggt", "nerfstudio", tmp_path / "ns", min_confidence=0.6)
    view = priorbake.open_cache(cache).prior("vggt")[0]
    depth = np.load(tmp_path / "ns" / "depths" / "0000.npy")
    keep = np.isfinite(view.depth) & (np.nan_to_num(view.confidence) >= 0.6)
    np.testing.assert_allclose(depth[keep] * 1e-3, view.depth[keep], rtol=1e-6)
    assert (depth[~keep] == 0).all()
    conf = np.load(tmp_path / "ns" / "confidences" / "0000.npy")
    np.testing.assert_array_equal(conf[keep], view.confidence[keep])


def test_stray_normal_files_are_refused(colmap, tmp_path):
    _, _, cache, _ = colmap
    stray = tmp_path / "ns" / "normals_from_pretrain" / "old_frame.png"
    stray.parent.mkdir(parents=True)
    cv2.imwrite(str(stray), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(InputError) as err:
        export_cache(cache, "vggt", "nerfstudio", tmp_path / "ns")
    assert str(err.value) == (
        f"{stray.parent}: holds 1 other PNGs (e.g. old_frame.png) that dn-splatter would pair with the "
        "images by position; remove them or export to another --out"
    )


def test_ordered_stems():
    assert ordered_stems([Path("a/0001.png"), Path("a/0000.png")]) == ["0001", "0000"]
    assert ordered_stems([Path("t/r_0.png"), Path("t/r_10.png"), Path("t/r_2.png")]) is None
    assert ordered_stems([Path("x/a.png"), Path("y/a.png")]) is None


def test_a_bake_at_a_smaller_scale_goes_out_at_the_image_size(tmp_path):
    """Cameras and maps at the image's size: dn-splatter does not resize normal maps."""
    info = write_scene(tmp_path / "s", "colmap", size=(24, 16), n_views=2)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info)
    for name in info.names:  # the images are now twice the stored maps' size
        path = tmp_path / "s" / "images" / name
        cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (48, 32)))
    export_cache(cache, "vggt", "nerfstudio", tmp_path / "ns")
    meta = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    K = priorbake.open_cache(cache).K[0]
    assert (meta["w"], meta["h"]) == (48, 32)
    assert (meta["fl_x"], meta["cx"], meta["fl_y"], meta["cy"]) == (
        2 * K[0, 0],
        2 * K[0, 2],
        2 * K[1, 1],
        2 * K[1, 2],
    )
    normal = Image.open(tmp_path / "ns" / "normals_from_pretrain" / "0000.png")
    assert normal.size == (48, 32)
    assert np.load(tmp_path / "ns" / "depths" / "0000.npy").shape == (32, 48)
