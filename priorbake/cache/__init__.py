"""The cache format (zarr v3): the only package that touches zarr."""

from priorbake.cache.layout import store_path
from priorbake.cache.prior_writer import PriorWriter
from priorbake.cache.reader import Cache, Prior, PriorView, open_cache
from priorbake.cache.versions import FORMAT, VERSION
from priorbake.cache.writer import CacheWriter

__all__ = [
    "FORMAT",
    "VERSION",
    "Cache",
    "CacheWriter",
    "Prior",
    "PriorView",
    "PriorWriter",
    "open_cache",
    "store_path",
]
