"""Where the tests find the repository and the optional real data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

__all__ = ["REPO", "TEST_DATA", "TEST_DATA_ENV", "require_test_data"]

REPO = Path(__file__).resolve().parents[2]
TEST_DATA_ENV = "PRIORBAKE_TEST_DATA"
#: Real inputs that users do not have; tests that need them skip when absent.
TEST_DATA = Path(os.environ.get(TEST_DATA_ENV) or REPO.parent / "shared" / "data")


def require_test_data(name: str) -> Path:
    """``TEST_DATA / name``, or skip the test with the reason when it is absent."""
    path = TEST_DATA / name
    if not path.is_dir():
        pytest.skip(f"optional test data {path} is absent (set ${TEST_DATA_ENV} to its folder)")
    return path
