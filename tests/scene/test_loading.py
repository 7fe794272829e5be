"""priorbake.scene.loading: the Scene every loader builds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from priorbake.errors import InputError
from priorbake.scene.loading import build_scene, find_mask, image_view, natural_key


def _view(tmp_path: Path, name: str, mask_dir: Path | None = None):
    path = tmp_path / name
    assert cv2.imwrite(str(path), np.zeros((3, 4, 3), np.uint8))
    return image_view(name, path, (4, 3), np.eye(3), np.eye(3, 4), mask_dir=mask_dir)


def test_views_come_in_natural_order_with_resolved_paths(tmp_path):
    views = [_view(tmp_path, n) for n in ("r_10.png", "r_2.png", "r_1.png")]
    scene = build_scene(
        views, scene_id="d/s", layout="blender", root=tmp_path, image_dir=tmp_path, source=tmp_path
    )
    assert [v.name for v in scene.views] == ["r_1.png", "r_2.png", "r_10.png"]
    assert scene.views[0].image_path == (tmp_path / "r_1.png").resolve()
    assert natural_key("r_2") < natural_key("r_10")


def test_a_repeated_image_names_the_source(tmp_path):
    views = [_view(tmp_path, "a.png"), _view(tmp_path, "a.png")]
    source = tmp_path / "transforms_train.json"
    with pytest.raises(InputError) as err:
        build_scene(
            views,
            scene_id="d/s",
            layout="blender",
            root=tmp_path,
            image_dir=tmp_path,
            source=source,
            entries="frames",
        )
    assert str(err.value) == (
        f"{source}: the same image appears in several frames; remove the duplicates"
    )


def test_masks_are_found_by_name_or_number(tmp_path):
    mask_dir = tmp_path / "mask"
    mask_dir.mkdir()
    (mask_dir / "007.png").write_bytes(b"")
    assert find_mask(mask_dir, "000007.jpg") == mask_dir / "007.png"
    assert _view(tmp_path, "000007.jpg", mask_dir).mask_path == mask_dir / "007.png"
    assert find_mask(mask_dir, "other.png") is None


def test_options_a_layout_would_ignore_are_refused(tmp_path):
    """`run --split test` on a COLMAP scene baked its only split as if it were train, and
    `--undistort` on a Blender scene did nothing, both with exit 0."""
    from priorbake.scene import load_scene
    from tests.support.scenes import write_blender_scene, write_colmap_scene

    colmap = tmp_path / "colmap"
    write_colmap_scene(colmap, n_views=2, size=(32, 24))
    blender = tmp_path / "lego"
    write_blender_scene(blender, n_views=2, size=(32, 24))
    assert len(load_scene(colmap, split="train").views) == 2  # its one split, by the default name
    with pytest.raises(InputError) as caught:
        load_scene(colmap, split="test")
    assert (
        str(caught.value)
        == f"--split test: applies to Blender scenes, and {colmap} is colmap; drop it"
    )
    with pytest.raises(InputError) as caught:
        load_scene(blender, undistort=True)
    assert str(caught.value) == (
        f"--undistort applies to COLMAP scenes, and {blender} is blender (its cameras have no "
        "distortion); drop it"
    )
