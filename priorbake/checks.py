"""Argument checks, declared like kornia's ``KORNIA_CHECK_SHAPE``: one message template for all.

A shape is a string of axes: digits are exact sizes, names (``V``, ``H``, ``W``, ``N``...) are
sizes that must agree wherever the same name appears, ``?`` is any size, ``...`` is any number
of leading batch axes, and ``|`` separates alternatives::

    dims = check_shape("gt", gt, "H W")             # binds H and W
    check_shape("pred", pred, "H W", dims)          # the same H and W as gt
    check_shape("K", K, "3 3 | ... 3 3", dims)      # one K, or one per batch item
    check_dtype("mask", mask, "bool")

Every failure is a :class:`~priorbake.errors.ShapeError` worded
``"<name>: expected <what>, got <actual>"``; the expected shape shows the sizes that earlier
checks bound (``(2, 4, 5)``) and the names of the others (``(..., H, W)``). The checks read
only ``.shape`` and ``.dtype``, so numpy arrays and torch tensors go through the same code.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from priorbake.errors import ShapeError

__all__ = [
    "Dims",
    "as_K",
    "as_size",
    "check_array",
    "check_arrays",
    "check_dtype",
    "check_shape",
    "expected",
]

#: Sizes bound by earlier checks: an axis name to its size, ``"..."`` to the batch axes.
Dims = dict[str, Any]

_BATCH = "..."


def expected(name: str, what: str, actual: object) -> ShapeError:
    """The one message template: ``"<name>: expected <what>, got <actual>"``."""
    return ShapeError(f"{name}: expected {what}, got {actual}")


def _parse(spec: str) -> list[list[str]]:
    alternatives = [alt.split() for alt in spec.split("|")]
    for axes in alternatives:
        if axes.count(_BATCH) > (1 if axes[:1] == [_BATCH] else 0):
            raise ValueError(f"shape spec {spec!r}: '...' may only open an alternative")
    return alternatives


def _match(axes: list[str], shape: tuple[int, ...], dims: Dims) -> Dims | None:
    """The bindings under which ``shape`` matches ``axes`` given ``dims``, or None."""
    fixed = axes[1:] if axes[:1] == [_BATCH] else axes
    if len(shape) < len(fixed) or (len(fixed) == len(axes) and len(shape) != len(axes)):
        return None
    bound: Dims = {}
    if len(fixed) != len(axes):
        batch = shape[: len(shape) - len(fixed)]
        if dims.get(_BATCH, batch) != batch:
            return None
        bound[_BATCH] = batch
        shape = shape[len(batch) :]
    for axis, size in zip(fixed, shape, strict=True):
        if axis.isdigit():
            if int(axis) != size:
                return None
        elif axis == "?":
            continue
        elif bound.setdefault(axis, dims.get(axis, size)) != size:
            return None
    return bound


def _render(axes: list[str], dims: Dims) -> str:
    sizes: list[str] = []
    for axis in axes:
        if axis == _BATCH and _BATCH in dims:
            sizes.extend(str(s) for s in dims[_BATCH])
        else:
            sizes.append(str(dims.get(axis, axis)))
    return "(" + ", ".join(sizes) + ("," if len(sizes) == 1 else "") + ")"


def _shape_str(shape: tuple[int, ...]) -> str:
    return str(tuple(shape))


def check_shape(name: str, a: Any, spec: str, dims: Dims | None = None) -> Dims:
    """Raise ShapeError unless ``a.shape`` matches ``spec`` (see the module docstring).

    Args:
        name: the argument's name, as the message shows it.
        a: anything with a ``.shape`` (numpy array, torch tensor).
        spec: the axes, e.g. ``"V H W 3"``, ``"... H W"``, ``"3 3 | V 3 3"``.
        dims: sizes bound by earlier checks; updated in place with this array's.
    Returns:
        ``dims`` (a new dict when None was passed) with this array's axes bound.
    """
    dims = {} if dims is None else dims
    shape = tuple(int(s) for s in a.shape)
    alternatives = _parse(spec)
    for axes in alternatives:
        bound = _match(axes, shape, dims)
        if bound is not None:
            dims.update(bound)
            return dims
    wanted = " or ".join(_render(axes, dims) for axes in alternatives)
    raise expected(name, f"shape {wanted}", _shape_str(shape))


def _is_torch(a: Any) -> bool:
    return not isinstance(a, np.ndarray) and hasattr(a, "is_floating_point")


def _dtype_ok(a: Any, dtype: str | npt.DTypeLike) -> bool:
    if _is_torch(a):
        if dtype == "floating":
            return bool(a.is_floating_point())
        return str(a.dtype).removeprefix("torch.") == (
            dtype if isinstance(dtype, str) else np.dtype(dtype).name
        )
    if dtype == "floating":
        return bool(np.issubdtype(a.dtype, np.floating))
    if dtype == "integer":
        return bool(np.issubdtype(a.dtype, np.integer))
    return bool(a.dtype == np.dtype(dtype))


def _dtype_words(dtype: str | npt.DTypeLike) -> str:
    if dtype == "floating":
        return "a floating dtype"
    if dtype == "integer":
        return "an integer dtype"
    return f"dtype {np.dtype(dtype).name}"


def check_dtype(name: str, a: Any, dtype: str | npt.DTypeLike) -> None:
    """Raise ShapeError unless ``a.dtype`` is ``dtype``.

    Args:
        dtype: ``"floating"`` (any float), ``"integer"`` (any integer) or one dtype
            (``"bool"``, ``np.float32``).
    """
    if not _dtype_ok(a, dtype):
        raise expected(name, _dtype_words(dtype), a.dtype)


def check_array(
    name: str,
    a: Any,
    spec: str,
    dtype: str | npt.DTypeLike | None = None,
    dims: Dims | None = None,
) -> np.ndarray:
    """``np.asarray(a)`` after :func:`check_shape` and (unless None) :func:`check_dtype`."""
    arr = np.asarray(a)
    check_shape(name, arr, spec, dims)
    if dtype is not None:
        check_dtype(name, arr, dtype)
    return arr


def check_arrays(
    arrays: Mapping[str, tuple[Any, str, str | npt.DTypeLike | None]], dims: Dims | None = None
) -> Dims:
    """Check several arrays that share axes, in order; None arrays are skipped.

    Args:
        arrays: argument name to (array, shape spec, dtype or None).
    Returns:
        The bound sizes (``dims``, updated in place when passed).
    """
    dims = {} if dims is None else dims
    for name, (a, spec, dtype) in arrays.items():
        if a is None:
            continue
        check_shape(name, a, spec, dims)
        if dtype is not None:
            check_dtype(name, a, dtype)
    return dims


def as_K(K: npt.ArrayLike, name: str = "K") -> np.ndarray:
    """(3, 3) float64 intrinsics."""
    K = np.asarray(K, dtype=np.float64)
    check_shape(name, K, "3 3")
    return K


def as_size(name: str, size: Any) -> tuple[int, int]:
    """A positive (width, height) as ints."""
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise expected(name, "(width, height)", repr(size)) from None
    if w <= 0 or h <= 0:
        raise expected(name, "positive (width, height)", (w, h))
    return w, h
