"""CMGS export, loaded the way CMGS loads it (tests/export/cmgs_loader.py cites its code).

Every view of the COLMAP and the Blender layouts loads at ``-r 1``, ``-r 2``,
``-r 4`` (the authors' scripts use -r 1 for Ref-NeRF and -r 2 for DTU and TnT:
scripts/run_refnerf_sota.py, scripts/run_dtu_sota.py, scripts/run_tnt_sota.py)
and at the default ``-r -1`` past 1600 px, with depth (1, H, W) in scene units
and confidence finite in [0, 1].
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import priorbake
from priorbake.errors import InputError
from priorbake.export.cmgs import TORCH_MISSING, cmgs_maps, cmgs_stem
from priorbake.export.registry import export_cache
from tests.export.builders import bake, write_scene
from tests.export.cmgs_loader import (
    CMGSLoadError,
    align_depth,
    load_cameras,
    tv_resize,
)

RESOLUTIONS = (1, 2, 4)


@pytest.fixture(scope="module")
def colmap_export(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cmgs_colmap")
    info = write_scene(tmp / "scene", "colmap", size=(48, 32))
    cache = bake(tmp / "scene", tmp / "c.zarr", info)
    result = export_cache(cache, "vggt", "cmgs")
    return tmp / "scene", info, cache, result


@pytest.fixture(scope="module")
def blender_export(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cmgs_blender")
    root = tmp / "scene"
    infos = {}
    for split in ("train", "test"):
        infos[split] = info = write_scene(root, "blender", size=(40, 32), n_views=3, split=split)
        cache = bake(root, tmp / f"{split}.zarr", info, split=split)
        export_cache(cache, "vggt", "cmgs")
    return root, infos


def _check_views(cams, expected_names, truth_by_name):
    assert sorted(c["name"] for c in cams) == sorted(expected_names)
    for cam in cams:
        w, h = cam["resolution"]
        depth, conf = cam["depth"], cam["conf"]
        assert depth.dtype == torch.float32 and tuple(depth.shape) == (1, h, w)
        assert tuple(conf.shape) == (1, h, w)
        assert torch.isfinite(depth).all() and torch.isfinite(conf).all()
        assert conf.min() >= 0 and conf.max() <= 1
        inside = cam["mask"][0]
        assert (depth[0][inside] > 0).all()
        # In scene units: the resized truth, up to the bilinear blur at hole edges.
        truth = truth_by_name[cam["name"]]
        ref = tv_resize(torch.from_numpy(np.nan_to_num(truth, nan=0.0))[None].float(), (h, w))[0]
        covered = tv_resize(torch.from_numpy(np.isfinite(truth)).float()[None], (h, w))[0]
        ok = inside & (covered > 0.999)
        rel = ((depth[0][ok] - ref[ok]).abs() / ref[ok]).median()
        assert rel < 0.02


@pytest.mark.parametrize("r", RESOLUTIONS)
def test_colmap_every_view_loads_at_every_resolution(colmap_export, r):
    root, info, _, _ = colmap_export
    cams = load_cameras(root, "colmap", r)
    names = [n.split(".")[0] for n in info.names]
    _check_views(cams, names, dict(zip(names, info.depth, strict=True)))
    assert {c["resolution"] for c in cams} == {(round(48 / r), round(32 / r))}


@pytest.mark.parametrize("r", RESOLUTIONS)
def test_blender_train_and_test_views_load_at_every_resolution(blender_export, r):
    """CMGS's Blender reader loads train and test frames; each split's files are its own."""
    root, infos = blender_export
    cams = load_cameras(root, "blender", r)
    assert len(cams) == 6
    for split, chunk in (("train", cams[:3]), ("test", cams[3:])):
        info = infos[split]
        truth = {n.split("/")[-1][:-4]: d for n, d in zip(info.names, info.depth, strict=True)}
        _check_views(chunk, list(truth), truth)
        for cam in chunk:
            assert not cam["mask"].all()  # the alpha mask is CMGS's mask here


def test_automatic_downscale_past_1600_px(tmp_path):
    info = write_scene(tmp_path / "wide", "colmap", size=(1700, 12), n_views=2)
    export_cache(bake(tmp_path / "wide", tmp_path / "w.zarr", info), "vggt", "cmgs")
    cams = load_cameras(tmp_path / "wide", "colmap", -1)
    names = [n.split(".")[0] for n in info.names]
    _check_views(cams, names, dict(zip(names, info.depth, strict=True)))
    assert {c["resolution"] for c in cams} == {(1600, 11)}


def test_a_2d_depth_is_what_crashed_cmgs_at_r2(colmap_export, tmp_path):
    """The loader is not vacuous: the old (H, W) depth fails at -r 2 as CMGS failed."""
    root, info, _, _ = colmap_export
    path = root / "depth_vggt" / f"{info.names[0].split('.')[0]}_depth.pt"
    two_d = torch.load(path, weights_only=True)[0]
    with pytest.raises(ValueError, match="same number of spatial dimensions"):
        tv_resize(two_d, (16, 24))
    assert tuple(tv_resize(two_d, (32, 48)).shape) == (32, 48)  # -r 1: untouched


def test_cmgs_alignment_recovers_a_known_scale(colmap_export):
    """CMGS's align_depth over its mask (all pixels here) on the export: scale 1.37 within 1 %.

    The rendered depth stands in as the truth times 1.37 (a trainer whose scene
    is 1.37x the prior's); the exported depth has 30 % holes filled with the
    nearest valid depth. Written as 0 instead, the same fit is far off.
    """
    root, info, _, _ = colmap_export
    k = 1.37
    cams = load_cameras(root, "colmap", 2)
    names = [n.split(".")[0] for n in info.names]
    prior = priorbake.open_cache(colmap_export[2]).prior("vggt")
    zero_fit = []
    for cam, truth, i in zip(cams, info.depth, range(len(names)), strict=True):
        h, w = cam["resolution"][1], cam["resolution"][0]
        rendered = k * tv_resize(torch.from_numpy(truth).float()[None], (h, w))
        mask = cam["mask"].reshape(-1)
        scale, mu = align_depth(rendered.reshape(-1)[mask], cam["depth"].reshape(-1)[mask])
        assert abs(float(scale) / k - 1) < 0.01, float(scale)
        assert abs(float(mu)) < 0.02 * float(rendered.mean())
        zeros = torch.from_numpy(np.nan_to_num(prior[i].depth, nan=0.0))[None]
        lz, _ = align_depth(rendered.reshape(-1), tv_resize(zeros, (h, w)).reshape(-1))
        zero_fit.append(float(lz))
    assert max(abs(z / k - 1) for z in zero_fit) > 0.2


def test_cmgs_files_and_names(colmap_export):
    root, info, _, result = colmap_export
    stems = [n.split(".")[0] for n in info.names]
    assert set(result) == {root / "depth_vggt" / f"{s}_depth.pt" for s in stems} | {
        root / "conf_vggt" / f"{s}_conf.pt" for s in stems
    }
    assert result.metadata["prior"] == "vggt" and result.metadata["notes"] == []


def test_cmgs_maps_fill_holes_with_the_nearest_depth():
    depth = np.array([[1.0, np.nan, np.nan, 4.0]], np.float32)
    conf = np.array([[0.5, 0.7, np.nan, 0.9]], np.float32)
    d, c = cmgs_maps(depth, conf)
    np.testing.assert_array_equal(d, [[[1.0, 1.0, 4.0, 4.0]]])
    np.testing.assert_array_equal(c, np.array([[[0.5, 0.0, 0.0, 0.9]]], np.float32))
    assert d.shape == (1, 1, 4) and d.dtype == np.float32


def test_cmgs_stem_cuts_at_the_first_dot_for_colmap():
    assert cmgs_stem("sub/IMG_1.final.JPG", blender=False) == "IMG_1"
    assert cmgs_stem("train/r_0.png", blender=True) == "r_0"


def test_prior_without_confidence_exports_its_consistency_group(tmp_path):
    info = write_scene(tmp_path / "s", "colmap", n_views=2)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info, consistency=True)
    result = export_cache(cache, "mono_aligned", "cmgs", tmp_path / "out")
    assert result.metadata["prior"] == "mono_aligned+consistency"
    assert result.metadata["notes"] == [
        "prior 'mono_aligned' has no confidence of its own: exported "
        "'mono_aligned+consistency' (multi-view consistency)",
        f"CMGS looks for these folders in the scene folder ({tmp_path / 's'}); move them there",
    ]
    derived = priorbake.open_cache(cache).prior("mono_aligned+consistency")[0]
    conf = torch.load(tmp_path / "out" / "conf_vggt" / "0000_conf.pt", weights_only=True)
    valid = np.isfinite(derived.depth)
    np.testing.assert_array_equal(conf.numpy()[0][valid], derived.confidence[valid])


def test_prior_without_any_confidence_is_refused(tmp_path):
    info = write_scene(tmp_path / "s", "colmap", n_views=2)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info)
    with pytest.raises(InputError) as err:
        export_cache(cache, "mono_aligned", "cmgs", tmp_path / "out")
    assert str(err.value) == (
        "prior 'mono_aligned' has no confidence and CMGS needs one for every view; derive one with "
        f"`priorbake confidence {cache} --prior mono_aligned`, then export again"
    )
    assert not (tmp_path / "out").exists()


def test_unaligned_prior_is_refused_as_depth(tmp_path):
    info = write_scene(tmp_path / "s", "colmap", n_views=2)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info, consistency=False)
    for fmt in ("nerfstudio", "ply"):
        with pytest.raises(InputError) as err:
            export_cache(cache, "mono", fmt, tmp_path / "out")
        assert str(err.value) == (
            "prior 'mono' is not in scene units (its depth is the model's raw disparity map); "
            "bake it on a scene with sparse points or cameras so it is aligned, or export the raw map "
            f"by name with `priorbake export {cache} --prior mono --format npy` (depth_model/)"
        )
    assert not (tmp_path / "out").exists()


def test_without_torch_says_how_to_install(colmap_export, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "torch", None)  # import torch raises ImportError
    with pytest.raises(InputError) as err:
        export_cache(colmap_export[2], "vggt", "cmgs", tmp_path / "out")
    assert str(err.value) == TORCH_MISSING
    assert not (tmp_path / "out").exists()


def test_missing_export_folder_is_what_cmgs_trips_on(tmp_path):
    write_scene(tmp_path / "s", "colmap", n_views=2)
    with pytest.raises(CMGSLoadError, match="depth_vggt_path"):
        load_cameras(tmp_path / "s", "colmap", 1)


def test_a_partial_prior_is_refused(tmp_path):
    """CMGS opens both files of every camera, so a missing view would crash it at load."""
    info = write_scene(tmp_path / "s", "colmap", n_views=3)
    cache = bake(tmp_path / "s", tmp_path / "c.zarr", info, views=2)
    with pytest.raises(InputError) as err:
        export_cache(cache, "vggt", "cmgs", tmp_path / "out")
    assert str(err.value) == (
        "prior 'vggt' has 1 views not done (e.g. '0002.png') and CMGS loads a depth and a confidence "
        "file for every view; finish the bake (rerun `priorbake run`), then export"
    )
    assert not (tmp_path / "out").exists()
