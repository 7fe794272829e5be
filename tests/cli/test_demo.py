"""`priorbake demo`: the whole job on a generated scene, with the issue's targets."""

from __future__ import annotations

import json

import cv2
from click.testing import CliRunner

from priorbake.cli import main


def test_demo_meets_its_targets(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--out", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "eval.json").read_text())
    scene = report["summary"]["planesweep"]
    # Targets of issue 6, on confident pixels (C > 0.5).
    assert scene["confident_fraction"] >= 0.5
    assert scene["abs_rel_confident"] <= 0.03
    assert scene["normal_median_confident"] <= 15.0
    assert scene["ause"] <= 0.5 * scene["ause_random"]
    assert "missed" not in result.output and result.output.count("(met)") == 4
    assert cv2.imread(str(out / "preview.png")) is not None
    assert cv2.imread(str(out / "sparsification.png")) is not None


def test_demo_bad_size():
    result = CliRunner().invoke(main, ["demo", "--size", "big"])
    assert result.exit_code == 2
    assert (
        result.output.strip().splitlines()[-1]
        == "Error: --size 'big': expected WIDTHxHEIGHT, e.g. 320x240"
    )


def test_demo_too_small_a_size_is_one_line(tmp_path):
    result = CliRunner().invoke(main, ["demo", "--size", "8x6", "--out", str(tmp_path / "d")])
    assert result.exit_code == 2, result.output
    assert result.output.strip().splitlines()[-1] == (
        "Error: --size 8x6: the demo's images need 16x16 pixels or more"
    )
    assert not (tmp_path / "d").exists()


def test_demo_with_a_monocular_model_ends_without_curves(tmp_path):
    """ "Any model `run` takes": one without confidence has no sparsification curve."""
    from tests.support.onnx_builders import da2_model

    da2_model(tmp_path / "da2.onnx", scale=2.0, offset=0.3)
    args = ["demo", "--model", "depth-anything-v2", "--weights", str(tmp_path / "da2.onnx")]
    result = CliRunner().invoke(
        main, [*args, "--out", str(tmp_path / "d"), "--views", "16", "--size", "64x48"]
    )
    assert result.exit_code == 0, result.output
    assert (
        "sparsification curves: none (the prior has no confidence to sparsify by)" in result.output
    )
    assert (tmp_path / "d" / "eval.json").is_file()
    assert not (tmp_path / "d" / "sparsification.png").exists()
