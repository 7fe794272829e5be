"""Two tiny scenes, a Depth-Anything-contract and a VGGT-contract model, and store comparison."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from priorbake.bake.pipeline import bake
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
from tests.support.onnx_builders import da2_model
from tests.support.scenes import write_colmap_scene
from tests.support.vggt_builders import ConfFn, DepthFn, vggt_model

SCENES = ("dtu/scan1", "dtu/scan2")
VGGT_OPTIONS = {"max_frames": 3, "context": 1}


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> dict:
    """A data root with two 6-view COLMAP scenes and both models' weights."""
    root = tmp_path_factory.mktemp("dataset")
    infos = {}
    for k, name in enumerate(SCENES):
        infos[name] = write_colmap_scene(
            root / "data" / name, n_views=6, size=(40, 30), image_mode="inverse_depth", seed=k
        )
    da2 = root / "da2.onnx"
    da2_model(da2, scale=2.0, offset=0.3)
    vggt = root / "vggt.onnx"
    info = infos[SCENES[0]]
    depth_fn = {
        "fn": "reciprocal",
        "in_scale": info.inv_max - info.inv_min,
        "in_offset": info.inv_min,
    }
    vggt_model(
        vggt,
        depth=DepthFn(**depth_fn),
        conf=ConfFn(channel=1, scale=3.0, offset=0.0),
        pose_enc="identity",
    )
    return {
        "data": root / "data",
        "root": root,
        "weights": {"depth-anything-v2": da2, "vggt": vggt},
        "depth_fn": depth_fn,
    }


def model_options(model: str) -> dict:
    return dict(VGGT_OPTIONS) if model == "vggt" else {}


@pytest.fixture(scope="session")
def serial_stores(dataset) -> dict:
    """(model, scene) -> the store a serial ``bake`` writes."""
    stores = {}
    for model in ("depth-anything-v2", "vggt"):
        loaded = load_model(model, weights=dataset["weights"][model], options=model_options(model))
        for name in SCENES:
            path = dataset["root"] / "serial" / model / f"{name.replace('/', '_')}.zarr"
            summary = bake(load_scene(name, dataset["data"]), loaded, path)
            assert summary.status == "complete"
            stores[(model, name)] = path
    return stores


def array_paths(group: zarr.Group, prefix: str = "") -> dict[str, zarr.Array]:
    out = {}
    for key, member in group.members():
        if isinstance(member, zarr.Array):
            out[prefix + key] = member
        else:
            out.update(array_paths(member, prefix + key + "/"))
    return out


def assert_stores_equal(actual, expected) -> None:
    """Every array of ``expected`` is in ``actual`` with the same dtype, shape and values,
    ``actual`` has no other, and each prior's ``windows`` attribute (the seams) is the same."""
    a = zarr.open_group(str(actual) if isinstance(actual, Path) else actual, mode="r")
    e = zarr.open_group(str(expected), mode="r")
    arrays_a = array_paths(a)
    arrays_e = array_paths(e)
    for name, group in e["priors"].members():
        want = group.attrs["priorbake_prior"].get("windows")
        assert a["priors"][name].attrs["priorbake_prior"].get("windows") == want, name
    assert sorted(arrays_a) == sorted(arrays_e)
    for key, want in arrays_e.items():
        got = arrays_a[key]
        assert got.dtype == want.dtype and got.shape == want.shape, key
        np.testing.assert_array_equal(np.asarray(got[...]), np.asarray(want[...]), err_msg=key)
