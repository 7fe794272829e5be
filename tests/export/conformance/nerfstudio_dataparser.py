"""Run nerfstudio's own dataparser and depth loader on priorbake's nerfstudio export.

Run by ``make conformance`` with a Python that has nerfstudio installed (an
isolated venv that reuses this project's packages, torch included). Writes a
COLMAP and a Blender scene, bakes a prior with exact depth into each cache,
exports it with ``--format nerfstudio``, then for each:

- ``NerfstudioDataParserConfig`` with its defaults (depth_unit_scale_factor
  1e-3) parses the export: every frame found, in train plus eval;
- ``DepthDataset.get_metadata`` loads every frame's depth: it must equal the
  prior's scene depth times the dataparser's scale where valid, 0 elsewhere;
- ``load_3D_points=True`` (splatfacto's setting) reads ``sparse_pc.ply``
  through open3d when open3d imports here; otherwise the reason is printed.

Prints one line per check and exits non-zero on a failure.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np


def main() -> int:
    import nerfstudio
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
    from nerfstudio.data.datasets.depth_dataset import DepthDataset

    import priorbake
    from priorbake.export.registry import export_cache
    from tests.export.builders import bake, write_scene

    version = getattr(nerfstudio, "__version__", None)
    if version is None:
        from importlib.metadata import version as dist_version

        version = dist_version("nerfstudio")
    print(f"nerfstudio {version}")
    failures = 0
    try:
        import open3d  # noqa: F401

        open3d_ok, open3d_reason = True, ""
    except Exception as exc:  # a missing system library raises OSError or ImportError
        open3d_ok, open3d_reason = False, f"{type(exc).__name__}: {exc}"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for layout in ("colmap", "blender"):
            info = write_scene(tmp / layout, layout, size=(40, 28), n_views=5)
            cache = bake(tmp / layout, tmp / f"{layout}.zarr", info, priors=("vggt",))
            out = tmp / f"{layout}-ns"
            export_cache(cache, "vggt", "nerfstudio", out)
            prior = priorbake.open_cache(cache).prior("vggt")
            config = NerfstudioDataParserConfig(data=out, load_3D_points=open3d_ok)
            assert config.depth_unit_scale_factor == 1e-3
            parser = config.setup()
            train = parser.get_dataparser_outputs(split="train")
            evals = parser.get_dataparser_outputs(split="val")
            frames = len(train.image_filenames) + len(evals.image_filenames)
            ok = frames == len(info.names)
            print(
                f"{layout}: dataparser found {frames}/{len(info.names)} frames: {'ok' if ok else 'FAIL'}"
            )
            failures += not ok
            dataset = DepthDataset(train)
            worst = 0.0
            for k, image in enumerate(train.image_filenames):
                name = str(image.resolve().relative_to(Path(info.image_dir).resolve()))
                depth = dataset.get_metadata({"image_idx": k})["depth_image"][..., 0].numpy()
                truth = prior[name].depth * train.dataparser_scale
                valid = np.isfinite(truth)
                if not (depth[~valid] == 0).all():
                    worst = np.inf
                worst = max(worst, float(np.max(np.abs(depth[valid] / truth[valid] - 1))))
            ok = worst < 1e-5
            print(
                f"{layout}: {len(train.image_filenames)} train depths in scene units x dataparser scale "
                f"(max relative error {worst:.1e}): {'ok' if ok else 'FAIL'}"
            )
            failures += not ok
            if open3d_ok:
                points = train.metadata.get("points3D_xyz")
                ok = points is not None and len(points) > 0
                print(
                    f"{layout}: load_3D_points read {0 if points is None else len(points)} points: {'ok' if ok else 'FAIL'}"
                )
                failures += not ok
            else:
                print(f"{layout}: load_3D_points skipped (open3d does not import: {open3d_reason})")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
