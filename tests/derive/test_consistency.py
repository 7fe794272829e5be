"""Consistency confidence on analytic scenes: planes seen by several posed cameras."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import priorbake
from priorbake.cache.writer import CacheWriter
from priorbake.derive.consistency import (
    _LRU,
    compute_consistency,
    derived_prior_name,
    iter_consistency,
)
from priorbake.derive.reprojection import (
    consistency_confidence,
    consistency_score,
    project_depth,
    warp_depth,
)
from priorbake.errors import InputError, ShapeError
from priorbake.geometry.cameras import look_at as geometry_look_at
from priorbake.geometry.cameras import view_neighbours
from priorbake.scene.types import Scene, View

W, H, F = 64, 48, 60.0
K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])


def look_at(centre, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """These tests' cameras keep world +y up in the image."""
    return geometry_look_at(centre, target, up=(0.0, 1.0, 0.0))


def rays_world(cam_from_world):
    R = cam_from_world[:, :3]
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays_cam = np.stack([(j - K[0, 2]) / F, (i - K[1, 2]) / F, np.ones_like(j)], axis=-1)
    return rays_cam @ R  # R^T r per pixel; z-depth d gives X = C + d * (R^T r)


def plane_depth(cam_from_world, normal, offset, bounds=None):
    """z-depth of the plane n . X = offset (optionally a patch |X|, |Y| < bounds); NaN where missed."""
    centre = -cam_from_world[:, :3].T @ cam_from_world[:, 3]
    rays = rays_world(cam_from_world)
    normal = np.asarray(normal, float)
    d = (offset - normal @ centre) / (rays @ normal)
    if bounds is not None:
        points = centre + d[..., None] * rays
        d = np.where(
            (np.abs(points[..., 0]) < bounds) & (np.abs(points[..., 1]) < bounds), d, np.nan
        )
    return np.where(d > 0, d, np.nan)


def scene_depth(cam_from_world):
    """A ground plane z = 0 and a square plate at z = 0.8 (|x|, |y| < 0.35) that occludes it."""
    ground = plane_depth(cam_from_world, (0, 0, 1), 0.0)
    plate = plane_depth(cam_from_world, (0, 0, 1), 0.8, bounds=0.35)
    return np.fmin(ground, plate).astype(np.float32)


def ring_cameras(n=6, radius=1.6, height=3.0):
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([look_at((radius * np.cos(a), radius * np.sin(a), height)) for a in angles])


def plane_normals(cam_from_world, depth):
    n_cam = cam_from_world[:, :3] @ np.array([0.0, 0.0, 1.0])
    n_cam = -n_cam if n_cam[2] > 0 else n_cam  # facing the camera
    out = np.broadcast_to(n_cam.astype(np.float32), depth.shape + (3,)).copy()
    out[np.isnan(depth)] = np.nan
    return out


# -- the warp -------------------------------------------------------------------


def test_project_depth_fronto_parallel_translation_is_pixel_exact():
    depth = np.full((H, W), 2.0, np.float32)
    ref = np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)
    nbr = np.concatenate([np.eye(3), np.array([[-0.2], [0.0], [0.0]])], axis=1)  # centre at x = 0.2
    xy, z = project_depth(depth, K, ref, K, nbr)
    shift = F * 0.2 / 2.0  # 6 pixels
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    np.testing.assert_allclose(xy[..., 0], j - shift, atol=2e-4)
    np.testing.assert_allclose(xy[..., 1], i, atol=2e-4)
    np.testing.assert_allclose(z, 2.0, rtol=1e-6)
    assert xy.dtype == np.float32 and xy.shape == (H, W, 2)


@pytest.mark.parametrize("interpolation", ["linear", "nearest"])
def test_warp_depth_gathers_the_shifted_neighbour_pixel(interpolation):
    depth = np.full((H, W), 2.0, np.float32)
    ref = np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)
    nbr = np.concatenate([np.eye(3), np.array([[-0.2], [0.0], [0.0]])], axis=1)
    # Any neighbour map works for the gather: a ramp tells pixels apart.
    nbr_depth = (1.0 + 0.01 * np.arange(W)[None, :] + 0.1 * np.arange(H)[:, None]).astype(
        np.float32
    )
    z, sampled = warp_depth(depth, K, ref, nbr_depth, K, nbr, interpolation=interpolation)
    np.testing.assert_allclose(z, 2.0, rtol=1e-6)
    np.testing.assert_array_equal(sampled[:, 6:], nbr_depth[:, : W - 6])
    # Column 5 lands on the centre of the neighbour's column -1, half a pixel past
    # its edge: bilinear sampling keeps the edge value there, nearest does not.
    assert np.isnan(sampled[:, :5]).all()
    if interpolation == "linear":
        np.testing.assert_array_equal(sampled[:, 5], nbr_depth[:, 0])
    else:
        assert np.isnan(sampled[:, 5]).all()
    nbr_depth[10, 20] = np.nan
    _, sampled = warp_depth(depth, K, ref, nbr_depth, K, nbr, interpolation=interpolation)
    assert np.isnan(sampled[10, 26])


def test_warp_depth_checks_shapes():
    with pytest.raises(ShapeError, match=r"ref_depth: expected shape \(H, W\), got \(48, 64, 1\)"):
        warp_depth(
            np.ones((H, W, 1), np.float32),
            K,
            look_at((0, 0, 3)),
            np.ones((H, W), np.float32),
            K,
            look_at((0, 0, 3)),
        )
    with pytest.raises(
        ShapeError, match=r"neighbour cam_from_world: expected shape \(3, 4\), got \(4, 4\)"
    ):
        warp_depth(
            np.ones((H, W), np.float32),
            K,
            look_at((0, 0, 3)),
            np.ones((H, W), np.float32),
            K,
            np.eye(4),
        )
    with pytest.raises(InputError, match="interpolation"):
        warp_depth(
            np.ones((H, W), np.float32),
            K,
            look_at((0, 0, 3)),
            np.ones((H, W), np.float32),
            K,
            look_at((0, 0, 3)),
            interpolation="cubic",
        )


# -- the score ------------------------------------------------------------------


@pytest.fixture(scope="module")
def ring():
    cams = ring_cameras()
    depths = [scene_depth(c) for c in cams]
    Ks = np.repeat(K[None], len(cams), axis=0)
    return cams, depths, Ks, view_neighbours(cams, 4)


def test_correct_prior_scores_high_and_a_corrupted_square_low(ring):
    cams, depths, Ks, nbrs = ring
    corrupted = [d.copy() for d in depths]
    square = (slice(8, 24), slice(8, 24))
    corrupted[0][square] *= 1.2
    conf, raw = consistency_confidence(0, corrupted, Ks, cams, nbrs)
    valid = np.isfinite(depths[0])
    outside = valid.copy()
    outside[4:28, 4:28] = False  # leave out the square's edge band (bilinear taps)
    assert conf.dtype == np.float32 and conf.shape == (H, W)
    assert 0.0 <= conf.min() and conf.max() <= 1.0
    assert raw[square].mean() < 0.02 and conf[square].mean() < 0.02
    assert np.median(raw[outside]) > 0.99 and raw[outside].mean() > 0.9
    assert np.median(conf[outside]) > 0.99
    # The views that see the square lose at most that one neighbour's share: their
    # points float in front of the pushed-back surface (a disagreement they cannot
    # blame on either view), so the corrupted view is the one that scores ~0.
    _, raw_clean = consistency_confidence(0, depths, Ks, cams, nbrs)
    assert raw_clean[square].mean() > 0.95
    for v in nbrs[0]:
        _, raw_v = consistency_confidence(int(v), corrupted, Ks, cams, nbrs)
        _, raw_v_clean = consistency_confidence(int(v), depths, Ks, cams, nbrs)
        assert np.nanmean(raw_v_clean) - np.nanmean(raw_v) < 0.1


def test_corruption_toward_the_camera_is_a_disagreement(ring):
    cams, depths, Ks, nbrs = ring
    corrupted = [d.copy() for d in depths]
    corrupted[1][8:24, 30:46] *= 0.8
    _, raw = consistency_confidence(1, corrupted, Ks, cams, nbrs)
    assert raw[8:24, 30:46].mean() < 0.02
    # For the other views the pulled-in surface is an occluder in front: no
    # evidence, so they lose almost nothing.
    for v in nbrs[1]:
        _, raw_v = consistency_confidence(int(v), corrupted, Ks, cams, nbrs)
        _, raw_v_clean = consistency_confidence(int(v), depths, Ks, cams, nbrs)
        assert np.nanmean(raw_v_clean) - np.nanmean(raw_v) < 0.02


def test_occluded_pixels_are_not_counted_as_disagreement(ring):
    cams, depths, Ks, nbrs = ring
    nb = nbrs[0]
    aware = consistency_score(depths[0], K, cams[0], [depths[n] for n in nb], Ks[nb], cams[nb])
    naive = consistency_score(
        depths[0], K, cams[0], [depths[n] for n in nb], Ks[nb], cams[nb], occlusion=1e9
    )
    # Ground pixels beside the plate are hidden by it in some neighbours.
    hidden = np.isfinite(naive) & (naive < 0.9)
    assert hidden.sum() > 30
    assert np.median(aware[hidden]) > 0.99
    assert np.isnan(aware[np.isnan(depths[0])]).all()


def test_normal_agreement_flags_wrong_normals(ring):
    cams, depths, Ks, nbrs = ring
    normals = [plane_normals(c, d) for c, d in zip(cams, depths, strict=True)]
    conf, raw = consistency_confidence(2, depths, Ks, cams, nbrs, normals=normals)
    tilt = np.array(
        [[1, 0, 0], [0, np.cos(0.5), -np.sin(0.5)], [0, np.sin(0.5), np.cos(0.5)]], np.float32
    )
    bad = [n.copy() for n in normals]
    bad[2][30:44, 10:30] = bad[2][30:44, 10:30] @ tilt.T  # ~29 degrees off
    _, raw_bad = consistency_confidence(2, depths, Ks, cams, nbrs, normals=bad)
    assert np.median(raw[np.isfinite(raw)]) > 0.99
    assert raw_bad[31:43, 11:29].mean() < 0.01
    assert raw_bad[:20, 40:].mean() > 0.9


def test_score_checks_inputs(ring):
    cams, depths, Ks, _ = ring
    with pytest.raises(
        ShapeError, match="expected 2 K and cam_from_world matrices for 2 depth maps, got 1 and 1"
    ):
        consistency_score(depths[0], K, cams[0], depths[1:3], Ks[1:2], cams[1:2])
    with pytest.raises(InputError, match="tau: expected a positive"):
        consistency_score(depths[0], K, cams[0], depths[1:2], Ks[1:2], cams[1:2], tau=0)
    with pytest.raises(ShapeError, match=r"ref_normal: expected shape \(48, 64, 3\)"):
        consistency_score(
            depths[0],
            K,
            cams[0],
            depths[1:2],
            Ks[1:2],
            cams[1:2],
            ref_normal=np.zeros((H, W)),
            nbr_normals=[np.zeros((H, W, 3))],
        )


def test_lru_holds_at_most_its_capacity():
    loads = []
    lru = _LRU(lambda i: loads.append(i) or np.full(2, i), capacity=3)
    for i in [0, 1, 2, 0, 3, 4, 0, 1]:
        assert lru[i][0] == i
        assert len(lru) <= 3
    assert loads == [0, 1, 2, 3, 4, 1]


# -- the cache driver -----------------------------------------------------------

PRIOR_ATTRS = {
    "model": "test-mono",
    "kind": "monocular",
    "weights": None,
    "runtime": {},
    "preprocess": {},
    "options": {},
    "outputs": {"depth": "relative"},
    "depth": {"kind": "relative", "units": "scene", "aligned": "sparse"},
    "normal": {"frame": "opencv_camera", "source": "depth"},
    "confidence": {"normalization": "none"},
}


def make_cache(tmp_path: Path, cams, depths, *, corrupt=None, with_confidence=False) -> Path:
    views = [
        View(
            name=f"{i:04d}.png",
            image_path=tmp_path / f"{i:04d}.png",
            size=(W, H),
            K=K,
            cam_from_world=c,
        )
        for i, c in enumerate(cams)
    ]
    scene = Scene(id="tests/ring", layout="colmap", root=tmp_path, image_dir=tmp_path, views=views)
    path = tmp_path / "ring.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("mono", PRIOR_ATTRS, has_confidence=False)
        vg_attrs = {
            **PRIOR_ATTRS,
            "model": "test-vggt",
            "kind": "multiview",
            "confidence": {"normalization": "minmax"},
        }
        vw = cw.prior("vggt", vg_attrs, has_confidence=True) if with_confidence else None
        for i, (c, d) in enumerate(zip(cams, depths, strict=True)):
            d = d.copy()
            if corrupt is not None and i == corrupt[0]:
                d[corrupt[1]] *= 1.2
            normal = plane_normals(c, d)
            pw.write_view(i, depth=d, depth_model=1.0 / d, normal=normal, alignment=(1.0, 0.0, 0.0))
            if vw is not None:
                vw.write_view(
                    i,
                    depth=d,
                    depth_model=d,
                    normal=normal,
                    alignment=(1.0, 0.0, 0.0),
                    confidence=np.full((H, W), 0.25, np.float32),
                    confidence_raw=np.full((H, W), 3.0, np.float32),
                )
        pw.finish()
        if vw is not None:
            vw.finish()
        cw.finish()
    return path


def test_compute_consistency_writes_a_derived_prior(tmp_path, ring):
    cams, depths, _, _ = ring
    square = (slice(8, 24), slice(8, 24))
    path = make_cache(tmp_path, cams, depths, corrupt=(0, square))
    calls = []
    summary = compute_consistency(
        path, "mono", neighbours=4, progress=lambda a, b: calls.append((a, b))
    )
    assert summary.target == "mono+consistency" == derived_prior_name("mono")
    assert summary.written == len(cams) and calls[-1] == (len(cams), len(cams))
    cache = priorbake.open_cache(path)
    assert "confidence" not in cache.prior("mono").arrays  # the source is untouched
    derived = cache.prior("mono+consistency")
    attrs = derived.attrs
    assert attrs["status"] == "complete"
    assert attrs["confidence"]["normalization"] == "minmax"
    d = attrs["confidence"]["derived"]
    assert d["method"] == "consistency" and d["source"] == "mono"
    assert d["neighbours"] == 4 and d["tau"] == 0.01
    v0, s0 = derived[0], cache.prior("mono")[0]
    np.testing.assert_array_equal(v0.depth, s0.depth)
    np.testing.assert_array_equal(v0.normal, s0.normal)
    assert v0.confidence[square].mean() < 0.02
    assert np.median(v0.confidence[np.isfinite(v0.depth)]) > 0.99
    # Same numbers as the in-memory path (confidence is stored as float16).
    streamed = {r.index: r for r in iter_consistency(path, "mono")}
    np.testing.assert_allclose(v0.confidence_raw, streamed[0].raw, equal_nan=True)
    np.testing.assert_allclose(v0.confidence, streamed[0].confidence, atol=1e-3)
    # A rerun with the same parameters resumes (nothing to do); other ones need force.
    assert compute_consistency(path, "mono").skipped == len(cams)
    with pytest.raises(InputError, match="pass --force"):
        compute_consistency(path, "mono", tau=0.02)
    assert compute_consistency(path, "mono", tau=0.02, force=True).written == len(cams)
    assert (
        priorbake.open_cache(path).prior("mono+consistency").attrs["confidence"]["derived"]["tau"]
        == 0.02
    )


def test_a_prior_with_its_own_confidence_keeps_it(tmp_path, ring):
    cams, depths, _, _ = ring
    path = make_cache(tmp_path, cams, depths, with_confidence=True)
    with pytest.raises(InputError, match="its model's own confidence"):
        compute_consistency(path, "vggt", target="vggt")
    compute_consistency(path, "vggt", neighbours=2)
    cache = priorbake.open_cache(path)
    np.testing.assert_array_equal(cache.prior("vggt")[3].confidence, 0.25)
    second = cache.prior("vggt+consistency")[3]
    assert second.confidence.max() == 1.0 and np.nanmedian(second.confidence_raw) > 0.99
    with pytest.raises(InputError, match="no depth to project|no prior"):
        compute_consistency(path, "nope")


def test_in_place_for_a_group_made_to_hold_a_derived_confidence(tmp_path, ring):
    cams, depths, _, _ = ring
    path = make_cache(tmp_path, cams, depths)
    pending = {
        **PRIOR_ATTRS,
        "model": "test-run",
        "confidence": {"normalization": "minmax", "derived": {"method": "consistency"}},
    }
    with CacheWriter.open_existing(path) as cw:
        pw = cw.prior("run", pending, has_confidence=True)
        for i, d in enumerate(depths):
            pw.write_view(
                i,
                depth=d,
                depth_model=d,
                normal=plane_normals(cams[i], d),
                alignment=(1.0, 0.0, 0.0),
            )
        pw.finish()
    with pytest.raises(InputError, match="has no confidence arrays"):
        compute_consistency(path, "mono", target="mono")
    summary = compute_consistency(path, "run", target="run", use_normals=True)
    assert summary.target == "run" and summary.written == len(cams)
    prior = priorbake.open_cache(path).prior("run")
    assert prior.attrs["confidence"]["derived"]["use_normals"] is True
    view = prior[4]
    assert np.median(view.confidence[np.isfinite(view.depth)]) > 0.99
    assert compute_consistency(path, "run", target="run", use_normals=True).written == len(cams)
    with pytest.raises(InputError, match="other occlusion, tau; pass --force"):
        compute_consistency(path, "run", target="run", use_normals=True, tau=0.05)


def test_a_refused_consistency_run_writes_nothing(tmp_path, ring):
    """The refusal came after the target group was made: an empty '+consistency' group then
    refused the corrected command (other options) and failed inspect --validate."""
    from click.testing import CliRunner

    from priorbake.cli import main

    cams, depths, _, _ = ring
    path = make_cache(tmp_path, cams, depths)
    for bad in (["--depth-prior", "nope"],):
        args = ["confidence", str(path), "--prior", "mono", *bad]
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 2, result.output
        assert priorbake.open_cache(path).priors == ["mono"]
    ok = CliRunner().invoke(main, ["confidence", str(path), "--prior", "mono", "--tau", "0.02"])
    assert ok.exit_code == 0, ok.output
    again = CliRunner().invoke(main, ["confidence", str(path), "--prior", "mono", "--tau", "0.05"])
    assert again.exit_code == 2
    line = again.output.splitlines()[-1]
    assert "options.consistency.tau 0.02 in the cache, 0.05 now" in line, line
    assert line.endswith("pass --force to rebake it, or --target to keep both"), line
