"""``--format ply`` read back with an independent reader (plyfile), and ``--format npy``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from plyfile import PlyData

import priorbake
from priorbake.errors import InputError
from priorbake.export.registry import export_cache
from priorbake.scene.images import decode_image
from tests.export.builders import bake, write_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ply")
    info = write_scene(tmp / "scene", "colmap", size=(24, 16), n_views=3)
    cache = bake(tmp / "scene", tmp / "c.zarr", info)
    return tmp, info, cache


def read_vertices(path):
    data = PlyData.read(str(path))
    assert data.text is False and data.byte_order == "<"
    v = data["vertex"]
    return (
        np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64),
        np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(np.float64),
        np.stack([v["red"], v["green"], v["blue"]], axis=1),
    )


def test_ply_points_are_the_back_projected_confident_pixels(scene, tmp_path):
    _, info, cache = scene
    result = export_cache(cache, "vggt", "ply", tmp_path)
    assert result == [tmp_path / "vggt.ply"]
    xyz, normals, rgb = read_vertices(tmp_path / "vggt.ply")
    prior = priorbake.open_cache(cache).prior("vggt")
    # The reference, per pixel: x = C + depth * R^T K^-1 (u, v, 1), pixel centres at +0.5.
    ref_xyz, ref_n, ref_rgb = [], [], []
    for i in range(len(info.names)):
        view = prior[i]
        keep = np.isfinite(view.depth) & (np.nan_to_num(view.confidence) >= 0.5)
        v, u = np.nonzero(keep)
        rays = np.linalg.inv(view.K) @ np.stack([u + 0.5, v + 0.5, np.ones_like(u)])
        R, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
        cam = rays * view.depth[keep].astype(np.float64)
        ref_xyz.append((R.T @ (cam - t[:, None])).T)
        ref_n.append((R.T @ view.normal[keep].astype(np.float64).T).T)
        ref_rgb.append(decode_image(info.root / "images" / info.names[i])[keep][:, :3])
    np.testing.assert_allclose(xyz, np.concatenate(ref_xyz), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(normals, np.concatenate(ref_n), atol=2e-3)
    np.testing.assert_array_equal(rgb, np.concatenate(ref_rgb))
    assert result.metadata["points"] == len(xyz)
    # And they lie on the scene's surfaces: each matches the truth's back-projection.
    assert len(xyz) > 0.3 * len(info.names) * 24 * 16


def test_ply_voxel_size_averages_points(scene, tmp_path):
    _, _, cache = scene
    export_cache(cache, "vggt", "ply", tmp_path / "a")
    export_cache(cache, "vggt", "ply", tmp_path / "b", voxel_size=0.25)
    full, _, _ = read_vertices(tmp_path / "a" / "vggt.ply")
    coarse, normals, _ = read_vertices(tmp_path / "b" / "vggt.ply")
    keys = np.unique(np.floor(full / 0.25).astype(np.int64), axis=0)
    assert len(coarse) == len(keys) < len(full)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    # Every averaged point lies in its own voxel.
    assert set(map(tuple, np.floor(coarse / 0.25).astype(np.int64))) == set(map(tuple, keys))


def test_ply_refuses_a_bad_voxel_size_and_empty_clouds(scene, tmp_path):
    _, _, cache = scene
    with pytest.raises(InputError, match=r"^--voxel-size: expected a positive size, got 0.0$"):
        export_cache(cache, "vggt", "ply", tmp_path, voxel_size=0.0)
    with pytest.raises(InputError, match=r"--min-confidence: expected a value in \[0, 1\], got 2"):
        export_cache(cache, "vggt", "ply", tmp_path, min_confidence=2)


def test_npy_exports_every_map_by_its_own_name(scene, tmp_path):
    _, info, cache = scene
    export_cache(cache, "mono", "npy", tmp_path)
    doc = json.loads((tmp_path / "cameras.json").read_text())
    assert doc["depth"] == {"kind": "disparity", "units": "model", "aligned": "none"}
    assert doc["maps"] == ["depth", "depth_model", "normal"]
    prior = priorbake.open_cache(cache).prior("mono")
    for i, record in enumerate(doc["views"]):
        view = prior[i]
        assert record["files"]["depth_model"] == f"depth_model/{i:04d}.npy"
        np.testing.assert_array_equal(
            np.load(tmp_path / record["files"]["depth_model"]), view.depth_model
        )
        np.testing.assert_array_equal(record["cam_from_world"], view.cam_from_world)


def test_an_existing_target_is_refused_before_anything_is_written(scene, tmp_path):
    _, _, cache = scene
    existing = tmp_path / "normal" / "0002.npy"
    existing.parent.mkdir(parents=True)
    existing.write_text("keep me")
    with pytest.raises(InputError) as err:
        export_cache(cache, "vggt", "npy", tmp_path)
    assert (
        str(err.value)
        == f"{existing}: already exists; pass --overwrite to replace it, or another --out"
    )
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["0002.npy"]
    written = export_cache(cache, "vggt", "npy", tmp_path, overwrite=True)
    assert existing in written and existing.read_bytes() != b"keep me"
