"""Colour-mapped previews of cached priors that a person can read (numpy + OpenCV).

A contact sheet has one row per previewed view: image | depth | normal |
confidence. Every tile has its label on a dark band above it and a key on a
dark band below it: a colour bar with the value range for depth (what near and
far mean, and the units) and confidence, a legend disc for the normal colours.
Black in a map means no value; the key says how much of the view that is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from priorbake.cache.reader import Cache
from priorbake.checks import check_shape
from priorbake.errors import InputError

__all__ = [
    "Colorized",
    "colorize_confidence",
    "colorize_depth",
    "colorize_normal",
    "contact_sheet",
    "normal_legend",
    "write_preview",
]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT_SCALE = 0.42
_BAND = (32, 32, 32)  # BGR of the dark bands
_TEXT = (240, 240, 240)
_DIM = (170, 170, 170)
_LABEL_HEIGHT = 22
_KEY_HEIGHT = 44


@dataclass(frozen=True)
class Colorized:
    """A colour-mapped map and what its colours mean.

    Attributes:
        image: (H, W, 3) uint8 BGR; black where the map has no value.
        lo, hi: the values at the colour map's two ends (NaN when nothing is valid).
        valid: the fraction of pixels with a value.
    """

    image: np.ndarray
    lo: float
    hi: float
    valid: float


def colorize_depth(depth: np.ndarray, *, disparity: bool = False) -> Colorized:
    """(H, W) depth -> turbo on inverse depth (near = warm), 2-98 % range, NaN black.

    ``lo``/``hi`` are *depths*: far and near ends. With ``disparity`` the map is
    a disparity (larger = nearer) and is coloured as it is.
    """
    depth = np.asarray(depth, dtype=np.float64)
    check_shape("depth", depth, "H W")
    valid = np.isfinite(depth) & (depth > 0)
    inv = depth if disparity else np.where(valid, 1.0 / np.where(valid, depth, 1.0), np.nan)
    image, lo, hi = _colorize(np.where(valid, inv, np.nan), cv2.COLORMAP_TURBO)
    if not disparity and np.isfinite(lo):
        lo, hi = 1.0 / hi, 1.0 / lo  # far, near as depths
    return Colorized(image, float(lo), float(hi), float(valid.mean()))


def colorize_confidence(conf: np.ndarray) -> Colorized:
    """(H, W) float in [0, 1] -> viridis over [0, 1], NaN black; lo/hi are the view's range."""
    conf = np.asarray(conf, dtype=np.float64)
    check_shape("confidence", conf, "H W")
    image, _, _ = _colorize(conf, cv2.COLORMAP_VIRIDIS, lo=0.0, hi=1.0)
    finite = np.isfinite(conf)
    lo = float(conf[finite].min()) if finite.any() else float("nan")
    hi = float(conf[finite].max()) if finite.any() else float("nan")
    return Colorized(image, lo, hi, float(finite.mean()))


def colorize_normal(normal: np.ndarray) -> Colorized:
    """(H, W, 3) unit normals (OpenCV camera frame) -> RGB = (n + 1) / 2, NaN black."""
    normal = np.asarray(normal, dtype=np.float64)
    check_shape("normal", normal, "H W 3")
    finite = np.isfinite(normal).all(axis=-1)
    rgb = np.clip(np.nan_to_num((normal + 1.0) * 0.5, nan=0.0), 0, 1)
    image = (rgb[..., ::-1] * 255).round().astype(np.uint8)
    image[~finite] = 0
    return Colorized(image, -1.0, 1.0, float(finite.mean()))


def _colorize(x: np.ndarray, cmap: int, lo: float | None = None, hi: float | None = None):
    finite = np.isfinite(x)
    out = np.zeros((*x.shape, 3), dtype=np.uint8)
    if not finite.any():
        return out, float("nan"), float("nan")
    if lo is None or hi is None:
        lo, hi = (float(v) for v in np.percentile(x[finite], [2, 98]))
    scaled = np.clip((x - lo) / max(hi - lo, 1e-12), 0, 1)
    grey = (np.nan_to_num(scaled, nan=0.0) * 255).astype(np.uint8)
    out[finite] = cv2.applyColorMap(grey, cmap)[finite]
    return out, lo, hi


# -- drawing ----------------------------------------------------------------------


def _band(width: int, height: int) -> np.ndarray:
    return np.full((height, width, 3), _BAND, np.uint8)


def _text_width(text: str, scale: float = _TEXT_SCALE) -> int:
    return cv2.getTextSize(text, _FONT, scale, 1)[0][0]


def _put(img, text: str, x: int, y: int, colour=_TEXT, scale: float = _TEXT_SCALE) -> None:
    cv2.putText(img, text, (int(x), int(y)), _FONT, scale, colour, 1, cv2.LINE_AA)


def _fit(text: str, width: int, scale: float = _TEXT_SCALE) -> str:
    """``text`` shortened with an ellipsis in the middle to fit ``width`` pixels."""
    if _text_width(text, scale) <= width:
        return text
    keep = len(text)
    while keep > 4 and _text_width(text[: keep // 2] + ".." + text[-(keep // 2) :], scale) > width:
        keep -= 1
    return text[: keep // 2] + ".." + text[-(keep // 2) :]


def _label(width: int, text: str) -> np.ndarray:
    band = _band(width, _LABEL_HEIGHT)
    _put(band, _fit(text, width - 8), 4, 15)
    return band


def _colour_bar(width: int, cmap: int, left: str, right: str, caption: str) -> np.ndarray:
    """A key band: the colour map's gradient, its end values under its ends, a caption."""
    band = _band(width, _KEY_HEIGHT)
    x0, x1 = 6, width - 6
    gradient = np.linspace(0, 255, x1 - x0).astype(np.uint8)[None]
    band[4:14, x0:x1] = cv2.applyColorMap(np.repeat(gradient, 10, axis=0), cmap)
    _put(band, left, x0, 27)
    _put(band, right, x1 - _text_width(right), 27)
    _put(band, _fit(caption, width - 12), x0, 40, _DIM)
    return band


def normal_legend(size: int) -> np.ndarray:
    """(size, size, 3) uint8 BGR: the colours of camera-facing unit normals on a disc.

    Pixel (u, v) of the disc shows n = (x, y, -sqrt(1 - x^2 - y^2)) with x to the
    right and y down, as :func:`colorize_normal` colours it.
    """
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, c)
    r2 = x**2 + y**2
    n = np.stack([x, y, -np.sqrt(np.clip(1 - r2, 0, 1))], axis=-1)
    n[r2 > 1] = np.nan
    disc = colorize_normal(n).image
    disc[r2 > 1] = _BAND
    return disc


def _normal_key(width: int, valid: float) -> np.ndarray:
    band = _band(width, _KEY_HEIGHT)
    disc = normal_legend(_KEY_HEIGHT - 6)
    band[3 : 3 + disc.shape[0], 4 : 4 + disc.shape[1]] = disc
    x = 10 + disc.shape[1]
    _put(band, "R +x right  G +y down", x, 15)
    _put(band, "B +z away (camera frame)", x, 28)
    _put(band, _fit(f"black: none ({100 * (1 - valid):.0f} %)", width - x - 4), x, 40, _DIM)
    return band


def _number(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{v:.3g}"


def _tile(img: np.ndarray, width: int) -> np.ndarray:
    h, w = img.shape[:2]
    height = max(1, round(h * width / w))
    interpolation = cv2.INTER_AREA if width < w else cv2.INTER_NEAREST
    return cv2.resize(img, (width, height), interpolation=interpolation)


def _cell(label: str, image: np.ndarray, key: np.ndarray, width: int) -> np.ndarray:
    return np.concatenate([_label(width, label), _tile(image, width), key], axis=0)


def _view_cells(cache: Cache, prior, name: str, index: int, width: int) -> list[np.ndarray]:
    view = prior[index]
    w, h = view.size
    image_dir = Path(cache.scene.get("image_dir") or cache.scene["source"])
    image = cv2.imread(str(image_dir / view.name), cv2.IMREAD_COLOR)
    if image is None:
        image = np.full((h, w, 3), 64, np.uint8)
    empty = np.zeros((h, w, 3), np.uint8)
    attrs = prior.attrs.get("depth") or {}
    cells = [_cell(view.name, image, _image_key(width, view, attrs), width)]

    scene_depth = view.depth is not None and np.isfinite(view.depth).any()
    depth = view.depth if scene_depth else view.depth_model
    if depth is None:
        cells.append(_cell(f"{name}: no depth", empty, _band(width, _KEY_HEIGHT), width))
    else:
        disparity = not scene_depth and attrs.get("kind") == "disparity"
        col = colorize_depth(depth, disparity=disparity)
        if disparity:
            left, right = f"far {_number(col.lo)}", f"near {_number(col.hi)}"
            caption = f"disparity, model units; none {100 * (1 - col.valid):.0f} %"
        else:
            left, right = f"far {_number(col.lo)}", f"near {_number(col.hi)}"
            units = "scene units" if scene_depth else "model units"
            caption = f"{units}; black: none ({100 * (1 - col.valid):.0f} %)"
        key = _colour_bar(width, cv2.COLORMAP_TURBO, left, right, caption)
        cells.append(_cell(f"{name} depth (2-98 %)", col.image, key, width))

    if view.normal is None:
        cells.append(_cell("no normals", empty, _band(width, _KEY_HEIGHT), width))
    else:
        col = colorize_normal(view.normal)
        cells.append(_cell(f"{name} normal", col.image, _normal_key(width, col.valid), width))

    if view.confidence is None:
        cells.append(_cell("no confidence", empty, _band(width, _KEY_HEIGHT), width))
    else:
        col = colorize_confidence(view.confidence)
        caption = (
            f"view {_number(col.lo)}-{_number(col.hi)}; black: none ({100 * (1 - col.valid):.0f} %)"
        )
        key = _colour_bar(width, cv2.COLORMAP_VIRIDIS, "0", "1", caption)
        cells.append(_cell(f"{name} confidence", col.image, key, width))
    height = max(c.shape[0] for c in cells)
    return [np.pad(c, ((0, height - c.shape[0]), (0, 0), (0, 0))) for c in cells]


def _image_key(width: int, view, attrs: dict) -> np.ndarray:
    band = _band(width, _KEY_HEIGHT)
    w, h = view.size
    _put(band, f"{w} x {h} px", 6, 17)
    aligned = attrs.get("aligned", "none")
    _put(band, _fit(f"depth aligned: {aligned}", width - 12), 6, 34, _DIM)
    return band


def contact_sheet(
    cache: Cache, priors: list[str], *, views: int = 4, tile_width: int = 240
) -> np.ndarray:
    """Rows of image | depth | normal | confidence for a few views of each prior.

    Returns (rows * row height, 4 * tile_width, 3) uint8 BGR.
    """
    if not priors:
        raise InputError(f"{cache.path}: no priors to preview; bake one with `priorbake run`")
    rows = []
    for name in priors:
        prior = cache.prior(name)
        done = np.flatnonzero(prior.done)
        if not len(done):
            continue
        pick = done[
            np.unique(np.linspace(0, len(done) - 1, min(views, len(done))).round().astype(int))
        ]
        for i in pick:
            rows.append(np.concatenate(_view_cells(cache, prior, name, int(i), tile_width), axis=1))
    if not rows:
        raise InputError(f"{cache.path}: no finished views to preview; finish the run first")
    width = max(r.shape[1] for r in rows)
    gap = np.full((2, width, 3), 0, np.uint8)
    parts = []
    for r in rows:
        parts += [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))), gap]
    return np.concatenate(parts[:-1], axis=0)


def write_preview(
    cache: Cache, path: str | Path, priors: list[str] | None = None, views: int = 4
) -> Path:
    from priorbake.report.plots import check_png_path

    path = check_png_path(path, "--preview")
    sheet = contact_sheet(cache, priors if priors is not None else cache.priors, views=views)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet):
        raise InputError(
            f"--preview {path}: cannot write the image (use a .png path in a writable folder)"
        )
    return path
