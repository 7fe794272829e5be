"""Single-view models from specs: Depth-Anything V2, StableNormal, every output kind, bad specs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from priorbake.bake.pipeline import prior_attrs
from priorbake.errors import InputError
from priorbake.geometry.cameras import pixel_rays
from priorbake.models.base import Batch, DepthKind
from priorbake.models.preprocess import InputPolicy, plan_input
from priorbake.models.registry import load_model
from priorbake.models.spec.model import (
    SpecModel,
    builtin_specs,
    frame_to_opencv,
    load_spec,
    parse_spec,
)
from priorbake.scene.images import LoadedImage
from priorbake.scene.types import Scene, View
from tests.support.onnx_builders import (
    IMAGENET_MEAN,
    OutputSlice,
    channel_model,
    constant_model,
    da2_model,
    stablenormal_model,
)

W, H = 40, 30


def _K(w=W, h=H, f=35.0):
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], np.float64)


def _ramp_image(w=W, h=H):
    """R = 0.1 + 0.02 * col (linear in the column), G and B constant."""
    rgb = np.empty((h, w, 3), np.float32)
    rgb[..., 0] = 0.1 + 0.02 * np.arange(w, dtype=np.float32)[None, :]
    rgb[..., 1] = 0.3
    rgb[..., 2] = 0.7
    return rgb


def _look_at(center, target, up=(0.0, 0.0, 1.0)):
    """OpenCV cam_from_world (3, 4) of a camera at ``center`` looking at ``target``."""
    c = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ c)[:, None]], axis=1)


def _scene(tmp_path, cams, size=(W, H)):
    views = [
        View(
            name=f"{i:04d}.png",
            image_path=tmp_path / f"{i:04d}.png",
            size=size,
            K=_K(*size),
            cam_from_world=c,
        )
        for i, c in enumerate(cams)
    ]
    return Scene(id="test/plane", layout="blender", root=tmp_path, image_dir=tmp_path, views=views)


def _angle_deg(a, b):
    """Angle between unit vectors, from the chord (arccos of a float32 dot is too coarse near 0)."""
    chord = np.linalg.norm(a.astype(np.float64) - b, axis=-1)
    return np.degrees(2 * np.arcsin(np.clip(chord / 2, 0.0, 1.0)))


def _write_spec(tmp_path, text, name="user.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


USER_INPUT = """
spec_version = 1
name = "user-model"
kind = "monocular"

[input]
names = ["image"]
{input_extra}

[input.size]
mode = "{mode}"
short_side = 28
multiple_of = 14
"""


def _user_spec(tmp_path, outputs: str, *, input_extra="", mode="resize"):
    return _write_spec(tmp_path, USER_INPUT.format(input_extra=input_extra, mode=mode) + outputs)


# --------------------------------------------------------------------------- built-in specs


def test_builtin_specs_parse():
    assert builtin_specs() == ["depth-anything-v2", "depth-anything-v2-metric", "stablenormal"]
    da2 = load_spec("depth-anything-v2")
    assert da2.depth_kind == "disparity"
    assert load_spec("depth-anything-v2-metric").depth_kind == "metric"
    sn = load_spec("stablenormal")
    assert sn.depth_kind == "none"
    assert sn.output("normal").frame == "x_left_y_up_z_viewer"
    assert da2.policy.mean == IMAGENET_MEAN


def test_frames():
    np.testing.assert_array_equal(frame_to_opencv("x_left_y_up_z_viewer"), [-1, -1, -1])
    np.testing.assert_array_equal(frame_to_opencv("opencv"), [1, 1, 1])
    np.testing.assert_array_equal(frame_to_opencv("opengl"), [1, -1, -1])
    np.testing.assert_array_equal(frame_to_opencv("x_right_y_up_z_forward"), [1, -1, 1])


def test_da2_dynamic_size_policy():
    policy = load_spec("depth-anything-v2").policy
    dyn = ("height", "width")
    # the upstream resize: short side to 518, the long side rounded to a multiple of 14
    assert plan_input(policy, dyn, (1600, 1200)).net_size == (686, 518)
    assert plan_input(policy, dyn, (1200, 1600)).net_size == (518, 686)
    assert plan_input(policy, dyn, (800, 800)).net_size == (518, 518)
    assert plan_input(policy, dyn, (W, H)).net_size == (686, 518)
    # a static export is used at its own size, stretched
    assert plan_input(policy, (518, 518), (1600, 1200)).net_size == (518, 518)
    sn = load_spec("stablenormal").policy
    assert plan_input(sn, dyn, (1600, 1200)).net_size == (768, 576)
    assert plan_input(sn, dyn, (1000, 1000)).net_size == (768, 768)


def test_pad_policy():
    p = InputPolicy(mode="pad", long_side=64, multiple_of=16)
    plan = plan_input(p, ("h", "w"), (40, 30))
    assert plan.net_size == (64, 48) and plan.content == (0, 0, 64, 48)
    plan = plan_input(p, ("h", "w"), (40, 25))
    assert plan.net_size == (64, 48) and plan.content == (0, 4, 64, 40)
    fixed = plan_input(p, (64, 64), (40, 30))
    assert fixed.net_size == (64, 64) and fixed.content == (0, 8, 64, 48) and fixed.padded


@pytest.mark.parametrize(
    "input_name,output_name,out_rank",
    [
        ("image", "depth", 3),
        ("pixel_values", "predicted_depth", 4),
        ("image", "depth", 4),
        ("pixel_values", "predicted_depth", 3),
    ],
)
def test_da2_dynamic_both_conventions(tmp_path, input_name, output_name, out_rank):
    path = tmp_path / "da2.onnx"
    da2_model(path, input_name=input_name, output_name=output_name, out_rank=out_rank)
    model = SpecModel.load("depth-anything-v2", path, "cpu")
    assert (model.name, model.kind, model.depth_kind) == (
        "depth-anything-v2",
        "monocular",
        "disparity",
    )
    assert model.roles == {"image": input_name, "depth": output_name}
    rgb = _ramp_image()
    pred = model.predict(rgb, _K())
    assert pred.depth_model.shape == (H, W) and pred.depth_model.dtype == np.float32
    assert pred.normal is None and pred.confidence_raw is None
    # The model un-normalises R: (x - mean) / std then * std + mean. Up to 686x518
    # with OpenCV's bicubic (a = -0.75, which reproduces constants but a ramp only
    # to ~5e-5 here) and back with bilinear, away from the two border columns
    # on each side that the clamped cubic taps touch.
    np.testing.assert_allclose(pred.depth_model[:, 2:-2], rgb[:, 2:-2, 0], rtol=0, atol=1e-4)
    flat = model.predict(np.full((H, W, 3), 0.3, np.float32), _K()).depth_model
    np.testing.assert_allclose(flat, 0.3, rtol=0, atol=1e-6)


def test_a_model_is_a_context_manager_that_closes_its_session(tmp_path):
    path = tmp_path / "da2.onnx"
    da2_model(path)
    with load_model("depth-anything-v2", weights=path) as model:
        assert model.session.session is not None
        model.predict(_ramp_image(), _K())
    assert model.session.session is None


def test_da2_unnormalisation_is_exact(tmp_path):
    """Network size == view size, so nothing is resampled: output == R to float32 rounding."""
    path = tmp_path / "da2.onnx"
    da2_model(path)
    spec = load_spec("depth-anything-v2")
    small = dataclasses.replace(spec, policy=dataclasses.replace(spec.policy, short_side=28))
    model = SpecModel.load(small, path, "cpu")
    rng = np.random.default_rng(0)
    rgb = rng.random((28, 42, 3), dtype=np.float32)
    assert model.input_plan((42, 28)).net_size == (42, 28)
    pred = model.predict(rgb, _K(42, 28))
    np.testing.assert_allclose(pred.depth_model, rgb[..., 0], rtol=0, atol=1e-6)


def test_da2_static_518(tmp_path):
    path = tmp_path / "da2_static.onnx"
    da2_model(path, static=(518, 518), scale=3.0, offset=0.5)
    model = SpecModel.load("depth-anything-v2", path, "cpu")
    assert model.static_input_size == (518, 518)
    assert model.attrs()["preprocess"]["input_size"] == [518, 518]
    pred = model.predict(np.full((H, W, 3), 0.4, np.float32), _K())
    assert pred.depth_model.shape == (H, W)
    np.testing.assert_allclose(pred.depth_model, 3.0 * 0.4 + 0.5, rtol=0, atol=1e-6)


def test_da2_static_output_resampled_pixel_exactly(tmp_path):
    """A static 518x518 export whose depth is a ramp in normalised network coordinates,
    d = 1 + 2 u + 3 v at pixel centres: the view's pixel centres must read exactly
    d = 1 + 2 (j + 0.5) / W + 3 (i + 0.5) / H (the stretch maps centres onto centres)."""
    n = 518
    c = (np.arange(n, dtype=np.float64) + 0.5) / n
    ramp = (1 + 2 * c[None, :] + 3 * c[:, None]).astype(np.float32)[None]
    path = tmp_path / "ramp.onnx"
    constant_model(path, outputs={"depth": ramp}, height=n, width=n)
    model = SpecModel.load("depth-anything-v2", path, "cpu")
    d = model.predict(np.zeros((H, W, 3), np.float32), _K()).depth_model
    j = (np.arange(W) + 0.5) / W
    i = (np.arange(H) + 0.5) / H
    np.testing.assert_allclose(d, 1 + 2 * j[None, :] + 3 * i[:, None], rtol=0, atol=2e-6)


def test_da2_fp16(tmp_path):
    path = tmp_path / "da2_fp16.onnx"
    da2_model(path, input_name="pixel_values", output_name="predicted_depth", fp16=True)
    model = SpecModel.load("depth-anything-v2", path, "cpu")
    assert model.attrs()["preprocess"]["input_dtype"] == "float16"
    rgb = _ramp_image()
    pred = model.predict(rgb, _K())
    assert pred.depth_model.dtype == np.float32
    # float16 has an 11-bit significand: ~5e-4 relative on inputs and output
    np.testing.assert_allclose(pred.depth_model[:, 2:-2], rgb[:, 2:-2, 0], rtol=2e-3, atol=2e-3)


def test_da2_external_data(tmp_path):
    path = tmp_path / "da2_ext.onnx"
    da2_model(path, external_data=True, scale=2.0)
    model = SpecModel.load("depth-anything-v2", path, "cpu")
    rgb = np.full((H, W, 3), 0.25, np.float32)
    pred = model.predict(rgb, _K())
    np.testing.assert_allclose(pred.depth_model, 0.5, rtol=0, atol=1e-6)
    assert (
        model.attrs()["weights"]["bytes"]
        == path.stat().st_size + (tmp_path / "da2_ext.onnx_data").stat().st_size
    )


def test_da2_metric_same_model(tmp_path):
    path = tmp_path / "da2m.onnx"
    da2_model(path, scale=10.0)
    model = SpecModel.load("depth-anything-v2-metric", path, "cpu")
    assert (model.name, model.depth_kind) == ("depth-anything-v2-metric", "metric")
    pred = model.predict(np.full((H, W, 3), 0.5, np.float32), _K())
    np.testing.assert_allclose(pred.depth_model, 5.0, rtol=1e-6)


def test_da2_attrs_and_run(tmp_path):
    path = tmp_path / "da2.onnx"
    da2_model(path, input_name="pixel_values", output_name="predicted_depth")
    model = SpecModel.load("depth-anything-v2", path, "cpu")
    attrs = model.attrs()
    json.dumps(attrs)  # serialisable
    assert attrs["model"] == "depth-anything-v2"
    assert attrs["outputs"] == {"depth": "predicted_depth"}
    assert attrs["weights"]["file"] == "da2.onnx" and len(attrs["weights"]["sha256"]) == 64
    assert attrs["runtime"]["provider"] == "CPUExecutionProvider"
    assert attrs["preprocess"]["short_side"] == 518 and attrs["preprocess"]["multiple_of"] == 14
    assert attrs["preprocess"]["input_size"] is None  # dynamic: from each view's size
    assert attrs["options"]["spec"] == "depth-anything-v2"
    assert model.attrs() == attrs

    scene = _scene(tmp_path, [_look_at((0, -3, 1), (0, 0, 0)), _look_at((1, -3, 1), (0, 0, 0))])
    images = {
        0: LoadedImage(np.full((H, W, 3), 0.2, np.float32)),
        1: LoadedImage(np.full((H, W, 3), 0.6, np.float32)),
    }
    batch = Batch(run=[0, 1], write=[0, 1])
    result = model.finish(
        scene, batch, model.run(scene, batch, model.prepare(scene, batch, images))
    )
    assert sorted(result.predictions) == [0, 1]
    np.testing.assert_allclose(result.predictions[0].depth_model, 0.2, atol=1e-6)
    np.testing.assert_allclose(result.predictions[1].depth_model, 0.6, atol=1e-6)
    assert result.seconds_in_model > 0


def test_da2_contract_mismatch(tmp_path):
    path = tmp_path / "wrong.onnx"
    channel_model(path, input_name="input", outputs=[OutputSlice("out", squeeze=True)])
    with pytest.raises(InputError) as exc:
        SpecModel.load("depth-anything-v2", path, "cpu")
    assert str(exc.value) == (
        f"{path} does not match the depth-anything-v2 spec (depth-anything-v2) contract: "
        "input image: expected name image|pixel_values, rank 4, dtype float32|float16; no such name; "
        "output depth: expected name depth|predicted_depth, rank 3|4, dtype float32|float16; no such name. "
        "The file has inputs: input [1,3,height,width] float32; outputs: out [1,height,width] float32"
    )


# --------------------------------------------------------------------------- StableNormal


def _plane_cameras():
    """Cameras above the ground plane z = 0, looking at points on it from several sides."""
    return [
        _look_at((0.0, -3.0, 2.0), (0.0, 0.0, 0.0)),
        _look_at((2.5, 1.0, 1.5), (0.2, 0.1, 0.0)),
        _look_at((-1.0, 2.0, 3.0), (0.0, -0.3, 0.0)),
        _look_at((0.5, 0.3, 4.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)),
    ]


@pytest.mark.parametrize("fp16", [False, True])
def test_stablenormal_plane_to_opencv(tmp_path, fp16):
    path = tmp_path / "stablenormal.onnx"
    stablenormal_model(path, fp16=fp16)
    model = SpecModel.load("stablenormal", path, "cpu")
    assert (model.name, model.depth_kind) == ("stablenormal", "none")
    cams = _plane_cameras()
    scene = _scene(tmp_path, cams)
    n_world = np.array([0.0, 0.0, 1.0])  # faces every camera (all above the plane)
    images, expected = {}, {}
    for i, cam in enumerate(cams):
        n_cv = cam[:, :3] @ n_world
        n_sn = -n_cv  # StableNormal: x left, y up, z toward the viewer
        images[i] = LoadedImage(np.broadcast_to((n_sn + 1) / 2, (H, W, 3)).astype(np.float32))
        expected[i] = n_cv
    batch = Batch(run=list(range(len(cams))), write=list(range(len(cams))))
    result = model.finish(scene, batch, model.run(scene, batch, images))
    for i in range(len(cams)):
        n = result.predictions[i].normal
        assert n.shape == (H, W, 3) and n.dtype == np.float32
        assert result.predictions[i].depth_model is None
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
        assert _angle_deg(n, expected[i]).max() < 0.1
        # facing the camera
        assert (np.sum(n * pixel_rays(_K(), (W, H)), axis=-1) < 0).all()


def test_stablenormal_flips_to_face_camera(tmp_path):
    path = tmp_path / "stablenormal.onnx"
    stablenormal_model(path)
    model = SpecModel.load("stablenormal", path, "cpu")
    cam = _plane_cameras()[0]
    n_cv = cam[:, :3] @ np.array([0.0, 0.0, 1.0])
    away = n_cv  # encoded as a StableNormal normal, this is -n_cv in OpenCV: facing away
    rgb = np.broadcast_to((away + 1) / 2, (H, W, 3)).astype(np.float32)
    n = model.predict(rgb, _K()).normal
    assert _angle_deg(n, n_cv).max() < 0.1


def test_stablenormal_static_model_resampled(tmp_path):
    """A static 128x64 export: stretched in, stretched back; a smooth normal field survives."""
    path = tmp_path / "sn_static.onnx"
    stablenormal_model(path, static=(128, 64))
    model = SpecModel.load("stablenormal", path, "cpu")
    assert model.input_plan((W, H)).net_size == (128, 64)
    # normals rotating linearly with the column, in the StableNormal frame
    theta = np.radians(10 + np.arange(W) * 0.5)
    n_cv = np.stack([np.sin(theta), np.zeros_like(theta), -np.cos(theta)], axis=-1)
    rgb = np.broadcast_to(((-n_cv + 1) / 2)[None], (H, W, 3)).astype(np.float32)
    n = model.predict(rgb, _K()).normal
    assert _angle_deg(n[:, 2:-2], n_cv[None, 2:-2]).max() < 0.1


# --------------------------------------------------------------------------- every output kind


@pytest.mark.parametrize(
    "kind,depth_kind",
    [("disparity", "disparity"), ("relative_depth", "relative"), ("metric_depth", "metric")],
)
def test_spec_depth_kinds(tmp_path, kind, depth_kind):
    path = tmp_path / "m.onnx"
    channel_model(path, outputs=[OutputSlice("pred", (2, 3), scale=4.0, offset=1.0, squeeze=True)])
    spec = _user_spec(
        tmp_path,
        f"""
[[outputs]]
names = ["depth", "pred"]
ranks = [3]
kind = "{kind}"
scale = 0.5
""",
    )
    model = SpecModel.load(spec, path, "cpu")
    assert (model.name, model.depth_kind) == ("user-model", depth_kind)
    assert model.depth_kind is DepthKind(depth_kind)
    # The cache stores the plain string, as before DepthKind existed.
    stored = prior_attrs(model)["depth"]["kind"]
    assert type(stored) is str and stored == depth_kind
    rgb = np.random.default_rng(1).random((28, 42, 3), dtype=np.float32)
    pred = model.predict(rgb, _K(42, 28))
    np.testing.assert_allclose(pred.depth_model, 0.5 * (4.0 * rgb[..., 2] + 1.0), rtol=1e-6)


@pytest.mark.parametrize("activation", ["none", "exp", "sigmoid", "1+exp"])
def test_spec_confidence_activations(tmp_path, activation):
    path = tmp_path / "m.onnx"
    channel_model(
        path,
        outputs=[
            OutputSlice("depth", (0, 1), squeeze=True),
            OutputSlice("conf", (1, 2), scale=6.0, offset=-3.0),  # [B,1,H,W]
        ],
    )
    spec = _user_spec(
        tmp_path,
        f"""
[[outputs]]
names = ["depth"]
ranks = [3]
kind = "relative_depth"

[[outputs]]
names = ["conf"]
ranks = [4]
kind = "confidence"
activation = "{activation}"
""",
    )
    model = SpecModel.load(spec, path, "cpu")
    rgb = np.random.default_rng(2).random((28, 42, 3), dtype=np.float32)
    pred = model.predict(rgb, _K(42, 28))
    x = 6.0 * rgb[..., 1].astype(np.float64) - 3.0
    expected = {
        "none": x,
        "exp": np.exp(x),
        "sigmoid": 1 / (1 + np.exp(-x)),
        "1+exp": 1 + np.exp(x),
    }[activation]
    assert pred.confidence_raw.dtype == np.float32
    np.testing.assert_allclose(pred.confidence_raw, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pred.depth_model, rgb[..., 0], atol=1e-7)
    assert model.attrs()["outputs"] == {"depth": "depth", "confidence": "conf"}


def test_spec_normal_opengl_unsigned_nhwc(tmp_path):
    """A normal output [B,H,W,3] in OpenGL axes encoded in [0,1]."""
    path = tmp_path / "m.onnx"
    channel_model(path, outputs=[OutputSlice("normals", (0, 3), layout="nhwc")])
    spec = _user_spec(
        tmp_path,
        """
[[outputs]]
names = ["normals"]
ranks = [4]
kind = "normal"
frame = "opengl"
encoding = "unsigned"
""",
    )
    model = SpecModel.load(spec, path, "cpu")
    assert model.depth_kind == "none"
    rng = np.random.default_rng(3)
    rgb = rng.random((28, 42, 3), dtype=np.float32)
    n = model.predict(rgb, _K(42, 28)).normal
    ref = (2.0 * rgb.astype(np.float64) - 1.0) * np.array([1.0, -1.0, -1.0])
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    rays = pixel_rays(_K(42, 28), (42, 28))
    ref = np.where((np.sum(ref * rays, axis=-1) > 0)[..., None], -ref, ref)
    assert _angle_deg(n, ref).max() < 0.01


def test_spec_bgr_range_nhwc_input(tmp_path):
    path = tmp_path / "m.onnx"
    channel_model(path, input_layout="nhwc", outputs=[OutputSlice("d", (0, 1), squeeze=True)])
    spec = _user_spec(
        tmp_path,
        """
[[outputs]]
names = ["d"]
ranks = [3]
kind = "relative_depth"
""",
        input_extra='layout = "nhwc"\nchannels = "bgr"\nrange = [0, 255]',
    )
    model = SpecModel.load(spec, path, "cpu")
    rgb = np.random.default_rng(4).random((28, 42, 3), dtype=np.float32)
    pred = model.predict(rgb, _K(42, 28))
    np.testing.assert_allclose(pred.depth_model, 255.0 * rgb[..., 2], rtol=1e-6)


def test_spec_pad_crops_exactly(tmp_path):
    """Static 64x64 input, pad mode: a 40x30 view is fitted to 64x48 and padded with 1.0;
    the crop must remove every padded row (any leak would show as values above 0.2)."""
    path = tmp_path / "m.onnx"
    channel_model(path, outputs=[OutputSlice("d", (0, 1), squeeze=True)], height=64, width=64)
    spec = _write_spec(
        tmp_path,
        """
name = "padded"
kind = "monocular"
[input]
names = ["image"]
[input.size]
mode = "pad"
long_side = 64
pad_value = 1.0
interpolation = "linear"
[[outputs]]
names = ["d"]
ranks = [3]
kind = "relative_depth"
""",
    )
    model = SpecModel.load(spec, path, "cpu")
    plan = model.input_plan((W, H))
    assert plan.content == (0, 8, 64, 48)
    pred = model.predict(np.full((H, W, 3), 0.2, np.float32), _K())
    np.testing.assert_allclose(pred.depth_model, 0.2, rtol=0, atol=1e-7)


def test_nan_output_does_not_crash(tmp_path):
    path = tmp_path / "nan.onnx"
    constant_model(
        path,
        outputs={
            "depth": np.full((1, 28, 42), np.nan, np.float32),
            "normal": np.full((1, 3, 28, 42), np.nan, np.float32),
        },
        height=28,
        width=42,
    )
    spec = _user_spec(
        tmp_path,
        """
[[outputs]]
names = ["depth"]
ranks = [3]
kind = "disparity"
[[outputs]]
names = ["normal"]
ranks = [4]
kind = "normal"
frame = "opencv"
""",
    )
    pred = SpecModel.load(spec, path, "cpu").predict(np.zeros((H, W, 3), np.float32), _K())
    assert pred.depth_model.shape == (H, W) and np.isnan(pred.depth_model).all()
    assert pred.normal.shape == (H, W, 3) and np.isnan(pred.normal).all()


# --------------------------------------------------------------------------- bad specs

GOOD = """
name = "m"
kind = "monocular"
[input]
names = ["image"]
[input.size]
long_side = 64
"""


def _bad(tmp_path, text):
    path = _write_spec(tmp_path, text, "bad.toml")
    with pytest.raises(InputError) as exc:
        load_spec(path)
    return str(exc.value).replace(str(path), "FILE")


def test_bad_spec_unknown_output_kind(tmp_path):
    msg = _bad(tmp_path, GOOD + '[[outputs]]\nnames = ["d"]\nranks = [3]\nkind = "foo"\n')
    assert msg == (
        "spec FILE: outputs[0].kind: 'foo' is not one of "
        "['disparity', 'relative_depth', 'metric_depth', 'normal', 'confidence']"
    )


def test_bad_spec_missing_name(tmp_path):
    msg = _bad(tmp_path, GOOD + '[[outputs]]\nranks = [3]\nkind = "disparity"\n')
    assert msg == "spec FILE: outputs[0]: 'names' is a required property"
    msg = _bad(
        tmp_path,
        GOOD.replace('name = "m"\n', "")
        + '[[outputs]]\nnames = ["d"]\nranks = [3]\nkind = "disparity"\n',
    )
    assert msg == "spec FILE: 'name' is a required property"


def test_bad_spec_wrong_rank(tmp_path):
    msg = _bad(tmp_path, GOOD + '[[outputs]]\nnames = ["d"]\nranks = [5]\nkind = "disparity"\n')
    assert msg == "spec FILE: outputs[0].ranks[0]: 5 is not one of [2, 3, 4]"
    msg = _bad(
        tmp_path,
        GOOD + '[[outputs]]\nnames = ["n"]\nranks = [2]\nkind = "normal"\nframe = "opencv"\n',
    )
    assert msg == "spec FILE: outputs[0].ranks[0]: 2 is not one of [3, 4]"


def test_bad_spec_semantics(tmp_path):
    out = '[[outputs]]\nnames = ["d"]\nranks = [3]\nkind = "disparity"\n'
    assert _bad(tmp_path, GOOD + out + out.replace("disparity", "metric_depth")) == (
        "spec FILE: outputs[1].kind: a second depth output ('metric_depth'); outputs[0] is already the depth"
    )
    assert _bad(
        tmp_path, GOOD.replace("long_side = 64", "long_side = 64\nshort_side = 32") + out
    ) == (
        "spec FILE: input.size: give exactly one of width and height, long_side, short_side "
        "(got long_side, short_side)"
    )
    assert _bad(tmp_path, GOOD + out + 'frame = "opencv"\n') == (
        "spec FILE: outputs[0].frame: not used by kind 'disparity' (only by normal)"
    )
    assert _bad(
        tmp_path,
        GOOD + '[[outputs]]\nnames = ["c"]\nranks = [3]\nkind = "confidence"\nactivation = "exp"\n',
    ) == (
        "spec FILE: outputs: needs a depth (disparity, relative_depth, metric_depth) or a normal output"
    )
    assert _bad(
        tmp_path, GOOD + '[[outputs]]\nnames = ["c"]\nranks = [3]\nkind = "confidence"\n'
    ) == ("spec FILE: outputs[0]: 'activation' is a required property")
    assert _bad(tmp_path, GOOD + out + "oops = 1\n").startswith(
        "spec FILE: outputs[0]: Additional properties"
    )
    assert _bad(tmp_path, "name = [\n").startswith("spec FILE: not valid TOML: ")


def test_unknown_builtin_and_missing_file(tmp_path):
    with pytest.raises(InputError) as exc:
        load_spec("marigold")
    assert str(exc.value) == (
        "unknown model 'marigold': built-in specs are depth-anything-v2, depth-anything-v2-metric, "
        "stablenormal; for another model pass its spec file with --spec FILE (see `priorbake models --guide`)"
    )
    with pytest.raises(InputError, match="spec file not found"):
        load_spec(tmp_path / "nope.toml")


def test_spec_rank_contract_against_file(tmp_path):
    """The spec accepts rank 3 only; a file with a [B,1,H,W] output is refused by name and rank."""
    path = tmp_path / "m.onnx"
    da2_model(path, out_rank=4)
    spec = _user_spec(tmp_path, '[[outputs]]\nnames = ["depth"]\nranks = [3]\nkind = "disparity"\n')
    with pytest.raises(InputError) as exc:
        SpecModel.load(spec, path, "cpu")
    assert (
        "output depth: expected name depth, rank 3, dtype float32|float16; depth has rank 4."
        in str(exc.value)
    )


def test_spec_from_dict():
    spec = parse_spec(
        {
            "name": "d",
            "kind": "monocular",
            "input": {"names": ["x"], "size": {"width": 28, "height": 14}},
            "outputs": [{"names": ["y"], "ranks": [3], "kind": "disparity"}],
        },
        source="inline",
    )
    assert spec.policy.width == 28 and spec.source == "inline"


def test_schema_file_is_valid():
    import jsonschema

    schema_path = Path(__file__).resolve().parents[2] / "schemas" / "model-spec.schema.json"
    jsonschema.Draft202012Validator.check_schema(json.loads(schema_path.read_text()))


def test_output_at_half_resolution(tmp_path):
    """An output at half the input resolution (2x2 average pooling, whose output pixel
    centres sit exactly on the half-resolution grid) is resized to the view correctly."""
    from onnx import helper

    from tests.support.onnx_builders import make_model

    path = tmp_path / "half.onnx"
    make_model(
        [("image", "float32", [1, 3, "h", "w"])],
        [("depth", "float32", [1, 1, "h2", "w2"])],
        [
            helper.make_node(
                "AveragePool", ["image"], ["pooled"], kernel_shape=[2, 2], strides=[2, 2]
            ),
            helper.make_node("ReduceMean", ["pooled"], ["depth"], axes=[1], keepdims=1),
        ],
        path=path,
    )
    spec = _user_spec(
        tmp_path, '[[outputs]]\nnames = ["depth"]\nranks = [4]\nkind = "relative_depth"\n'
    )
    model = SpecModel.load(spec, path, "cpu")
    rgb = np.broadcast_to(_ramp_image(42, 28)[..., :1], (28, 42, 3)).astype(np.float32)
    d = model.predict(rgb, _K(42, 28)).depth_model
    assert d.shape == (28, 42)
    np.testing.assert_allclose(d[:, 1:-1], rgb[:, 1:-1, 0], rtol=0, atol=1e-6)
