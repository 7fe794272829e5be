"""Plane sweep on real 360-degree views (lego_mini, optional data): coverage that is consistent.

The target of issue 11: at least 25 % of the foreground (alpha > 0) confident,
and the confident depth consistent across views (the point lands within 1 %
of a nearest neighbour's depth there). bench/bench_planesweep_real.py prints
the same figures.
"""

from __future__ import annotations

import numpy as np

import priorbake
from priorbake.bake.pipeline import bake, scale_scene
from priorbake.derive.reprojection import warp_depth
from priorbake.geometry.cameras import view_neighbours
from priorbake.models.planesweep.model import PlaneSweepModel
from priorbake.scene import load_image, load_scene
from tests.support.paths import require_test_data


def test_lego_foreground_is_a_quarter_confident_and_consistent(tmp_path):
    scene = load_scene(str(require_test_data("lego_mini")))
    summary = bake(scene, PlaneSweepModel(), tmp_path / "lego.zarr", scale=0.5)
    assert summary.written == 17 and not summary.failed
    prior = priorbake.open_cache(tmp_path / "lego.zarr").prior("planesweep")
    scaled = scale_scene(scene, 0.5)
    nbrs = view_neighbours(np.stack([v.cam_from_world for v in scaled.views]), 2)
    foreground = confident = consistent = 0
    for i, view in enumerate(scaled.views):
        alpha = load_image(scene.views[i]).mask
        mask = alpha[::2, ::2] | alpha[1::2, 1::2]  # 800 -> 400
        got = prior[i]
        conf = np.nan_to_num(got.confidence) > 0.5
        assert not (conf & ~mask).any()  # confidence is 0 off the object
        agree = np.zeros(mask.shape, bool)
        for j in nbrs[i]:
            other = scaled.views[int(j)]
            z, there = warp_depth(
                got.depth,
                view.K,
                view.cam_from_world,
                prior[int(j)].depth,
                other.K,
                other.cam_from_world,
            )
            with np.errstate(invalid="ignore"):
                agree |= np.abs(there - z) < 0.01 * z
        foreground += int(mask.sum())
        confident += int((conf & mask).sum())
        consistent += int((conf & mask & agree).sum())
    assert confident / foreground >= 0.25, (
        f"{confident / foreground:.1%} of the foreground confident"
    )
    assert consistent / confident >= 0.85, f"{consistent / confident:.1%} of it consistent"
