"""What a whole `priorbake run` process imports: nothing that a bake of a built-in spec
model does not use (each import is fixed cost against a plain onnxruntime script)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.support.onnx_builders import da2_model
from tests.support.paths import REPO
from tests.support.scenes import write_colmap_scene

#: Used by other commands or only on a refusal: jsonschema words schema errors,
#: protobuf parses a model the wire walk is unsure of (models/onnxfile.py).
NOT_IMPORTED = ("jsonschema", "google.protobuf", "onnx", "scipy", "torch", "ray", "submitit")

RUN = """
import json, sys
from priorbake.cli import main
try:
    main(sys.argv[1:], prog_name="priorbake", standalone_mode=False)
finally:
    print(json.dumps(sorted(sys.modules)))
"""


def test_a_bake_imports_only_what_it_uses(tmp_path):
    write_colmap_scene(tmp_path / "scene", n_views=1, image_mode="inverse_depth")
    da2_model(tmp_path / "m.onnx", scale=2.0, offset=0.3)
    args = ["run", "--model", "depth-anything-v2", "--weights", str(tmp_path / "m.onnx"),
            "--scene", str(tmp_path / "scene"), "--cache-dir", str(tmp_path / "cache")]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [sys.executable, "-c", RUN, *args], capture_output=True, text=True, env=env, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    modules = json.loads(done.stdout.strip().splitlines()[-1])
    assert "priorbake.bake.pipeline" in modules  # it did bake
    unused = [m for m in modules if any(m == n or m.startswith(f"{n}.") for n in NOT_IMPORTED)]
    assert unused == []
    # The other commands, and the work-unit planner of a dataset run.
    commands = [m for m in modules if m.startswith(("priorbake.cli.", "priorbake.distributed"))]
    assert sorted(commands) == [
        "priorbake.cli.common",
        "priorbake.cli.run",
        "priorbake.cli.scaleout",
    ]
