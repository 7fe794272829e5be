"""Provenance: digests of each image's bytes, of the poses and of the sparse model."""

from __future__ import annotations

import hashlib
from dataclasses import replace

import cv2
import numpy as np
import pytest

import priorbake
from priorbake.bake.pipeline import bake
from priorbake.bake.provenance import image_digests, scene_digests
from priorbake.errors import InputError
from priorbake.models.registry import load_model
from priorbake.report.inspection import inspect_cache
from priorbake.scene import load_scene
from tests.bake.test_pipeline import colmap_scene  # noqa: F401  (fixture)

NAME = "depth-anything-v2"


def test_image_digests_hash_the_file_bytes(colmap_scene):  # noqa: F811
    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    digests = image_digests(scene)
    for i, view in enumerate(scene.views):
        assert digests[i].tobytes() == hashlib.sha256(view.image_path.read_bytes()).digest()


def test_an_image_changed_in_place_is_baked_again_and_the_others_kept(colmap_scene):  # noqa: F811
    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    path = tmp / "cache" / "s.zarr"
    bake(scene, load_model(NAME, weights=weights), path)
    before = priorbake.open_cache(path).prior(NAME)
    old = [before[i].depth_model for i in range(5)]
    image = scene.views[3].image_path
    pixels = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(image), np.ascontiguousarray(pixels[:, ::-1]))  # same size, other content
    summary = bake(scene, load_model(NAME, weights=weights), path)
    assert summary.written == 1 and summary.skipped == 4
    assert summary.notes == [
        "baking 1 views again whose images changed since they were baked: " + scene.views[3].name
    ]
    after = priorbake.open_cache(path).prior(NAME)
    np.testing.assert_allclose(after[3].depth_model, old[3][:, ::-1], rtol=1e-5)
    for i in (0, 1, 2, 4):
        np.testing.assert_array_equal(after[i].depth_model, old[i])
    assert after.attrs["status"] == "complete"


@pytest.mark.parametrize("what", ["poses", "sparse"])
def test_changed_poses_or_sparse_points_are_refused_naming_them(colmap_scene, what):  # noqa: F811
    info, weights, tmp = colmap_scene
    scene = load_scene("dtu/scan1", tmp / "data")
    path = tmp / "cache" / "s.zarr"
    bake(scene, load_model(NAME, weights=weights), path, name="a")
    if what == "poses":  # the model scaled x2: every camera centre moves
        views = [
            replace(
                v, cam_from_world=np.hstack([v.cam_from_world[:, :3], 2 * v.cam_from_world[:, 3:]])
            )
            for v in scene.views
        ]
        other = replace(scene, views=views)
        reason = "the camera poses changed since it was written"
    else:
        other = replace(scene, points3d=scene.points3d * 1.01)
        reason = "the sparse model changed since it was written"
    with pytest.raises(InputError) as err:
        bake(other, load_model(NAME, weights=weights), path, name="a")
    assert str(err.value) == (
        f"{path}: {reason}; --force would drop its priors a; or pass another --cache-dir"
    )
    report = inspect_cache(path)
    assert report["scene"]["poses_digest"] == scene_digests(scene)["poses_digest"]
    assert report["scene"]["sparse_digest"] == scene_digests(scene)["sparse_digest"]
