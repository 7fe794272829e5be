"""Plane sweep never crashes OpenCV and gives the same bits whatever its thread count.

The crash (issue 10, item 9) is a segfault inside cv2.warpPerspective with a
homography whose horizon crosses the image; a segfault would kill pytest, so
those cases run in a child interpreter and the test reads its exit code.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from priorbake.geometry.resample import sample_bilinear
from priorbake.models.planesweep.cost import _Warper
from priorbake.models.planesweep.model import PlaneSweepModel
from priorbake.scene import load_image, load_scene
from tests.support.paths import REPO
from tests.support.scenes import write_blender_scene

#: The homography of issue 10, item 9 (output pixels to source pixels).
ISSUE_H = np.array(
    [[-0.2156, -0.3922, 12.0475], [0.3286, 0.8357, -11.2917], [-0.01106, 0.005528, 1.3799]]
)


def _child(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )


def test_issue_homography_is_resampled_exactly_without_warp_perspective():
    rng = np.random.default_rng(0)
    src = rng.random((32, 40), dtype=np.float32)
    out = np.empty((32, 40), np.float32)
    _Warper((40, 32), (40, 32)).homography(src, ISSUE_H, out)
    ys, xs = np.mgrid[0:32, 0:40]
    p = ISSUE_H @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    # sample_bilinear uses COLMAP pixel coordinates (centres at +0.5)
    ref = sample_bilinear(src, np.stack([p[0] / p[2], p[1] / p[2]], axis=1) + 0.5).reshape(32, 40)
    inside = np.isfinite(ref)
    inside &= (p[0] / p[2] >= 0).reshape(32, 40) & (p[0] / p[2] <= 39).reshape(32, 40)
    inside &= (p[1] / p[2] >= 0).reshape(32, 40) & (p[1] / p[2] <= 31).reshape(32, 40)
    assert inside.sum() > 100
    np.testing.assert_allclose(out[inside], ref[inside], atol=2e-3)
    # the inverse homography crosses the line at infinity over the image: no
    # crash, and the points behind the camera sample nothing
    inv = np.linalg.inv(ISSUE_H)
    w = inv[2, 0] * xs + inv[2, 1] * ys + inv[2, 2]
    assert (w < 0).any() and (w > 0).any()
    _Warper((40, 32), (40, 32)).homography(src, inv, out)
    assert np.isfinite(out).all() and (out[w <= 0] == 0).all()


def test_the_sweep_survives_the_issue_case_and_cameras_90_degrees_apart(tmp_path):
    info = write_blender_scene(tmp_path / "ring4", n_views=4, size=(40, 32))
    centres = info.camera_centers()
    a, b = centres[0, :2], centres[1, :2]
    angle = np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
    assert angle == pytest.approx(90.0, abs=1e-6)
    proc = _child(
        f"""
        import numpy as np
        from priorbake.models.planesweep.cost import _Warper
        from priorbake.models.planesweep.model import PlaneSweepModel
        from priorbake.scene import load_image, load_scene
        H = np.array({ISSUE_H.tolist()})
        out = np.empty((32, 40), np.float32)
        for M in (H, np.linalg.inv(H)):
            _Warper((40, 32), (40, 32)).homography(np.zeros((32, 40), np.float32), M, out)
        scene = load_scene({str(info.root)!r})
        model = PlaneSweepModel(num_planes=16, neighbours=3)
        for batch in model.plan(scene):
            images = {{j: load_image(scene.views[j]) for j in batch.run}}
            model.run(scene, batch, images)
        print("swept", len(scene.views))
        """
    )
    assert proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr[-2000:]}"
    assert proc.stdout.strip() == "swept 4"


@pytest.mark.parametrize("coarse_to_fine", [True, False])
def test_output_is_bit_identical_for_one_and_two_opencv_threads(tmp_path, coarse_to_fine):
    info = write_blender_scene(tmp_path / "ring", n_views=6, size=(61, 47))
    scene = load_scene(str(info.root))
    model = PlaneSweepModel(num_planes=24, neighbours=3, coarse_to_fine=coarse_to_fine)
    batch = model.plan(scene)[0]
    images = {j: load_image(scene.views[j]) for j in batch.run}
    threads = cv2.getNumThreads()
    maps = []
    try:
        for n in (1, 2, 1, 2):
            cv2.setNumThreads(n)
            pred = model.run(scene, batch, images).predictions[0]
            maps.append((pred.depth_model, pred.confidence_raw))
    finally:
        cv2.setNumThreads(threads)
    assert np.isfinite(maps[0][0]).mean() > 0.1
    for depth, conf in maps[1:]:
        np.testing.assert_array_equal(depth, maps[0][0])
        np.testing.assert_array_equal(conf, maps[0][1])
