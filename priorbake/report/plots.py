"""Plots of an evaluation: sparsification curves as a PNG (OpenCV, no plotting library)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from priorbake.errors import InputError
from priorbake.evaluate.evaluation import EvalReport

__all__ = ["check_png_path", "plot_sparsification"]

_COLOURS = [
    (200, 90, 30),
    (40, 40, 210),
    (40, 150, 40),
    (160, 40, 160),
    (20, 150, 200),
    (90, 90, 90),
]


def check_png_path(path: str | Path, option: str) -> Path:
    """``path`` as a Path, or InputError naming ``option`` when a PNG cannot be written
    there: an ancestor that is a file, not a folder (mkdir would say "File exists")."""
    path = Path(path)
    for folder in path.parents:
        if folder.exists():
            if not folder.is_dir():
                raise InputError(
                    f"{option} {path}: {folder} is a file, not a folder; pass a .png path in a "
                    f"writable folder"
                )
            break
    if path.is_dir():
        raise InputError(f"{option} {path}: is a folder; pass a .png file path")
    return path


def plot_sparsification(
    report: EvalReport, path: str | Path, *, size: tuple[int, int] = (720, 480)
) -> Path:
    """Write a PNG of the sparsification curves: each prior (solid), its oracle
    (dashed) and random (dotted), mean error against the fraction removed.

    Args:
        report: an :class:`EvalReport` with at least one prior with confidence.
        path: the PNG to write.
        size: (width, height) of the image.
    Returns:
        ``path``.
    """
    path = check_png_path(path, "--plot")
    if not report.curves:
        raise InputError(
            f"{path}: none of the priors {', '.join(report.priors)} has a confidence to plot"
        )
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 40, 50
    x0, x1, y0, y1 = left, w - right, top, h - bottom
    ymax = max(float(np.nanmax(np.r_[c["curve"], c["random"]])) for c in report.curves.values())
    ymax = ymax * 1.05 if ymax > 0 else 1.0

    def px(f, e):
        return (int(round(x0 + (x1 - x0) * f)), int(round(y1 - (y1 - y0) * e / ymax)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for k in range(6):
        f = k / 5
        cv2.line(img, px(f, 0), (px(f, 0)[0], y1 + 4), (0, 0, 0), 1)
        cv2.putText(
            img, f"{f:.1f}", (px(f, 0)[0] - 10, y1 + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA
        )
        e = ymax * k / 5
        cv2.line(img, (x0 - 4, px(0, e)[1]), (x0, px(0, e)[1]), (0, 0, 0), 1)
        cv2.putText(img, f"{e:.3g}", (5, px(0, e)[1] + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    kinds = sorted({c["error"] for c in report.curves.values()})
    ylabel = "mean AbsRel left" if kinds == ["abs_rel"] else "mean error left"
    cv2.putText(
        img,
        "fraction removed (least confident first)",
        (x0 + 120, h - 12),
        font,
        0.45,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    cv2.putText(img, f"sparsification: {ylabel}", (x0, 25), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)

    def polyline(fr, vals, colour, style):
        pts = [px(f, v) for f, v in zip(fr, vals, strict=True) if math.isfinite(v)]
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            if style == "solid":
                cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
            else:
                n = 6 if style == "dashed" else 12
                for s in range(n):
                    if s % 2 == 0:
                        p = (a[0] + (b[0] - a[0]) * s // n, a[1] + (b[1] - a[1]) * s // n)
                        q = (
                            a[0] + (b[0] - a[0]) * (s + 1) // n,
                            a[1] + (b[1] - a[1]) * (s + 1) // n,
                        )
                        cv2.line(img, p, q, colour, 1, cv2.LINE_AA)

    # the curves fall steeply, so the upper right is empty below the random line
    legend_top = y0 + int(0.3 * (y1 - y0))
    for k, (name, c) in enumerate(report.curves.items()):
        colour = _COLOURS[k % len(_COLOURS)]
        polyline(c["fractions"], c["random"], colour, "dotted")
        polyline(c["fractions"], c["oracle"], colour, "dashed")
        polyline(c["fractions"], c["curve"], colour, "solid")
        s = report.summary.get(name, {})
        label = (
            f"{name}: AUSE {s.get('ause', math.nan):.4f} "
            f"(random {s.get('ause_random', math.nan):.4f})"
        )
        ly = legend_top + 18 * k
        cv2.line(img, (x1 - 330, ly - 4), (x1 - 305, ly - 4), colour, 2)
        cv2.putText(img, label, (x1 - 300, ly), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    ly = legend_top + 18 * len(report.curves)
    cv2.putText(
        img,
        "solid: prior  dashed: oracle  dotted: random",
        (x1 - 330, ly),
        font,
        0.42,
        (60, 60, 60),
        1,
        cv2.LINE_AA,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise InputError(
            f"--plot {path}: cannot write the image (use a .png path in a writable folder)"
        )
    return path
