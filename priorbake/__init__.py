"""priorbake: geometric priors for Gaussian-splatting reconstruction, baked into a zarr cache."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from priorbake.cache.reader import Cache

__version__ = "0.1.0"

__all__ = ["__version__", "open_cache"]


def open_cache(path: str | Path) -> Cache:
    """Open a cache for reading; see :class:`priorbake.cache.reader.Cache`."""
    from priorbake.cache.reader import open_cache as _open

    return _open(path)
