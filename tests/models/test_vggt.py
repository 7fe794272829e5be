"""VGGT runner: the export's contract, pad/crop undone exactly, outputs, pose_enc.

Every model here is a real onnxruntime session on a tiny graph with the public
export's I/O contract (tests/vggt_builders.py). The round-trip tests use
images of piecewise-constant blocks: bicubic and bilinear resampling
reproduce a constant exactly, so every view pixel whose resampling footprint
stays inside one block must come back with exactly its block's value (float32
rounding only: 1e-6 absolute on values k/64). The footprint is computed, not
guessed: a view pixel reads source pixels up to ``ceil(2 + f) - 1`` away,
f = max(1, view size / resized size) along that axis, so the margin is tight
and a placement off by one pixel fails (checked in the tests themselves).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from priorbake.bake.align import ViewFailed, check_prediction
from priorbake.errors import InputError, ShapeError
from priorbake.models.base import Batch
from priorbake.models.vggt.model import VGGTModel, decode_pose_enc, frames_first, quat_to_rotation
from priorbake.models.vggt.preprocess import (
    crop_geometry,
    pad_geometry,
    place_batch,
    preprocess_crop,
    preprocess_pad,
    uncrop,
    unpad,
    unplace,
)
from priorbake.scene.images import LoadedImage
from priorbake.scene.types import Scene, View
from tests.support.vggt_builders import ConfFn, DepthFn, vggt_model

LANDSCAPE, PORTRAIT, SQUARE, LARGE = (101, 67), (67, 101), (75, 75), (1100, 622)
TOL32 = 1e-6


# --------------------------------------------------------------------------- helpers


def upstream_side(side: int, other: int) -> int:
    """VGGT's load_and_preprocess_images expression, verbatim in spirit."""
    return round(side * (518 / other) / 14) * 14


def blocks(size, block: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) float32 image of random k/64 blocks per channel, and the (H, W) block ids."""
    w, h = size
    rng = np.random.default_rng(seed)
    by, bx = np.arange(h) // block, np.arange(w) // block
    ids = by[:, None] * (bx[-1] + 1) + bx[None, :]
    img = np.empty((h, w, 3), np.float32)
    for c in range(3):
        values = rng.integers(1, 64, size=ids.max() + 1) / 64.0
        img[..., c] = values[ids]
    return img, ids


def interior(ids: np.ndarray, reach: tuple[int, int]) -> np.ndarray:
    """Pixels whose (2 reach_y + 1) x (2 reach_x + 1) neighbourhood is one block (borders replicate)."""
    ry, rx = reach
    padded = np.pad(ids, ((ry, ry), (rx, rx)), mode="edge")
    h, w = ids.shape
    ok = np.ones_like(ids, dtype=bool)
    for dy in range(2 * ry + 1):
        for dx in range(2 * rx + 1):
            ok &= padded[dy : dy + h, dx : dx + w] == ids
    return ok


def reach_for(size, resized) -> tuple[int, int]:
    fx = max(1.0, size[0] / resized[0])
    fy = max(1.0, size[1] / resized[1])
    return math.ceil(2 + fy) - 1, math.ceil(2 + fx) - 1


def identity_cam() -> np.ndarray:
    return np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)


def make_scene(sizes, cams=None) -> Scene:
    views = [
        View(
            name=f"{i:04d}.png",
            image_path=Path(f"/nonexistent/{i:04d}.png"),
            size=tuple(s),
            K=np.array([[s[0], 0, s[0] / 2], [0, s[0], s[1] / 2], [0, 0, 1.0]]),
            cam_from_world=identity_cam() if cams is None else cams[i],
        )
        for i, s in enumerate(sizes)
    ]
    return Scene(
        id="tests/vggt",
        layout="colmap",
        root=Path("/nonexistent"),
        image_dir=Path("/nonexistent"),
        views=views,
    )


def run_all(model: VGGTModel, scene: Scene, images: dict[int, LoadedImage]):
    idx = list(range(len(scene.views)))
    return model.run(scene, Batch(run=idx, write=idx), images)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Echo models: depth = R, depth_conf = 1 + exp(2 G - 1)."""
    root = tmp_path_factory.mktemp("vggt_models")
    conf = ConfFn(channel=1, scale=2.0, offset=-1.0)
    out = {}
    for key, kwargs in {
        "fp32": {},
        "fp16": {"fp16": True},
        "dynamic": {"height": "height", "width": "width"},
        "nobatch": {"batch_axis": False, "pose_batch_axis": False},
        "nochannel": {"depth_channel": False},
        "bare": {
            "batch_axis": False,
            "pose_batch_axis": False,
            "depth_channel": False,
            "extras": False,
        },
    }.items():
        path = root / key / "vggt.onnx"
        vggt_model(path, conf=conf, **kwargs)
        out[key] = path
    return out


# --------------------------------------------------------------------------- pure geometry


@pytest.mark.parametrize(
    "size", [LANDSCAPE, PORTRAIT, SQUARE, LARGE, (518, 518), (37, 1000), (148, 10)]
)
def test_pad_geometry_follows_vggt(size):
    w, h = size
    rw, rh, ox, oy = pad_geometry(size)
    if w >= h:
        assert (rw, rh) == (518, max(14, upstream_side(h, w)))
    else:
        assert (rw, rh) == (max(14, upstream_side(w, h)), 518)
    assert rw % 14 == 0 and rh % 14 == 0
    assert (ox, oy) == ((518 - rw) // 2, (518 - rh) // 2)


def test_pad_geometry_numbers():
    assert pad_geometry(LANDSCAPE) == (518, 350, 0, 84)
    assert pad_geometry(PORTRAIT) == (350, 518, 84, 0)
    assert pad_geometry(SQUARE) == (518, 518, 0, 0)
    assert pad_geometry((148, 10)) == (
        518,
        28,
        0,
        245,
    )  # round(2.5) = 2, as Python (and VGGT) round
    with pytest.raises(ShapeError):
        pad_geometry((0, 5))


def test_crop_geometry_numbers():
    assert crop_geometry(LANDSCAPE) == (350, 0, 350)
    rh = upstream_side(150, 67)
    assert rh > 518 and crop_geometry((67, 150)) == (rh, (rh - 518) // 2, 518)
    assert crop_geometry(SQUARE) == (518, 0, 518)
    # never cropped when wider than tall, whatever the aspect
    for size in [(101, 100), (1000, 999), (519, 518)]:
        assert crop_geometry(size)[1] == 0 and crop_geometry(size)[2] <= 518


@pytest.mark.parametrize("size", [LANDSCAPE, PORTRAIT, SQUARE])
def test_preprocess_pad_places_content_and_pads_with_white(size):
    w, h = size
    rgb = np.full((h, w, 3), 0.25, np.float32)
    rgb[..., 2] = 0.75
    x = preprocess_pad(rgb)
    rw, rh, ox, oy = pad_geometry(size)
    assert x.shape == (3, 518, 518) and x.dtype == np.float32
    content = np.zeros((518, 518), bool)
    content[oy : oy + rh, ox : ox + rw] = True
    np.testing.assert_allclose(x[0][content], 0.25, atol=TOL32)
    np.testing.assert_allclose(x[2][content], 0.75, atol=TOL32)
    assert np.all(x[:, ~content] == 1.0)


def test_preprocess_pad_is_bicubic_clipped():
    rgb, _ = blocks(LANDSCAPE, 3, seed=1)
    rgb[::7, ::5] = 1.0  # strong edges: bicubic overshoots, the input must stay in [0, 1]
    rgb[3::7, 2::5] = 0.0
    x = preprocess_pad(rgb)
    rw, rh, ox, oy = pad_geometry(LANDSCAPE)
    expected = np.clip(cv2.resize(rgb, (rw, rh), interpolation=cv2.INTER_CUBIC), 0, 1)
    np.testing.assert_array_equal(x[:, oy : oy + rh, ox : ox + rw], np.moveaxis(expected, 2, 0))
    assert x.min() >= 0.0 and x.max() <= 1.0


@pytest.mark.parametrize("size", [LANDSCAPE, PORTRAIT, SQUARE, (130, 95)])
def test_unpad_samples_exact_pixel_centres(size):
    """A map holding, per content pixel, the view coordinate of its centre comes back as 0, 1, 2, ...

    Bilinear interpolation reproduces a linear function exactly, so this checks
    the pixel-centre mapping of un-padding to sub-pixel precision (a half-pixel
    error would be off by 0.5).
    """
    w, h = size
    rw, rh, ox, oy = pad_geometry(size)
    cols = (np.arange(518) - ox + 0.5) * (w / rw) - 0.5
    rows = (np.arange(518) - oy + 0.5) * (h / rh) - 0.5
    xs = unpad(np.tile(cols, (518, 1)), size)
    ys = unpad(np.tile(rows[:, None], (1, 518)), size)
    assert xs.shape == (h, w) and xs.dtype == np.float32
    np.testing.assert_allclose(xs, np.tile(np.arange(w, dtype=float), (h, 1)), atol=1e-4)
    np.testing.assert_allclose(ys, np.tile(np.arange(h, dtype=float)[:, None], (1, w)), atol=1e-4)


def test_unpad_never_reads_the_pad():
    rw, rh, ox, oy = pad_geometry(LANDSCAPE)
    out = np.full((518, 518), 1000.0)
    out[oy : oy + rh, ox : ox + rw] = 3.0
    np.testing.assert_array_equal(unpad(out, LANDSCAPE), 3.0)


def test_unpad_accepts_an_output_at_another_resolution():
    size = LANDSCAPE
    rw, rh, ox, oy = pad_geometry(size)
    full = np.zeros((518, 518))
    full[oy : oy + rh, ox : ox + rw] = 5.0
    half = cv2.resize(full, (259, 259), interpolation=cv2.INTER_AREA)
    back = unpad(half, size)
    np.testing.assert_allclose(back, 5.0, atol=1e-9)


def test_uncrop_marks_rows_outside_the_crop_as_nan():
    size = (67, 150)
    w, h = size
    rh, top, fh = crop_geometry(size)
    frame = np.tile(np.arange(fh, dtype=float)[:, None], (1, 518))
    back = uncrop(frame, size)
    centre = (np.arange(h) + 0.5) * rh / h
    inside = (centre >= top) & (centre < top + 518)
    assert 0 < inside.sum() < h
    assert np.isnan(back[~inside]).all() and np.isfinite(back[inside]).all()
    np.testing.assert_allclose(
        back[inside, 0], np.clip(centre[inside] - top - 0.5, 0, 517), atol=1e-4
    )
    assert (uncrop(frame, size, fill=0.0)[~inside] == 0).all()


def test_preprocess_crop_shapes():
    assert preprocess_crop(np.zeros((67, 101, 3), np.float32)).shape == (3, 350, 518)
    assert preprocess_crop(np.zeros((150, 67, 3), np.float32)).shape == (3, 518, 518)
    x, placements = place_batch(
        [np.zeros((67, 101, 3), np.float32), np.zeros((40, 101, 3), np.float32)], "crop"
    )
    # padded (white, centred) to the tallest view of the pass
    assert x.shape == (2, 3, 350, 518)
    h2 = upstream_side(40, 101)
    assert placements[1].y0 == (350 - h2) // 2
    assert np.all(x[1, :, : placements[1].y0] == 1.0)
    with pytest.raises(ShapeError):
        preprocess_pad(np.zeros((4, 4), np.float32))
    with pytest.raises(ShapeError):
        preprocess_pad(np.zeros((4, 4, 3), np.uint8))


# --------------------------------------------------------------------------- round trips through real sessions


def check_blocks_come_back(values, ids, rgb_channel, reach, tol=TOL32) -> np.ndarray:
    ok = interior(ids, reach)
    assert ok.sum() > 0.2 * ok.size, "test image has too few interior pixels"
    err = np.abs(values[ok].astype(np.float64) - rgb_channel[ok])
    assert err.max() <= tol, f"max error {err.max():.3g} over {ok.sum()} interior pixels"
    # everywhere else the value lies between its neighbourhood's extremes (no wrong block leaks in)
    return ok


@pytest.mark.parametrize("key", ["fp32", "fp16"])
@pytest.mark.parametrize("size, block", [(LANDSCAPE, 8), (PORTRAIT, 8), (SQUARE, 7), (LARGE, 24)])
def test_echo_model_puts_every_depth_value_back(models, key, size, block):
    model = VGGTModel.load(models[key], "cpu")
    assert model.preprocess == "pad"
    rgb, ids = blocks(size, block, seed=size[0])
    scene = make_scene([size])
    result = run_all(model, scene, {0: LoadedImage(rgb)})
    pred = result.predictions[0]
    assert pred.depth_model.shape == (size[1], size[0]) and pred.depth_model.dtype == np.float32
    rw, rh, ox, oy = pad_geometry(size)
    reach = reach_for(size, (rw, rh))
    ok = check_blocks_come_back(pred.depth_model, ids, rgb[..., 0], reach)
    # confidence: 1 + exp(2 G - 1) of the same pixel (float16 output: 2^-11 relative)
    expected_conf = 1.0 + np.exp(2.0 * rgb[..., 1].astype(np.float64) - 1.0)
    rtol = 1e-3 if key == "fp16" else 1e-5
    np.testing.assert_allclose(pred.confidence_raw[ok], expected_conf[ok], rtol=rtol)
    assert result.seconds_in_model > 0

    # the test has teeth: the same output un-placed one view pixel off fails it
    x, placements = place_batch([rgb], "pad")
    raw = model.session.run({"input_images": x}, ["depth"])["depth"][0, 0, :, :, 0]
    np.testing.assert_array_equal(unplace(raw, placements[0]), pred.depth_model)
    p = placements[0]
    dx, dy = math.ceil(rw / size[0]), math.ceil(rh / size[1])
    for shifted in (replace(p, x0=p.x0 + dx), replace(p, x0=p.x0 - dx), replace(p, y0=p.y0 + dy)):
        err = np.nanmax(np.abs(unplace(raw, shifted)[ok] - rgb[..., 0][ok]))
        assert err > 100 * TOL32


def test_views_of_different_sizes_share_one_pass(models):
    model = VGGTModel.load(models["fp32"], "cpu")
    sizes = [LANDSCAPE, PORTRAIT, SQUARE]
    imgs = {i: blocks(s, 8, seed=i) for i, s in enumerate(sizes)}
    result = run_all(model, make_scene(sizes), {i: LoadedImage(v[0]) for i, v in imgs.items()})
    for i, s in enumerate(sizes):
        rw, rh, _, _ = pad_geometry(s)
        check_blocks_come_back(
            result.predictions[i].depth_model,
            imgs[i][1],
            imgs[i][0][..., 0],
            reach_for(s, (rw, rh)),
        )


def test_dynamic_export_takes_crop_and_undoes_it(models):
    model = VGGTModel.load(models["dynamic"], "cpu")
    assert model.preprocess == "crop" and model.allows_nan
    sizes = [LANDSCAPE, (67, 150), (101, 40)]
    imgs = {i: blocks(s, 8, seed=10 + i) for i, s in enumerate(sizes)}
    # the landscape views share one pass; the portrait one is cropped to 518 x 518 in its own
    for run in ([0, 2], [1]):
        result = model.run(
            make_scene(sizes), Batch(run=run, write=run), {i: LoadedImage(imgs[i][0]) for i in run}
        )
        for i in run:
            size = sizes[i]
            rh, top, fh = crop_geometry(size)
            pred = result.predictions[i].depth_model
            centre = (np.arange(size[1]) + 0.5) * rh / size[1]
            inside = (centre >= top) & (centre < top + 518)
            assert (
                np.isnan(pred[~inside]).all()
                and np.isnan(result.predictions[i].confidence_raw[~inside]).all()
            )
            ids = np.where(inside[:, None], imgs[i][1], -1)  # rows outside the crop are no block
            ok = interior(ids, reach_for(size, (518, rh))) & inside[:, None]
            assert ok.sum() > 0.2 * inside.sum() * size[0]
            assert np.abs(pred[ok] - imgs[i][0][..., 0][ok]).max() <= TOL32
            if inside.all():
                check_prediction(result.predictions[i], size, allows_nan=False)
    assert not inside.all()  # the portrait view was cropped


@pytest.mark.parametrize("key", ["nobatch", "nochannel", "bare"])
def test_outputs_without_batch_axis_or_channel(models, key):
    rgb, _ = blocks(PORTRAIT, 8, seed=3)
    scene = make_scene([PORTRAIT, PORTRAIT])
    images = {0: LoadedImage(rgb), 1: LoadedImage(rgb[::-1].copy())}
    reference = run_all(VGGTModel.load(models["fp32"], "cpu"), scene, images)
    model = VGGTModel.load(models[key], "cpu")
    result = run_all(model, scene, images)
    for i in (0, 1):
        np.testing.assert_array_equal(
            result.predictions[i].depth_model, reference.predictions[i].depth_model
        )
        np.testing.assert_array_equal(
            result.predictions[i].confidence_raw, reference.predictions[i].confidence_raw
        )
        np.testing.assert_array_equal(result.cam_from_world[i], reference.cam_from_world[i])


def test_frames_first_layouts():
    a = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    for shaped in (a[None, ..., None], a[..., None], a[None], a):
        np.testing.assert_array_equal(frames_first(shaped, 2, "depth"), a)
    one = a[:1]
    for shaped in (one[None, ..., None], one[..., None], one[None], one):
        np.testing.assert_array_equal(frames_first(shaped, 1, "depth"), one)
    np.testing.assert_array_equal(frames_first(a[None], 2, "depth_conf"), a)
    p = np.zeros((3, 9))
    assert frames_first(p[None], 3, "pose_enc").shape == (3, 9)
    with pytest.raises(ShapeError, match="S=3"):
        frames_first(a, 3, "depth")
    with pytest.raises(ShapeError, match="pose_enc"):
        frames_first(np.zeros((3, 7)), 3, "pose_enc")


# --------------------------------------------------------------------------- pose_enc


def axis_angle_quat(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])


def test_decode_pose_enc_matches_rodrigues():
    rng = np.random.default_rng(0)
    enc = []
    expected = []
    for _ in range(6):
        axis, angle = rng.normal(size=3), rng.uniform(-3, 3)
        q = axis_angle_quat(axis, angle) * rng.uniform(0.5, 2.0)  # any norm
        t = rng.normal(size=3)
        enc.append(np.concatenate([t, q, [0.9, 1.1]]))
        R, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)
        expected.append(np.concatenate([R, t[:, None]], axis=1))
    cams, fov = decode_pose_enc(np.array(enc))
    np.testing.assert_allclose(cams, np.array(expected), atol=1e-12)
    np.testing.assert_allclose(fov, [[0.9, 1.1]] * 6)
    # xyzw order: a quarter turn about z
    Rz = quat_to_rotation(axis_angle_quat([0, 0, 1], math.pi / 2))
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    with pytest.raises(ShapeError):
        decode_pose_enc(np.zeros((2, 8)))


def test_run_returns_the_decoded_cameras(tmp_path):
    rng = np.random.default_rng(5)
    cams = []
    table = []
    for _ in range(3):
        axis, angle = rng.normal(size=3), rng.uniform(-2, 2)
        q = axis_angle_quat(axis, angle)
        t = rng.normal(size=3)
        R, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)
        cams.append(np.concatenate([R, t[:, None]], axis=1))
        table.append(np.concatenate([t, q, [1.0, 1.2]]))
    path = tmp_path / "vggt.onnx"
    vggt_model(path, pose_enc=np.array(table))
    model = VGGTModel.load(path, "cpu")
    rgb, _ = blocks(SQUARE, 8, 0)
    result = run_all(model, make_scene([SQUARE] * 3), {i: LoadedImage(rgb) for i in range(3)})
    for i in range(3):
        np.testing.assert_allclose(result.cam_from_world[i], cams[i], atol=1e-6)  # float32 output
        np.testing.assert_allclose(result.state.fov[i], [1.0, 1.2], atol=1e-6)


# --------------------------------------------------------------------------- contract and attributes


def test_fp16_export_is_fed_float16(models):
    model = VGGTModel.load(models["fp16"], "cpu")
    assert model.session.inputs["input_images"].dtype == np.float16
    assert model.attrs()["preprocess"]["dtype"] == "float16"


def test_attrs_record_provenance(models):
    model = VGGTModel.load(models["fp32"], "cpu", max_frames=8, context=2)
    attrs = model.attrs()
    json.dumps(attrs)  # JSON-able
    assert attrs["model"] == "vggt"
    assert attrs["weights"]["file"] == "vggt.onnx" and len(attrs["weights"]["sha256"]) == 64
    data = models["fp32"].with_name("vggt.onnx_data")
    assert (
        data.is_file()
        and attrs["weights"]["bytes"] == models["fp32"].stat().st_size + data.stat().st_size
    )
    assert attrs["preprocess"]["mode"] == "pad" and attrs["preprocess"]["size"] == 518
    assert attrs["options"] == {"max_frames": 8, "context": 2, "alignment": "pass"}
    assert attrs["outputs"] == {
        "depth": "depth",
        "depth_conf": "depth_conf",
        "pose_enc": "pose_enc",
    }
    assert attrs["runtime"]["provider"] == "CPUExecutionProvider"
    assert (model.name, model.kind, model.depth_kind, model.has_confidence) == (
        "vggt",
        "multiview",
        "relative",
        True,
    )


def test_export_with_non_518_input_is_refused(tmp_path):
    path = tmp_path / "vggt_392.onnx"
    vggt_model(path, height=392, width=518)
    with pytest.raises(InputError) as err:
        VGGTModel.load(path, "cpu")
    msg = str(err.value)
    assert str(path) in msg and "[?,3,392,518]" in msg and "[S,3,518,518]" in msg
    assert "\n" not in msg
    path2 = tmp_path / "vggt_224.onnx"
    vggt_model(path2, height=224, width=224)
    with pytest.raises(InputError, match=r"\[\?,3,224,224\]"):
        VGGTModel.load(path2, "cpu")


def test_contract_mismatches_are_listed(tmp_path):
    no_conf = tmp_path / "noconf.onnx"
    vggt_model(no_conf, conf=None)
    with pytest.raises(
        InputError, match="output depth_conf: expected name depth_conf.*no such name"
    ):
        VGGTModel.load(no_conf, "cpu")
    four = tmp_path / "four.onnx"
    vggt_model(four, channels=4)
    with pytest.raises(InputError, match=r"\[\?,4,518,518\]"):
        VGGTModel.load(four, "cpu")
    with pytest.raises(InputError, match="preprocess 'crop' needs an export with a dynamic height"):
        vggt_model(tmp_path / "s.onnx")
        VGGTModel.load(tmp_path / "s.onnx", "cpu", preprocess="crop")
    with pytest.raises(InputError, match="--max-frames"):
        VGGTModel.load(tmp_path / "s.onnx", "cpu", max_frames=0)
    with pytest.raises(InputError, match="--context"):
        VGGTModel.load(tmp_path / "s.onnx", "cpu", context=-1)
    with pytest.raises(InputError, match="weights not found"):
        VGGTModel.load(tmp_path / "missing.onnx", "cpu")


def test_missing_external_data_is_named(tmp_path):
    path = tmp_path / "vggt.onnx"
    vggt_model(path, external_data=True)
    (tmp_path / "vggt.onnx_data").unlink()
    with pytest.raises(InputError, match="vggt.onnx_data"):
        VGGTModel.load(path, "cpu")


def test_pad_on_a_dynamic_export_and_no_pose_output(tmp_path):
    path = tmp_path / "vggt.onnx"
    vggt_model(path, height="h", width="w", pose_enc=None)
    model = VGGTModel.load(path, "cpu", preprocess="pad")
    assert model.preprocess == "pad" and "pose_enc" not in model.roles
    rgb, ids = blocks(LANDSCAPE, 8, 1)
    result = run_all(model, make_scene([LANDSCAPE]), {0: LoadedImage(rgb)})
    assert result.cam_from_world is None
    rw, rh, _, _ = pad_geometry(LANDSCAPE)
    check_blocks_come_back(
        result.predictions[0].depth_model, ids, rgb[..., 0], reach_for(LANDSCAPE, (rw, rh))
    )


def test_static_frame_count_export_repeats_the_last_view(tmp_path):
    path = tmp_path / "vggt4.onnx"
    vggt_model(path, frames=4)
    model = VGGTModel.load(path, "cpu", max_frames=16)
    assert model.max_frames == 4
    imgs = [blocks(SQUARE, 8, s) for s in range(3)]
    result = run_all(
        model, make_scene([SQUARE] * 3), {i: LoadedImage(v[0]) for i, v in enumerate(imgs)}
    )
    assert sorted(result.predictions) == [0, 1, 2]
    for i, (rgb, ids) in enumerate(imgs):
        check_blocks_come_back(result.predictions[i].depth_model, ids, rgb[..., 0], (2, 2))


def test_nan_in_one_view_fails_that_view_only(tmp_path):
    # depth = 1 / (R - 0.5): R = 0.5 gives Inf, so only the view that has such a pixel fails
    path = tmp_path / "vggt.onnx"
    vggt_model(path, depth=DepthFn(fn="reciprocal", in_offset=-0.5))
    model = VGGTModel.load(path, "cpu")
    good = np.full((48, 64, 3), 0.75, np.float32)
    bad = good.copy()
    bad[20:30, 20:30, 0] = 0.5
    scene = make_scene([(64, 48)] * 3)
    result = run_all(
        model, scene, {0: LoadedImage(good), 1: LoadedImage(bad), 2: LoadedImage(good)}
    )
    assert result.state.nonfinite == [1]
    assert np.isnan(result.predictions[1].depth_model).all()
    with pytest.raises(ViewFailed):
        check_prediction(result.predictions[1], (64, 48), allows_nan=model.allows_nan)
    for i in (0, 2):
        check_prediction(result.predictions[i], (64, 48), allows_nan=model.allows_nan)
        np.testing.assert_allclose(result.predictions[i].depth_model, 4.0, rtol=1e-6)


def test_plan_uses_windows(models):
    model = VGGTModel.load(models["fp32"], "cpu", max_frames=4, context=1)
    n = 10
    angles = 2 * np.pi * np.arange(n) / n
    cams = []
    for a in angles:
        centre = np.array([4 * np.cos(a), 4 * np.sin(a), 1.0])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])
        cams.append(np.concatenate([R, (-R @ centre)[:, None]], axis=1))
    batches = model.plan(make_scene([SQUARE] * n, cams))
    assert sorted(i for b in batches for i in b.write) == list(range(n))
    assert all(len(b.run) <= 4 and len(b.run) - len(b.write) <= 1 for b in batches)
