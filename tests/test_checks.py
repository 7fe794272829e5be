"""priorbake.checks: declared shapes bind named axes across arrays; one message template."""

from __future__ import annotations

import numpy as np
import pytest

from priorbake.checks import as_size, check_array, check_arrays, check_dtype, check_shape
from priorbake.errors import ShapeError


def _message(fn, *args) -> str:
    with pytest.raises(ShapeError) as err:
        fn(*args)
    return str(err.value)


def test_named_axes_bind_and_digits_are_exact():
    dims = check_shape("normal", np.zeros((2, 4, 5, 3)), "V H W 3")
    assert dims == {"V": 2, "H": 4, "W": 5}
    check_shape("depth", np.zeros((2, 4, 5)), "V H W", dims)
    assert _message(check_shape, "depth", np.zeros((2, 4, 6)), "V H W", dims) == (
        "depth: expected shape (2, 4, 5), got (2, 4, 6)"
    )
    assert _message(check_shape, "normal", np.zeros((2, 4, 5, 2)), "V H W 3") == (
        "normal: expected shape (V, H, W, 3), got (2, 4, 5, 2)"
    )
    # A name repeated in one spec must agree with itself.
    check_shape("square", np.zeros((3, 3)), "N N")
    assert _message(check_shape, "square", np.zeros((3, 4)), "N N") == (
        "square: expected shape (N, N), got (3, 4)"
    )


def test_batch_axes_and_alternatives():
    dims = check_shape("conf", np.zeros((2, 7, 4, 5)), "... H W")
    assert dims["..."] == (2, 7)
    assert _message(check_shape, "mask", np.zeros((4, 5)), "... H W", dims) == (
        "mask: expected shape (2, 7, 4, 5), got (4, 5)"
    )
    check_shape("K", np.eye(3), "3 3 | ... 3 3", dims)
    check_shape("K", np.zeros((2, 7, 3, 3)), "3 3 | ... 3 3", dims)
    assert _message(check_shape, "K", np.eye(4), "3 3 | ... 3 3", dims) == (
        "K: expected shape (3, 3) or (2, 7, 3, 3), got (4, 4)"
    )
    assert _message(check_shape, "x", np.zeros(5), "... H W") == (
        "x: expected shape (..., H, W), got (5,)"
    )
    assert _message(check_shape, "e", np.zeros((2, 2)), "P") == "e: expected shape (P,), got (2, 2)"
    with pytest.raises(ValueError, match="'...' may only open an alternative"):
        check_shape("x", np.zeros((2, 2)), "H ... W")


def test_a_failed_check_binds_nothing():
    dims: dict = {}
    with pytest.raises(ShapeError):
        check_shape("x", np.zeros((2, 3)), "H W 3", dims)
    assert dims == {}


def test_dtype_words():
    check_dtype("x", np.zeros(2, np.float16), "floating")
    check_dtype("m", np.zeros(2, bool), "bool")
    check_dtype("i", np.zeros(2, np.int32), "integer")
    assert _message(check_dtype, "x", np.zeros(2, np.int64), "floating") == (
        "x: expected a floating dtype, got int64"
    )
    assert _message(check_dtype, "m", np.zeros(2, np.float32), "bool") == (
        "m: expected dtype bool, got float32"
    )
    assert _message(check_dtype, "x", np.zeros(2), np.float32) == (
        "x: expected dtype float32, got float64"
    )
    assert _message(check_dtype, "i", np.zeros(2), "integer") == (
        "i: expected an integer dtype, got float64"
    )


def test_check_array_and_check_arrays():
    arr = check_array("depth", [[1.0, 2.0]], "H W", "floating")
    assert isinstance(arr, np.ndarray) and arr.shape == (1, 2)
    dims = check_arrays(
        {
            "depth": (np.zeros((4, 5)), "H W", "floating"),
            "normal": (None, "H W 3", "floating"),
            "mask": (np.zeros((4, 5), bool), "H W", "bool"),
        }
    )
    assert dims == {"H": 4, "W": 5}
    assert _message(
        check_arrays,
        {"depth": (np.zeros((4, 5)), "H W", None), "normal": (np.zeros((4, 6, 3)), "H W 3", None)},
    ) == ("normal: expected shape (4, 5, 3), got (4, 6, 3)")


def test_as_size():
    assert as_size("size", (4.0, 3)) == (4, 3)
    assert (
        _message(as_size, "size", (0, 3)) == "size: expected positive (width, height), got (0, 3)"
    )
    assert _message(as_size, "size", 5) == "size: expected (width, height), got 5"


def test_question_mark_is_any_size():
    check_shape("x", np.zeros((2, 3)), "? ?")  # ? binds nothing: the sizes may differ
    assert _message(check_shape, "normal", np.zeros((4, 5)), "? ? 3") == (
        "normal: expected shape (?, ?, 3), got (4, 5)"
    )
