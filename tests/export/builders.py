"""Scenes with exact depth and normals, and caches whose priors are that truth with holes.

Priors written:
    vggt: scene-unit depth (the truth with holes), confidence, normals (multi-view).
    mono: a monocular disparity map only, not aligned (depth NaN, units "model").
    mono_aligned: monocular, depth aligned to scene units, no confidence;
        with ``consistency`` also ``mono_aligned+consistency`` (depth and a derived confidence).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from priorbake.cache.writer import CacheWriter
from priorbake.scene import load_scene
from tests.support.scenes import write_blender_scene, write_colmap_scene

BASE_ATTRS = {
    "model": "test-vggt",
    "kind": "multiview",
    "weights": None,
    "runtime": {},
    "preprocess": {},
    "options": {},
    "outputs": {},
    "depth": {"kind": "scene", "units": "scene", "aligned": "native"},
    "normal": {"frame": "opencv_camera", "source": "model"},
    "confidence": {"normalization": "minmax"},
}
MONO_ATTRS = {
    **BASE_ATTRS,
    "model": "test-mono",
    "kind": "monocular",
    "confidence": {"normalization": "none"},
    "depth": {"kind": "disparity", "units": "model", "aligned": "none"},
}
ALIGNED_ATTRS = {**MONO_ATTRS, "depth": {"kind": "relative", "units": "scene", "aligned": "sparse"}}


def holes(shape: tuple[int, int], fraction: float, seed: int) -> np.ndarray:
    """(H, W) bool, True on about ``fraction`` of the pixels, in blobs of a few pixels."""
    rng = np.random.default_rng(seed)
    h, w = shape
    coarse = rng.random((max(h // 3, 1) + 1, max(w // 3, 1) + 1)) < fraction
    return np.kron(coarse, np.ones((3, 3), bool))[:h, :w]


def write_scene(root: Path, layout: str, *, size=(48, 32), n_views=4, split="train"):
    """A COLMAP scene (``images/NNNN.png``, sparse/0) or a Blender split (RGBA, no extension)."""
    if layout == "colmap":
        return write_colmap_scene(root, n_views=n_views, size=size)
    return write_blender_scene(root, n_views=n_views, size=size, split=split, with_extension=False)


def bake(
    root: Path,
    cache_path: Path,
    info,
    *,
    split: str = "train",
    hole_fraction: float = 0.3,
    consistency: bool = False,
    priors: tuple[str, ...] = ("vggt", "mono", "mono_aligned"),
    views: int | None = None,
) -> Path:
    """Write ``cache_path`` for the scene at ``root`` with the priors above (the first ``views``)."""
    scene = load_scene(root, split=split)
    assert [v.name for v in scene.views] == list(info.names)
    rng = np.random.default_rng(1)
    with CacheWriter(cache_path, scene) as cw:
        writers = {}
        if "vggt" in priors:
            writers["vggt"] = cw.prior("vggt", BASE_ATTRS, has_confidence=True)
        if "mono" in priors:
            writers["mono"] = cw.prior("mono", MONO_ATTRS)
        if "mono_aligned" in priors:
            writers["mono_aligned"] = cw.prior("mono_aligned", ALIGNED_ATTRS)
        if consistency:
            derived = {"method": "consistency"}
            attrs = {**ALIGNED_ATTRS, "confidence": {"normalization": "minmax", "derived": derived}}
            writers["mono_aligned+consistency"] = cw.prior(
                "mono_aligned+consistency", attrs, has_confidence=True
            )
        for i in range(len(info.names) if views is None else views):
            truth = info.depth[i].astype(np.float32)
            hole = holes(truth.shape, hole_fraction, seed=10 + i) | ~np.isfinite(truth)
            depth = np.where(hole, np.nan, truth).astype(np.float32)
            normal = np.where(hole[..., None], np.nan, info.normal[i]).astype(np.float32)
            conf = np.where(hole, np.nan, 0.2 + 0.8 * rng.random(truth.shape)).astype(np.float32)
            for name, w in writers.items():
                if name == "vggt":
                    w.write_view(
                        i,
                        depth=depth,
                        depth_model=depth,
                        normal=normal,
                        confidence=conf,
                        alignment=(1.0, 0.0, 0.0),
                    )
                elif name == "mono":
                    w.write_view(
                        i,
                        depth=np.full(truth.shape, np.nan, np.float32),
                        depth_model=(1.0 / depth).astype(np.float32),
                        normal=normal,
                        alignment=(np.nan, np.nan, np.nan),
                    )
                elif name == "mono_aligned":
                    w.write_view(
                        i,
                        depth=depth,
                        depth_model=depth * 3,
                        normal=normal,
                        alignment=(1 / 3, 0.0, 0.0),
                    )
                else:
                    w.write_view(
                        i,
                        depth=depth,
                        depth_model=depth * 3,
                        normal=normal,
                        confidence=conf,
                        alignment=(1 / 3, 0.0, 0.0),
                    )
        for w in writers.values():
            w.finish()
        cw.finish()
    return cache_path
