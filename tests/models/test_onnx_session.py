"""ONNX sessions: pre-load checks, providers and fallback, contracts, float16, weights provenance."""

from __future__ import annotations

import hashlib
import os

import numpy as np
import onnxruntime as ort
import pytest

from priorbake.errors import InputError, ShapeError
from priorbake.models.onnx import (
    DEVICES,
    TensorSpec,
    check_contract,
    open_session,
    providers_for,
    weights_info,
)
from tests.support.onnx_builders import OutputSlice, channel_model, da2_model

DA2_INPUT = TensorSpec("image", ("image", "pixel_values"), (4,))
DA2_OUTPUT = TensorSpec("depth", ("depth", "predicted_depth"), (3, 4))


def test_weights_missing(tmp_path):
    path = tmp_path / "models" / "depth-anything-v2.onnx"
    with pytest.raises(InputError) as exc:
        open_session(path, "cpu")
    assert str(exc.value) == (
        f"weights not found: {path}; put the ONNX file there or pass --weights (see `priorbake models --guide`)"
    )


def test_not_onnx(tmp_path):
    path = tmp_path / "model.onnx"
    path.write_text("this is a text file, not a protobuf\n")
    with pytest.raises(InputError) as exc:
        open_session(path, "cpu")
    msg = str(exc.value)
    assert msg.startswith(f"{path} is not an ONNX model: ")
    assert "\n" not in msg


def test_empty_file_is_not_onnx(tmp_path):
    path = tmp_path / "model.onnx"
    path.write_bytes(b"")
    with pytest.raises(InputError, match="is not an ONNX model: it has no graph"):
        open_session(path, "cpu")


def test_missing_external_data(tmp_path):
    path = tmp_path / "da2.onnx"
    da2_model(path, external_data=True)
    data = tmp_path / "da2.onnx_data"
    assert data.is_file()
    data.unlink()
    with pytest.raises(InputError) as exc:
        open_session(path, "cpu")
    assert str(exc.value) == (
        f"da2.onnx keeps its weights in da2.onnx_data, which is missing: put {data} "
        f"beside da2.onnx (see `priorbake models --guide`)"
    )


def test_truncated_external_data(tmp_path):
    path = tmp_path / "da2.onnx"
    da2_model(path, external_data=True)
    data = tmp_path / "da2.onnx_data"
    size = data.stat().st_size
    data.write_bytes(data.read_bytes()[: size - 4])
    with pytest.raises(InputError) as exc:
        open_session(path, "cpu")
    assert str(exc.value) == (
        f"{data} is truncated: da2.onnx needs {size} bytes, the file has {size - 4}; "
        f"download or export it again"
    )


def test_external_data_model_runs(tmp_path):
    path = tmp_path / "da2.onnx"
    da2_model(path, external_data=True, scale=2.0, offset=1.0)
    model = open_session(path, "cpu")
    x = np.full((1, 3, 14, 28), 0.5, np.float32)
    out = model.run({"image": x})["depth"]
    # 2 * (0.5 * std_R + mean_R) + 1
    np.testing.assert_allclose(out, 2 * (0.5 * 0.229 + 0.485) + 1, rtol=1e-6)


def test_unknown_device(tmp_path):
    path = tmp_path / "m.onnx"
    da2_model(path)
    with pytest.raises(InputError) as exc:
        open_session(path, "gpu")
    assert str(exc.value) == (
        "--device 'gpu' is not one of auto, cpu, cuda, tensorrt, coreml, dml; pick one of those"
    )


def test_provider_lists():
    assert providers_for("cpu") == ["CPUExecutionProvider"]
    assert providers_for("cuda") == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert providers_for("tensorrt")[0] == "TensorrtExecutionProvider"
    assert providers_for("coreml")[0] == "CoreMLExecutionProvider"
    assert providers_for("dml")[0] == "DmlExecutionProvider"
    auto = providers_for("auto")
    assert auto[-1] == "CPUExecutionProvider"
    assert set(auto) <= set(ort.get_available_providers())
    assert set(DEVICES) == {"auto", "cpu", "cuda", "tensorrt", "coreml", "dml"}


def test_unavailable_device_falls_back_to_cpu(tmp_path):
    # a device this onnxruntime build lacks (CUDA here; DirectML or CoreML on a CUDA build)
    available = ort.get_available_providers()
    device, provider = next(
        (d, p)
        for d, p in (
            ("cuda", "CUDAExecutionProvider"),
            ("dml", "DmlExecutionProvider"),
            ("coreml", "CoreMLExecutionProvider"),
        )
        if p not in available
    )
    path = tmp_path / "m.onnx"
    da2_model(path)
    model = open_session(path, device)
    assert model.provider == "CPUExecutionProvider"
    assert model.requested == [provider, "CPUExecutionProvider"]
    assert model.fallback_message == (
        f"{device} requested but {provider} is not available: running on CPUExecutionProvider"
    )
    # and it runs
    out = model.run({"image": np.zeros((1, 3, 14, 14), np.float32)})
    assert out["depth"].shape == (1, 14, 14)


def test_auto_takes_the_best_available(tmp_path):
    path = tmp_path / "m.onnx"
    da2_model(path)
    model = open_session(path, "auto")
    assert model.provider == providers_for("auto")[0]
    assert model.fallback_message is None


def test_cpu_has_no_fallback(tmp_path):
    path = tmp_path / "m.onnx"
    da2_model(path)
    model = open_session(path, "cpu", threads=1)
    assert model.provider == "CPUExecutionProvider"
    assert model.fallback_message is None
    attrs = model.runtime_attrs()
    assert attrs == {
        "onnxruntime": ort.__version__,
        "provider": "CPUExecutionProvider",
        "providers_requested": ["CPUExecutionProvider"],
        "opset": 17,
    }


def test_tensor_info(tmp_path):
    path = tmp_path / "m.onnx"
    da2_model(
        path,
        input_name="pixel_values",
        output_name="predicted_depth",
        static=(518, 518),
        out_rank=4,
    )
    model = open_session(path, "cpu")
    info = model.inputs["pixel_values"]
    assert info.shape == (1, 3, 518, 518)
    assert info.dtype == np.float32
    assert info.describe() == "pixel_values [1,3,518,518] float32"
    out = model.outputs["predicted_depth"]
    assert out.shape == (1, 1, 518, 518) and out.rank == 4

    dyn = tmp_path / "dyn.onnx"
    da2_model(dyn)
    d = open_session(dyn, "cpu")
    assert d.inputs["image"].shape == ("batch", 3, "height", "width")
    assert d.outputs["depth"].describe() == "depth [batch,height,width] float32"


def test_fp16_model_gets_fp16_and_returns_fp32(tmp_path):
    path = tmp_path / "fp16.onnx"
    da2_model(path, fp16=True)
    model = open_session(path, "cpu")
    assert model.inputs["image"].dtype == np.float16
    assert model.outputs["depth"].dtype == np.float16
    x = np.linspace(-2, 2, 3 * 14 * 28, dtype=np.float32).reshape(1, 3, 14, 28)
    out = model.run({"image": x})["depth"]  # float32 feed, cast to float16 inside run
    assert out.dtype == np.float32
    x16 = x.astype(np.float16).astype(np.float32)
    expected = (x16[:, 0] * 0.229 + 0.485).astype(np.float16).astype(np.float32)
    np.testing.assert_allclose(out, expected, rtol=2e-3, atol=2e-3)


def test_run_checks_feeds_and_times(tmp_path):
    path = tmp_path / "m.onnx"
    da2_model(path, static=(28, 14))
    model = open_session(path, "cpu")
    assert model.seconds_in_run == 0.0
    model.run({"image": np.zeros((1, 3, 14, 28), np.float32)})
    model.run({"image": np.zeros((1, 3, 14, 28), np.float64)})  # cast to float32
    assert model.runs == 2 and model.seconds_in_run > 0.0
    with pytest.raises(ShapeError) as exc:
        model.run({"image": np.zeros((1, 3, 28, 28), np.float32)})
    assert (
        str(exc.value) == "m.onnx: input image [1,3,14,28] float32 fed shape [1, 3, 28, 28] float32"
    )
    with pytest.raises(ShapeError, match="no input named 'pixel_values'"):
        model.run({"pixel_values": np.zeros((1, 3, 14, 28), np.float32)})


def test_contract_found_by_name_in_both_conventions(tmp_path):
    for inp, out, rank in (("image", "depth", 3), ("pixel_values", "predicted_depth", 4)):
        path = tmp_path / f"{inp}.onnx"
        da2_model(path, input_name=inp, output_name=out, out_rank=rank)
        roles = check_contract(open_session(path, "cpu"), [DA2_INPUT], [DA2_OUTPUT])
        assert roles == {"image": inp, "depth": out}


def test_contract_outputs_by_name_not_position(tmp_path):
    path = tmp_path / "two.onnx"
    channel_model(
        path,
        outputs=[
            OutputSlice("features", (0, 3)),
            OutputSlice("depth", (1, 2), squeeze=True),
        ],
    )
    model = open_session(path, "cpu")
    assert list(model.outputs) == ["features", "depth"]
    assert check_contract(model, [DA2_INPUT], [DA2_OUTPUT]) == {"image": "image", "depth": "depth"}


def test_contract_mismatch_lists_expected_and_found(tmp_path):
    path = tmp_path / "other.onnx"
    channel_model(
        path,
        input_name="input",
        outputs=[OutputSlice("out", (0, 1), squeeze=True)],
        batch=1,
        height=14,
        width=14,
    )
    with pytest.raises(InputError) as exc:
        check_contract(
            open_session(path, "cpu"), [DA2_INPUT], [DA2_OUTPUT], contract="depth-anything-v2"
        )
    assert str(exc.value) == (
        f"{path} does not match the depth-anything-v2 contract: "
        "input image: expected name image|pixel_values, rank 4, dtype float32|float16; no such name; "
        "output depth: expected name depth|predicted_depth, rank 3|4, dtype float32|float16; no such name. "
        "The file has inputs: input [1,3,14,14] float32; outputs: out [1,14,14] float32"
    )


def test_contract_wrong_rank_and_dtype(tmp_path):
    path = tmp_path / "nchw.onnx"
    channel_model(path, outputs=[OutputSlice("depth", (0, 3))], fp16=True)
    with pytest.raises(InputError) as exc:
        check_contract(
            open_session(path, "cpu"),
            [TensorSpec("image", ("image",), (4,), ("float32",))],
            [DA2_OUTPUT],
        )
    msg = str(exc.value)
    assert "input image: expected name image, rank 4, dtype float32; image has dtype float16" in msg
    # rank 4 is accepted for depth, so only the input fails
    assert "output depth" not in msg
    assert msg.endswith(
        "The file has inputs: image [1,3,height,width] float16; outputs: depth [1,3,height,width] float16"
    )


def test_contract_rank_mismatch(tmp_path):
    path = tmp_path / "rank.onnx"
    channel_model(path, outputs=[OutputSlice("depth", (0, 3))])
    with pytest.raises(InputError) as exc:
        check_contract(
            open_session(path, "cpu"), [DA2_INPUT], [TensorSpec("depth", ("depth",), (3,))]
        )
    assert (
        "output depth: expected name depth, rank 3, dtype float32|float16; depth has rank 4."
        in str(exc.value)
    )


def test_weights_info_sha_stable_and_cached(tmp_path):
    path = tmp_path / "w.onnx"
    da2_model(path, external_data=True)
    data = tmp_path / "w.onnx_data"
    expected = hashlib.sha256(path.read_bytes() + data.read_bytes()).hexdigest()
    info = weights_info(path)
    assert info == {
        "file": "w.onnx",
        "sha256": expected,
        "bytes": path.stat().st_size + data.stat().st_size,
    }
    assert weights_info(path) == info
    # keyed on (path, mtime, size): rewriting the same bytes with the old mtime
    # is served from the cache; touching the file recomputes
    st = data.stat()
    blob = bytearray(data.read_bytes())
    blob[-1] ^= 0xFF
    data.write_bytes(bytes(blob))
    os.utime(data, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert weights_info(path)["sha256"] == expected
    os.utime(data, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    changed = weights_info(path)["sha256"]
    assert changed == hashlib.sha256(path.read_bytes() + bytes(blob)).hexdigest() != expected


def test_weights_info_without_external_data(tmp_path):
    path = tmp_path / "single.onnx"
    da2_model(path)
    info = weights_info(path)
    assert info["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert info["bytes"] == path.stat().st_size


def test_pool_threads_stop_spinning_after_a_run(tmp_path):
    """onnxruntime's pool threads would spin between the runs of a bake, taking the
    decode and writer threads' CPU (~45 ms a view, bench/bench_bake.py)."""
    path = tmp_path / "m.onnx"
    da2_model(path)
    model = open_session(path, "cpu")
    options = model.session.get_session_options()
    assert options.get_session_config_entry("session.force_spinning_stop") == "1"
