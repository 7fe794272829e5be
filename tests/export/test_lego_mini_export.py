"""Exports of a real NeRF-synthetic scene (lego_mini, 17 train + 8 test views, 800 px, r_N names)
loaded the way CMGS and dn-splatter load them. Skipped when the optional data is absent.

The plane-sweep prior is baked at --scale 0.25 (200 px maps under 800 px images), so both
consumers also meet maps smaller than the images.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from natsort import natsorted

from priorbake.cli import main
from priorbake.export.registry import export_cache
from tests.export.cmgs_loader import load_cameras
from tests.support.paths import require_test_data


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def lego(tmp_path_factory):
    source = require_test_data("lego_mini")
    tmp = tmp_path_factory.mktemp("lego")
    root = tmp / "lego"
    shutil.copytree(source, root)
    caches = {}
    for split in ("train", "test"):
        result = run(
            "run",
            "--model",
            "planesweep",
            "--scene",
            root,
            "--cache-dir",
            tmp / "cache",
            "--scale",
            "0.25",
            "--num-planes",
            "16",
            "--split",
            split,
        )
        assert result.exit_code == 0, result.output
        caches[split] = next(
            (tmp / "cache").rglob("lego.zarr" if split == "train" else "lego_test.zarr")
        )
    return root, caches


def test_cmgs_loads_every_lego_view_at_r2(lego):
    """-r 2, the resolution at which 0/17 lego views loaded before (synthetic tests cover 1 and 4)."""
    root, caches = lego
    for cache in caches.values():
        export_cache(cache, "planesweep", "cmgs")
    r = 2
    cams = load_cameras(root, "blender", r)
    assert len(cams) == 25
    size = 800 // r
    for cam in cams:
        assert tuple(cam["depth"].shape) == (1, size, size) == tuple(cam["conf"].shape)
        assert torch.isfinite(cam["depth"]).all() and torch.isfinite(cam["conf"]).all()
        assert (cam["depth"][cam["mask"]] > 0).all()


def test_dn_splatter_pairs_every_lego_normal_with_its_image(lego, tmp_path):
    root, caches = lego
    result = export_cache(caches["train"], "planesweep", "nerfstudio", tmp_path / "ns")
    import json

    meta = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    images = sorted(tmp_path / "ns" / f["file_path"] for f in meta["frames"])
    normals = natsorted(str(p) for p in (tmp_path / "ns" / "normals_from_pretrain").glob("*.png"))
    assert len(images) == len(normals) == 17
    assert [Path(n).stem for n in normals] == [p.stem for p in images]
    assert (meta["w"], meta["h"]) == (800, 800)
    assert result.metadata["views"] == 17
