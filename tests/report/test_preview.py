"""Previews: colour keys with the values they stand for, a normal legend, labels on dark bands."""

from __future__ import annotations

import cv2
import numpy as np

import priorbake
from priorbake.report.preview import (
    colorize_confidence,
    colorize_depth,
    colorize_normal,
    contact_sheet,
    normal_legend,
    write_preview,
)
from tests.export.builders import bake, write_scene


def test_depth_key_values_are_the_far_and_near_ends():
    depth = np.linspace(1.0, 10.0, 200).reshape(10, 20)
    depth[0, :5] = np.nan
    col = colorize_depth(depth)
    inv = 1 / depth[np.isfinite(depth)]
    lo, hi = np.percentile(inv, [2, 98])
    assert np.isclose(col.lo, 1 / hi) and np.isclose(col.hi, 1 / lo)  # far, near
    assert np.isclose(col.valid, 195 / 200)
    assert (col.image[0, :5] == 0).all()
    # The nearest pixel is the warm end of turbo, the farthest the cold end.
    turbo = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_TURBO)[0]
    np.testing.assert_array_equal(col.image[0, 5], turbo[1])
    np.testing.assert_array_equal(col.image[-1, -1], turbo[0])


def test_disparity_is_coloured_as_it_is():
    disparity = np.linspace(0.1, 1.0, 100).reshape(10, 10)
    col = colorize_depth(disparity, disparity=True)
    assert np.isclose(col.lo, np.percentile(disparity, 2)) and np.isclose(
        col.hi, np.percentile(disparity, 98)
    )


def test_confidence_key_is_the_view_range():
    conf = np.array([[0.2, 0.5], [np.nan, 0.9]])
    col = colorize_confidence(conf)
    assert (col.lo, col.hi, col.valid) == (0.2, 0.9, 0.75)


def test_normal_legend_shows_the_colours_of_the_map():
    disc = normal_legend(41)
    centre = colorize_normal(np.array([[[0.0, 0.0, -1.0]]])).image[0, 0]
    np.testing.assert_array_equal(disc[20, 20], centre)
    np.testing.assert_array_equal(centre, [0, 128, 128])  # BGR of RGB (128, 128, 0)
    right = disc[20, 40].astype(int)
    assert right[2] > 240  # +x (right edge) is red


def test_contact_sheet_has_dark_bands_above_and_below_each_tile(tmp_path):
    info = write_scene(tmp_path / "s", "colmap", size=(48, 32), n_views=2)
    cache = priorbake.open_cache(bake(tmp_path / "s", tmp_path / "c.zarr", info))
    sheet = contact_sheet(cache, ["vggt"], views=2, tile_width=240)
    tile_h = round(32 * 240 / 48)
    row_h = 22 + tile_h + 44
    assert sheet.shape == (2 * row_h + 2, 4 * 240, 3)
    for band in (sheet[:22], sheet[22 + tile_h : row_h]):
        dark = (band == 32).all(axis=-1).mean()
        text = (band > 150).any(axis=-1).mean()
        assert dark > 0.5 and text > 0.005  # dark, with light text on it
    path = write_preview(cache, tmp_path / "p.png", views=1)
    assert cv2.imread(str(path)).shape[1] == 4 * 240
