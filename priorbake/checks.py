"""Argument checks shared by the pure-function modules: one message style for all."""

from __future__ import annotations

import numpy as np

from priorbake.errors import ShapeError

__all__ = ["as_K", "as_size", "require_float", "require_shape", "shape_str"]


def shape_str(expected: tuple) -> str:
    return (
        "("
        + ", ".join("?" if d is None else str(d) for d in expected)
        + ("," if len(expected) == 1 else "")
        + ")"
    )


def require_shape(name: str, a: np.ndarray, *expected: tuple) -> None:
    """Raise ShapeError unless ``a.shape`` matches one of ``expected`` (None = any)."""
    for exp in expected:
        if a.ndim == len(exp) and all(
            e is None or e == s for e, s in zip(exp, a.shape, strict=True)
        ):
            return
    wanted = " or ".join(shape_str(e) for e in expected)
    raise ShapeError(f"{name}: expected shape {wanted}, got {tuple(a.shape)}")


def require_float(name: str, a: np.ndarray) -> None:
    if not np.issubdtype(a.dtype, np.floating):
        raise ShapeError(f"{name}: expected a floating dtype, got {a.dtype}")


def as_K(K) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    require_shape("K", K, (3, 3))
    return K


def as_size(name: str, size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected (width, height), got {size!r}") from None
    if w <= 0 or h <= 0:
        raise ShapeError(f"{name}: expected positive (width, height), got {(w, h)}")
    return w, h
