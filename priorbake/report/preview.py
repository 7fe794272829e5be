"""Colour-mapped previews of cached priors (pure numpy + OpenCV)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from priorbake.cache.reader import Cache
from priorbake.errors import InputError

__all__ = [
    "colorize_confidence",
    "colorize_depth",
    "colorize_normal",
    "contact_sheet",
    "write_preview",
]


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float depth -> (H, W, 3) uint8 BGR, turbo on inverse depth (near = warm), NaN black."""
    inv = np.where(np.isfinite(depth) & (depth > 0), 1.0 / np.where(depth > 0, depth, 1.0), np.nan)
    return _colorize(inv, cv2.COLORMAP_TURBO)


def colorize_confidence(conf: np.ndarray) -> np.ndarray:
    """(H, W) float in [0, 1] -> (H, W, 3) uint8 BGR (viridis), NaN black."""
    return _colorize(conf, cv2.COLORMAP_VIRIDIS, lo=0.0, hi=1.0)


def colorize_normal(normal: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals -> (H, W, 3) uint8 BGR showing (n + 1) / 2 as RGB, NaN black."""
    rgb = np.nan_to_num((normal + 1.0) * 0.5, nan=0.0)
    return (np.clip(rgb[..., ::-1], 0, 1) * 255).astype(np.uint8)


def _colorize(
    x: np.ndarray, cmap: int, lo: float | None = None, hi: float | None = None
) -> np.ndarray:
    finite = np.isfinite(x)
    out = np.zeros((*x.shape, 3), dtype=np.uint8)
    if not finite.any():
        return out
    if lo is None or hi is None:
        lo, hi = np.percentile(x[finite], [2, 98])
    scaled = np.clip((x - lo) / max(hi - lo, 1e-12), 0, 1)
    grey = (np.nan_to_num(scaled, nan=0.0) * 255).astype(np.uint8)
    colored = cv2.applyColorMap(grey, cmap)
    out[finite] = colored[finite]
    return out


def _tile(img: np.ndarray, width: int, label: str) -> np.ndarray:
    h, w = img.shape[:2]
    height = max(1, round(h * width / w))
    tile = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    cv2.putText(
        tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
    )
    return tile


def contact_sheet(
    cache: Cache, priors: list[str], *, views: int = 4, tile_width: int = 200
) -> np.ndarray:
    """Rows of image | depth | normal | confidence for a few views of each prior.

    Returns (rows * tile height, columns * tile_width, 3) uint8 BGR.
    """
    if not priors:
        raise InputError(f"{cache.path}: no priors to preview; bake one with `priorbake run`")
    image_dir = Path(cache.scene.get("image_dir") or cache.scene["source"])
    rows = []
    for name in priors:
        prior = cache.prior(name)
        done = np.flatnonzero(prior.done)
        pick = (
            done[
                np.unique(np.linspace(0, len(done) - 1, min(views, len(done))).round().astype(int))
            ]
            if len(done)
            else []
        )
        for i in pick:
            view = prior[int(i)]
            w, h = view.size
            image = cv2.imread(str(image_dir / view.name), cv2.IMREAD_COLOR)
            if image is None:
                image = np.full((h, w, 3), 64, np.uint8)
            depth = (
                view.depth
                if view.depth is not None and np.isfinite(view.depth).any()
                else view.depth_model
            )
            cells = [
                _tile(image, tile_width, view.name),
                _tile(
                    colorize_depth(depth) if depth is not None else np.zeros((h, w, 3), np.uint8),
                    tile_width,
                    f"{name} depth",
                ),
                _tile(
                    colorize_normal(view.normal)
                    if view.normal is not None
                    else np.zeros((h, w, 3), np.uint8),
                    tile_width,
                    "normal",
                ),
                _tile(
                    colorize_confidence(view.confidence)
                    if view.confidence is not None
                    else np.zeros((h, w, 3), np.uint8),
                    tile_width,
                    "confidence" if view.confidence is not None else "no confidence",
                ),
            ]
            height = max(c.shape[0] for c in cells)
            cells = [np.pad(c, ((0, height - c.shape[0]), (0, 0), (0, 0))) for c in cells]
            rows.append(np.concatenate(cells, axis=1))
    if not rows:
        raise InputError(f"{cache.path}: no finished views to preview; finish the run first")
    width = max(r.shape[1] for r in rows)
    return np.concatenate(
        [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0
    )


def write_preview(
    cache: Cache, path: str | Path, priors: list[str] | None = None, views: int = 4
) -> Path:
    sheet = contact_sheet(cache, priors if priors is not None else cache.priors, views=views)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet):
        raise InputError(
            f"--preview {path}: cannot write the image (use a .png path in a writable folder)"
        )
    return path
