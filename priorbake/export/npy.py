"""``--format npy``: every map of a prior under its own name, and the cameras.

``depth/<stem>.npy`` (scene units), ``depth_model/<stem>.npy`` (the model's raw
output: disparity, relative or metric depth, as the prior's ``depth.kind``
says), ``confidence/<stem>.npy`` (H, W), ``normal/<stem>.npy`` (H, W, 3), all
float32 with the cache's conventions (NaN invalid, OpenCV camera frame), and
``cameras.json`` (names, sizes, K, cam_from_world, the files of each view).
This is the export for a prior that is not in scene units: its raw map keeps
its name. Default ``out_dir``: ``<scene>/priorbake_npy/<prior>``.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path

from priorbake.export.common import ExportContext, Plan, Views, save_json, save_npy, unique_stems

__all__ = ["MAPS", "plan_npy"]

MAPS = ("depth", "depth_model", "confidence", "normal")


def plan_npy(ctx: ExportContext) -> Plan:
    prior = ctx.prior
    views = Views(prior)
    stems = unique_stems(ctx.names, ctx.done, lambda n: Path(n).stem)
    plan: Plan = []
    records = []
    present = [m for m in MAPS if m in prior.arrays]
    for i, stem in stems.items():
        files = {}
        for name in present:
            files[name] = f"{name}/{stem}.npy"
            plan.append(
                (
                    ctx.out_dir / files[name],
                    partial(_map_writer, views, i, name),
                )
            )
        records.append(
            {
                "name": ctx.names[i],
                "size": [int(s) for s in ctx.cache.sizes[i]],
                "K": ctx.cache.K[i].tolist(),
                "cam_from_world": ctx.cache.cam_from_world[i].tolist(),
                "files": files,
            }
        )
    depth = prior.attrs.get("depth") or {}
    doc = {
        "prior": prior.name,
        "model": prior.attrs.get("model"),
        "depth": {
            "kind": depth.get("kind"),
            "units": depth.get("units"),
            "aligned": depth.get("aligned"),
        },
        "maps": present,
        "conventions": {
            "camera": "OpenCV (x right, y down, z forward); cam_from_world is [R|t]",
            "pixels": "K has the top-left pixel centre at (0.5, 0.5)",
            "depth": "z-depth in scene units, float32, NaN invalid",
            "depth_model": "the model's raw output (depth.kind), float32, NaN invalid",
            "normal": "unit, OpenCV camera frame, facing the camera; NaN invalid",
            "confidence": "[0, 1], per-view min-max normalised",
        },
        "views": records,
    }
    plan.append((ctx.out_dir / "cameras.json", lambda: save_json(doc)))
    return plan


def _map_writer(views: Views, index: int, name: str) -> Callable[[Path], None]:
    """``save_npy`` of one map of one view, read when its file is written."""
    return save_npy(getattr(views(index), name))
