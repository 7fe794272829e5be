"""onnxfile.quick_summary: the pre-load checks' facts without parsing the weights, never
different from what protobuf's parse gives (and None whenever it cannot be sure)."""

from __future__ import annotations

import random
import sys

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from priorbake.errors import InputError
from priorbake.models import onnx as ponnx
from priorbake.models.onnxfile import quick_summary
from tests.support.onnx_builders import da2_model, stablenormal_model
from tests.support.vggt_builders import vggt_model


def _parsed(path):
    """What the protobuf path gives: (opset, refs), or None where it refuses the file."""
    try:
        proto = ponnx._load_proto(path)
        return ponnx._opset(proto), ponnx._external_refs(proto)
    except (InputError, ValueError):  # ValueError: an offset that is not a number
        return None


def _subgraph_model(path):
    """An If node whose branches hold initializers kept as external data."""

    def branch(name, value):
        const = numpy_helper.from_array(np.full((4,), value, np.float32), f"{name}_c")
        node = helper.make_node("Identity", [f"{name}_c"], [f"{name}_out"])
        out = helper.make_tensor_value_info(f"{name}_out", onnx.TensorProto.FLOAT, [4])
        return helper.make_graph([node], name, [], [out], initializer=[const])

    node = helper.make_node("If", ["cond"], ["y"], then_branch=branch("a", 1.0),
                            else_branch=branch("b", 2.0))  # fmt: skip
    graph = helper.make_graph(
        [node], "g", [helper.make_tensor_value_info("cond", onnx.TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [4])],
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17),
                                                    helper.make_opsetid("ai.onnx.ml", 3)])  # fmt: skip
    onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location="sub.onnx_data", size_threshold=0)  # fmt: skip


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("onnx")
    paths = [root / "da2.onnx", root / "da2x.onnx", root / "sn.onnx", root / "vggt.onnx",
             root / "sub.onnx"]  # fmt: skip
    da2_model(paths[0], scale=2.0)
    da2_model(paths[1], external_data=True, fp16=True)
    stablenormal_model(paths[2])
    vggt_model(paths[3], external_data=True)
    _subgraph_model(paths[4])
    return paths


def test_the_models_priorbake_opens_are_read_without_protobuf(models):
    for path in models:
        quick = quick_summary(path)
        assert quick is not None, path.name
        assert quick == _parsed(path), path.name
    assert quick_summary(models[4])[1] == {"sub.onnx_data": 32}


def test_damaged_files_are_never_read_differently(models, tmp_path):
    rng = random.Random(0)
    checked = sure = skipped = 0
    for source in models:
        blob = source.read_bytes()
        for k in range(150):
            data = bytearray(blob)
            if k % 3 == 0:
                data = data[: rng.randrange(len(data))]
            else:
                for _ in range(rng.randrange(1, 4)):
                    data[rng.randrange(len(data))] = rng.randrange(256)
            path = tmp_path / f"m{k}.onnx"
            path.write_bytes(bytes(data))
            quick = quick_summary(path)
            parsed = _parsed(path)
            if quick is not None and parsed is not None:
                assert quick == parsed, (source.name, k)
                sure += 1
            elif quick is not None:
                # Damage inside a record the walk skips: onnxruntime refuses the file, and
                # the refusal is protobuf's, word for word, as when it was parsed first.
                with pytest.raises(InputError) as parse_error:
                    ponnx._load_proto(path)
                with pytest.raises(InputError) as open_error:
                    ponnx.open_session(path, "cpu")
                assert str(open_error.value) == str(parse_error.value)
                skipped += 1
            checked += 1
    assert checked == 750 and sure > 50  # a flipped weight byte is still read without protobuf
    assert skipped > 0


def test_refusals_keep_protobuf_s_messages(tmp_path):
    for name, data in (("empty", b""), ("junk", b"\xff" * 64), ("text", b"not onnx at all")):
        path = tmp_path / f"{name}.onnx"
        path.write_bytes(data)
        assert quick_summary(path) is None
        with pytest.raises(InputError, match="is not an ONNX model"):
            ponnx.open_session(path, "cpu")


def test_opening_a_model_does_not_import_protobuf(models, tmp_path):
    import subprocess

    code = (
        "import sys\n"
        "from priorbake.models.onnx import open_session, weights_info\n"
        f"open_session({str(models[1])!r}, 'cpu'); weights_info({str(models[1])!r})\n"
        "print(sorted(m for m in sys.modules if m.startswith(('google.protobuf', 'onnx.'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_sha256_started_ahead_is_the_one_weights_info_records(models, monkeypatch):
    from priorbake.models import onnxfile

    for path in (models[0], models[1]):  # the second keeps its weights in external data
        monkeypatch.setattr(onnxfile, "_AHEAD", {})  # what other tests' refused runs left
        ponnx._SHA_CACHE.clear()
        expected = ponnx.weights_info(path)
        ponnx._SHA_CACHE.clear()
        ponnx.hash_weights_ahead(path)
        assert len(onnxfile._AHEAD) == 1
        monkeypatch.setattr(onnxfile, "sha256_files", lambda files: pytest.fail("hashed again"))
        assert ponnx.weights_info(path) == expected
        assert onnxfile._AHEAD == {}
        monkeypatch.undo()
    ponnx._SHA_CACHE.clear()


def test_nothing_is_hashed_ahead_for_a_file_the_checks_will_refuse(tmp_path, monkeypatch):
    from priorbake.models import onnxfile

    monkeypatch.setattr(onnxfile, "_AHEAD", {})
    (tmp_path / "junk.onnx").write_bytes(b"\xff" * 64)
    for path in (tmp_path / "missing.onnx", tmp_path / "junk.onnx"):
        ponnx.hash_weights_ahead(path)
        assert onnxfile._AHEAD == {}
