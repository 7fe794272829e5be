"""Where a store lives: a local folder, or a URL on object storage (``s3://bucket/...``).

Local stores keep priorbake's direct chunk path (:mod:`priorbake.cache.store`);
a remote store goes through zarr's :class:`~zarr.storage.FsspecStore`, so
every chunk is a zarr chunk key and a view is one object. Credentials and the
endpoint come from the usual environment variables (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``, ``AWS_ENDPOINT_URL`` for
an S3-compatible service); the ``s3`` extra installs s3fs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TypeAlias

from priorbake.errors import InputError

__all__ = [
    "Location",
    "exists",
    "is_remote",
    "join",
    "list_names",
    "list_stores",
    "read_text",
    "storage_error",
    "store_location",
    "write_text",
    "zarr_store",
]

#: A store or file location: a local path, or a URL of object storage (``s3://...``).
Location: TypeAlias = str | Path


def is_remote(location: Location) -> bool:
    """Whether ``location`` is a URL (``s3://...``) rather than a local path."""
    return isinstance(location, str) and "://" in location and not location.startswith("file://")


def join(location: Location, *parts: str) -> Location:
    if is_remote(location):
        return "/".join([str(location).rstrip("/"), *parts])
    return Path(location).joinpath(*parts)


def store_location(cache_dir: Location, scene_id: str, split: str | None = None) -> str:
    """``<cache-dir>/<dataset>/<scene>.zarr`` for a local folder or a URL (as a string)."""
    from priorbake.cache.layout import store_path

    if not is_remote(str(cache_dir)):
        return str(store_path(cache_dir, scene_id, split))
    local = store_path("", scene_id, split)
    return str(join(str(cache_dir), *local.parts))


def _storage_options() -> dict:
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    return {"endpoint_url": endpoint} if endpoint else {}


def _filesystem(location: str):
    try:
        import fsspec

        fs, path = fsspec.core.url_to_fs(location, **_storage_options())
    except ImportError as exc:
        raise InputError(
            f"{location}: object storage needs the 's3' extra ({exc.name} is not installed): "
            f"pip install 'priorbake[s3]'"
        ) from None
    _check_bucket(fs, location, path)
    return fs, path


#: (protocol, endpoint, bucket) of the buckets this process has reached.
_REACHED: set[tuple[str, str, str]] = set()


def _endpoint() -> str:
    return _storage_options().get("endpoint_url") or "AWS's default endpoint"


def storage_error(exc: BaseException, location: Location | None = None) -> InputError | None:
    """One line for an object-storage failure the user can act on (no credentials, an
    endpoint that does not answer), or None for any other error (an OSError such as
    access denied has its own line).

    ``location``: the URL the error is about, when the caller knows it (botocore's
    connection errors name the object's URL themselves).
    """
    # botocore raises these; it is loaded only where a remote store was opened.
    boto = sys.modules.get("botocore.exceptions")
    what = None
    if boto is not None and isinstance(
        exc, (boto.NoCredentialsError, boto.PartialCredentialsError)
    ):
        what = (
            f"no credentials for object storage ({exc}); set AWS_ACCESS_KEY_ID and "
            f"AWS_SECRET_ACCESS_KEY (or AWS_PROFILE)"
        )
    elif boto is not None and isinstance(exc, boto.ConnectionError):
        what = (
            f"cannot reach the object store at {_endpoint()} ({exc}); check AWS_ENDPOINT_URL "
            f"and the network"
        )
    if what is None:
        return None
    where = f"{location}: " if location is not None else ""
    return InputError(f"{where}{what}, then rerun the same command (what is written is kept)")


def _check_bucket(fs, location: str, path: str) -> None:
    """Reach the bucket once per process, so that a wrong endpoint, missing credentials or
    a missing bucket is one line before any work, not a traceback from inside zarr."""
    protocol = location.split("://", 1)[0]
    if protocol not in ("s3", "s3a"):
        return
    bucket = path.split("/", 1)[0]
    key = (protocol, _endpoint(), bucket)
    if key in _REACHED:
        return
    try:
        fs.info(bucket)
    except PermissionError:
        pass  # a policy may grant a prefix and not the bucket: the store's own calls decide
    except FileNotFoundError:
        raise InputError(
            f"{location}: bucket '{bucket}' does not exist at {_endpoint()}; create it "
            f"or check the URL (and AWS_ENDPOINT_URL)"
        ) from None
    except Exception as exc:
        error = storage_error(exc, location)
        if error is None:
            raise
        raise error from None
    _REACHED.add(key)


def zarr_store(location: Location, *, read_only: bool = False):
    """What ``zarr.open_group`` takes: the path of a local store, an FsspecStore of a URL."""
    if not is_remote(location):
        return str(location)
    from zarr.storage import FsspecStore

    _filesystem(str(location))  # the bucket reached, or one line saying why not
    try:
        return FsspecStore.from_url(
            str(location), storage_options=_storage_options(), read_only=read_only
        )
    except ImportError as exc:
        raise InputError(
            f"{location}: object storage needs the 's3' extra ({exc.name} is not installed): "
            f"pip install 'priorbake[s3]'"
        ) from None


def write_text(location: Location, text: str) -> None:
    """Write a small file whole: renamed into place locally, one PUT remotely."""
    if is_remote(location):
        fs, path = _filesystem(str(location))
        fs.pipe_file(path, text.encode())
        return
    path = Path(location)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_text(location: Location) -> str | None:
    """A small file's text, or None when it does not exist."""
    if is_remote(location):
        fs, path = _filesystem(str(location))
        try:
            return fs.cat_file(path).decode()
        except FileNotFoundError:
            return None
    try:
        return Path(location).read_text()
    except FileNotFoundError:
        return None


def list_names(location: Location, suffix: str) -> list[str]:
    """Sorted names of the files directly in folder ``location`` that end with ``suffix``."""
    if is_remote(location):
        fs, path = _filesystem(str(location))
        try:
            entries = fs.ls(path, detail=False, refresh=True)
        except FileNotFoundError:
            return []
        return sorted(p.rsplit("/", 1)[-1] for p in entries if p.endswith(suffix))
    folder = Path(location)
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(suffix))


def exists(location: Location) -> bool:
    if is_remote(location):
        fs, path = _filesystem(str(location))
        return bool(fs.exists(path))
    return Path(location).exists()


def list_stores(cache_dir: Location) -> list[Location]:
    """Every ``<dataset>/<scene>.zarr`` store under a cache folder or URL, sorted."""
    if is_remote(cache_dir):
        fs, path = _filesystem(str(cache_dir))
        scheme = str(cache_dir).split("://", 1)[0]
        found = fs.glob(f"{path.rstrip('/')}/*/*.zarr")
        return sorted(f"{scheme}://{p}" for p in found)
    return sorted(p for p in Path(cache_dir).glob("*/*.zarr") if (p / "zarr.json").is_file())
