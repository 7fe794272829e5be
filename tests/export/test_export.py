"""Exports round-trip: written with export_cache, read back the way each trainer reads them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import priorbake
from priorbake.cache.writer import CacheWriter
from priorbake.errors import InputError
from priorbake.export.formats import TORCH_MISSING, export_cache, opengl_from_cam_from_world
from priorbake.scene.types import Scene, View

W, H = 24, 16
K = np.array([[30.0, 0.0, 12.0], [0.0, 31.0, 8.5], [0.0, 0.0, 1.0]])


def cam(i: int) -> np.ndarray:
    a = 0.3 * i
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    return np.concatenate([R, np.array([[0.1 * i], [-0.2], [3.0]])], axis=1)


def maps(i: int, rng):
    depth = (2.0 + rng.random((H, W))).astype(np.float32)
    depth[:3, :4] = np.nan
    normal = rng.normal(size=(H, W, 3)).astype(np.float32)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    normal[..., 2] = -np.abs(normal[..., 2])
    normal[-2:, -3:] = np.nan
    conf = rng.random((H, W)).astype(np.float32)
    conf[:3, :4] = np.nan
    return depth, normal, conf


ATTRS = {
    "model": "test-vggt",
    "kind": "multiview",
    "weights": None,
    "runtime": {},
    "preprocess": {},
    "options": {},
    "outputs": {},
    "depth": {"kind": "scene", "units": "scene", "aligned": "sim3"},
    "normal": {"frame": "opencv_camera", "source": "depth"},
    "confidence": {"normalization": "minmax"},
}


def build(tmp_path: Path, layout: str, n: int = 3, done: int | None = None) -> Path:
    """A scene folder with real images and a cache with a 'vggt' prior (confidence) and a 'mono' one."""
    root = tmp_path / "scene"
    rng = np.random.default_rng(0)
    views = []
    for i in range(n):
        if layout == "blender":
            name, image = f"train/r_{i}.png", root / "train" / f"r_{i}.png"
        else:
            name, image = f"{i:04d}.png", root / "images" / f"{i:04d}.png"
        image.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(image), np.full((H, W, 3), 40 * i, np.uint8))
        views.append(View(name=name, image_path=image, size=(W, H), K=K, cam_from_world=cam(i)))
    if layout == "blender":
        frames = []
        for i, v in enumerate(views):
            c2w = opengl_from_cam_from_world(v.cam_from_world)
            frames.append(
                {"file_path": f"./train/r_{i}", "rotation": 0.01, "transform_matrix": c2w.tolist()}
            )
        (root / "transforms_train.json").write_text(
            json.dumps({"camera_angle_x": 0.69, "frames": frames})
        )
    scene = Scene(
        id="tests/exp",
        layout=layout,
        root=root,
        image_dir=root if layout == "blender" else root / "images",
        views=views,
        split="train" if layout == "blender" else None,
    )
    path = tmp_path / "exp.zarr"
    with CacheWriter(path, scene) as cw:
        vw = cw.prior("vggt", ATTRS, has_confidence=True)
        mono = {
            **ATTRS,
            "model": "test-mono",
            "kind": "monocular",
            "confidence": {"normalization": "none"},
            "depth": {"kind": "relative", "units": "model", "aligned": "none"},
        }
        mw = cw.prior("mono", mono)
        for i in range(n if done is None else done):
            depth, normal, conf = maps(i, rng)
            vw.write_view(
                i,
                depth=depth,
                depth_model=1 / depth,
                normal=normal,
                confidence=conf,
                confidence_raw=1 + conf,
                alignment=(1.0, 0.0, 0.01),
            )
            mw.write_view(
                i,
                depth=np.full((H, W), np.nan, np.float32),
                depth_model=depth * 7,
                normal=normal,
                alignment=(np.nan, np.nan, np.nan),
            )
        vw.finish()
        mw.finish()
        cw.finish()
    return path


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()}


# -- cmgs -----------------------------------------------------------------------


def test_cmgs_colmap_round_trip(tmp_path):
    torch = pytest.importorskip("torch", reason="torch extra not installed")
    path = build(tmp_path, "colmap")
    written = export_cache(path, "vggt", "cmgs")
    root = tmp_path / "scene"
    assert written.metadata["depth_source"] == "depth" and written.metadata["confidence"] == "model"
    assert len(written) == 6
    prior = priorbake.open_cache(path).prior("vggt")
    for i in range(3):
        view = prior[i]
        depth = torch.load(root / "depth_vggt" / f"{i:04d}_depth.pt")
        conf = torch.load(root / "conf_vggt" / f"{i:04d}_conf.pt")
        assert depth.dtype == torch.float32 and tuple(depth.shape) == (H, W)
        assert conf.dtype == torch.float32 and tuple(conf.shape) == (1, H, W)
        valid = np.isfinite(view.depth)
        np.testing.assert_array_equal(depth.numpy()[valid], view.depth[valid])
        np.testing.assert_array_equal(depth.numpy()[~valid], 0.0)
        np.testing.assert_array_equal(conf.numpy()[0][valid], view.confidence[valid])
        np.testing.assert_array_equal(conf.numpy()[0][~valid], 0.0)


def test_cmgs_blender_layout_and_monocular_confidence(tmp_path):
    torch = pytest.importorskip("torch", reason="torch extra not installed")
    path = build(tmp_path, "blender")
    out = tmp_path / "out"
    written = export_cache(path, "mono", "cmgs", out)
    assert (
        written.metadata["depth_source"] == "depth_model"
        and written.metadata["confidence"] == "ones"
    )
    assert set(written) == {
        out / "vggt" / "train" / d / f"r_{i}_{d}.pt" for i in range(3) for d in ("depth", "conf")
    }
    view = priorbake.open_cache(path).prior("mono")[1]
    depth = torch.load(out / "vggt" / "train" / "depth" / "r_1_depth.pt").numpy()
    conf = torch.load(out / "vggt" / "train" / "conf" / "r_1_conf.pt").numpy()
    valid = np.isfinite(view.depth_model)
    np.testing.assert_array_equal(depth[valid], view.depth_model[valid])
    np.testing.assert_array_equal(conf[0], valid.astype(np.float32))


def test_cmgs_without_torch_says_how_to_install(tmp_path, monkeypatch):
    path = build(tmp_path, "colmap")
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch raises ImportError
    with pytest.raises(InputError) as err:
        export_cache(path, "vggt", "cmgs", tmp_path / "out")
    assert str(err.value) == TORCH_MISSING
    assert (
        str(err.value)
        == "the cmgs export needs torch: pip install 'priorbake[torch]' (or torch==2.13.0 here)"
    )
    assert not (tmp_path / "out").exists()


# -- nerfstudio -----------------------------------------------------------------


def decode_normals_png(path: Path) -> np.ndarray:
    """dn-splatter's reading: RGB / 255, 2x - 1, OpenGL -> OpenCV by diag(1, -1, -1)."""
    rgb = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float32) / 255.0
    return (2.0 * rgb - 1.0) * np.array([1.0, -1.0, -1.0], np.float32)


def test_nerfstudio_colmap_round_trip(tmp_path):
    path = build(tmp_path, "colmap")
    out = tmp_path / "ns"
    written = export_cache(path, "vggt", "nerfstudio", out)
    assert out / "transforms.json" in written
    meta = json.loads((out / "transforms.json").read_text())
    cache = priorbake.open_cache(path)
    prior = cache.prior("vggt")
    assert (meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"], meta["w"], meta["h"]) == (
        30.0,
        31.0,
        12.0,
        8.5,
        W,
        H,
    )
    assert len(meta["frames"]) == 3
    for i, frame in enumerate(meta["frames"]):
        view = prior[i]
        assert (out / frame["file_path"]).resolve() == (
            tmp_path / "scene" / "images" / f"{i:04d}.png"
        ).resolve()
        c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
        back = np.linalg.inv(c2w @ np.diag([1.0, -1.0, -1.0, 1.0]))[
            :3
        ]  # the Blender conversion of docs/conventions.md
        np.testing.assert_allclose(back, cache.cam_from_world[i], atol=1e-12)
        depth = np.load(out / frame["depth_file_path"])
        assert depth.dtype == np.float32 and depth.shape == (H, W)
        np.testing.assert_array_equal(depth, np.nan_to_num(view.depth, nan=0.0))
        normal = decode_normals_png(out / "normals_from_pretrain" / f"{i:04d}.png")
        valid = np.isfinite(view.normal).all(axis=-1)
        np.testing.assert_allclose(normal[valid], view.normal[valid], atol=0.5 / 127.5 + 1e-6)
        # No normal: (128, 128, 128), the zero vector up to one quantisation step.
        raw = cv2.imread(str(out / "normals_from_pretrain" / f"{i:04d}.png"), cv2.IMREAD_UNCHANGED)
        assert (~valid).sum() == 6 and (raw[~valid] == 128).all()
        assert np.abs(normal[~valid]).max() < 1 / 127


def test_nerfstudio_blender_copies_the_split_transforms(tmp_path):
    path = build(tmp_path, "blender")
    out = tmp_path / "ns"
    export_cache(path, "vggt", "nerfstudio", out)
    original = json.loads((tmp_path / "scene" / "transforms_train.json").read_text())
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_angle_x"] == original["camera_angle_x"]
    assert meta["fl_x"] == 30.0 and meta["w"] == W
    prior = priorbake.open_cache(path).prior("vggt")
    for i, (frame, orig) in enumerate(zip(meta["frames"], original["frames"], strict=True)):
        assert (
            frame["transform_matrix"] == orig["transform_matrix"]
            and frame["rotation"] == orig["rotation"]
        )
        assert (out / frame["file_path"]).resolve() == (
            tmp_path / "scene" / "train" / f"r_{i}.png"
        ).resolve()
        np.testing.assert_array_equal(
            np.load(out / frame["depth_file_path"]), np.nan_to_num(prior[i].depth, nan=0.0)
        )


# -- npy ------------------------------------------------------------------------


def test_npy_round_trip_and_partial_priors(tmp_path):
    path = build(tmp_path, "colmap", done=2)
    out = tmp_path / "npy"
    written = export_cache(path, "vggt", "npy", out)
    assert written.metadata["skipped"] == ["0002.png"]
    doc = json.loads((out / "cameras.json").read_text())
    cache = priorbake.open_cache(path)
    assert [v["name"] for v in doc["views"]] == ["0000.png", "0001.png"]
    for i, record in enumerate(doc["views"]):
        view = cache.prior("vggt")[i]
        assert record["size"] == [W, H]
        np.testing.assert_array_equal(record["K"], cache.K[i])
        np.testing.assert_array_equal(record["cam_from_world"], cache.cam_from_world[i])
        np.testing.assert_array_equal(np.load(out / record["files"]["depth"]), view.depth)
        np.testing.assert_array_equal(np.load(out / record["files"]["confidence"]), view.confidence)
        np.testing.assert_array_equal(np.load(out / record["files"]["normal"]), view.normal)


def test_npy_default_folder_is_in_the_scene(tmp_path):
    path = build(tmp_path, "colmap")
    written = export_cache(path, "mono", "npy")
    assert written.metadata["depth_source"] == "depth_model"
    assert (tmp_path / "scene" / "priorbake_npy" / "mono" / "cameras.json") in written


# -- refusing to overwrite ------------------------------------------------------


@pytest.mark.parametrize("fmt", ["nerfstudio", "npy", "cmgs"])
def test_an_existing_target_is_refused_before_anything_is_written(tmp_path, fmt):
    if fmt == "cmgs":
        pytest.importorskip("torch", reason="torch extra not installed")
    path = build(tmp_path, "colmap")
    out = tmp_path / "out"
    existing = {
        "nerfstudio": out / "transforms.json",
        "npy": out / "normal" / "0002.npy",
        "cmgs": out / "conf_vggt" / "0001_conf.pt",
    }[fmt]
    existing.parent.mkdir(parents=True)
    existing.write_text("keep me")
    before = files_under(out)
    with pytest.raises(InputError) as err:
        export_cache(path, "vggt", fmt, out)
    assert (
        str(err.value)
        == f"{existing}: already exists; pass --overwrite to replace it, or another --out"
    )
    assert files_under(out) == before and existing.read_text() == "keep me"
    written = export_cache(path, "vggt", fmt, out, overwrite=True)
    assert existing in written and existing.read_bytes() != b"keep me"


def test_bad_format_and_missing_scene_folder(tmp_path):
    path = build(tmp_path, "colmap")
    with pytest.raises(
        InputError, match="--format: expected one of cmgs, nerfstudio, npy, got 'colmap'"
    ):
        export_cache(path, "vggt", "colmap", tmp_path / "x")
    with pytest.raises(InputError, match="scene folder not found.*pass --out or --scene-root"):
        export_cache(path, "vggt", "npy", scene_root=tmp_path / "moved")
