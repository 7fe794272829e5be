"""Versioned I/O: readers and migrations registered per (element kind, major version).

A store has two kinds of element, each stamped with its own format version
in its attributes: the ``root`` group (``attrs["priorbake"]``) and each
``prior`` group (``attrs["priorbake_prior"]``). As in anndata's IO registry,
reading an element dispatches on (kind, major): a registered reader (a JSON
Schema in ``schemas/``) validates it; an older major with a registered
migration is upgraded, one major at a time, by :func:`migrate_store`, which
the caller runs under the writer's lock; any other version is refused with a
message that names the version, the element's path and which priorbake
reads it.

Writers never stamp versions themselves: :func:`stamp` adds ``format``,
``version`` and ``writer`` to whatever attributes a writer produces, just
before they are validated and written.

A prior group of a store written before priors carried their own stamp
(format 1.0) has the root's version.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from priorbake import __version__
from priorbake.cache.layout import array_keys
from priorbake.cache.remote import Location
from priorbake.errors import InputError, VersionError
from priorbake.resources import conforms, schema

__all__ = [
    "ATTRS_KEY",
    "FORMAT",
    "VERSION",
    "Element",
    "NeedsMigration",
    "migrate_store",
    "parse_version",
    "read_element",
    "register_migration",
    "register_reader",
    "stamp",
]

FORMAT = "priorbake-cache"
#: The version this priorbake writes, for every element kind.
VERSION = "1.1"
#: The attribute that holds each element kind's priorbake attributes.
ATTRS_KEY = {"root": "priorbake", "prior": "priorbake_prior"}
_FORMATS = {"root": FORMAT, "prior": "priorbake-prior"}


@dataclass(frozen=True)
class Element:
    """A stamped element as read: its kind, version, and validated attributes."""

    kind: str
    version: tuple[int, int]
    attrs: dict


class NeedsMigration(VersionError):
    """An element of an older major version that a registered migration upgrades."""


#: (kind, major) -> the JSON Schema (file in schemas/) that validates it.
_READERS: dict[tuple[str, int], str] = {}
#: (kind, major) -> migration(attrs, group) -> attrs at major + 1 (unstamped).
_MIGRATIONS: dict[tuple[str, int], Callable[[dict, object], dict]] = {}


def register_reader(kind: str, major: int, schema_name: str) -> None:
    """Declare that elements of ``kind`` at ``major`` are read, validated by ``schema_name``."""
    _READERS[(kind, major)] = schema_name


def register_migration(kind: str, major: int):
    """Decorator: ``fn(attrs, group) -> attrs`` upgrades ``kind`` from ``major`` to ``major + 1``.

    The function may rewrite the group's arrays (it runs under the writer's
    lock) and returns the element's new attributes; the version is stamped
    by :func:`migrate_store`.
    """

    def register(fn):
        _MIGRATIONS[(kind, major)] = fn
        return fn

    return register


def _readable_majors(kind: str) -> list[int]:
    return sorted(m for k, m in _READERS if k == kind)


def stamp(kind: str, attrs: dict) -> dict:
    """``attrs`` with this priorbake's ``format``, ``version`` and ``writer`` for ``kind``."""
    stamped = {**attrs, "version": VERSION, "writer": {"name": "priorbake", "version": __version__}}
    if kind == "root":
        stamped["format"] = FORMAT
    else:
        stamped.pop("format", None)
        stamped = {"format": _FORMATS[kind], **stamped}
    return stamped


def parse_version(text, where) -> tuple[int, int]:
    try:
        major, minor = (int(p) for p in str(text).split("."))
    except ValueError:
        raise VersionError(
            f"{where}: cache format version {text!r} is not MAJOR.MINOR; the store is damaged"
        ) from None
    return major, minor


def _what(kind: str) -> str:
    return "cache format version" if kind == "root" else "prior format version"


def read_element(
    kind: str, attrs, where: Location, *, default_version: str | None = None
) -> Element:
    """Check an element's stamp and validate its attributes with its version's reader.

    Args:
        kind: ``root`` or ``prior``.
        attrs: the element's priorbake attributes.
        where: its path, for messages.
        default_version: the version of an element that carries none (priors of 1.0 stores).
    Raises:
        NeedsMigration: an older version with a migration (run :func:`migrate_store`).
        VersionError: another format, or a version this priorbake cannot read.
        InputError: attributes that break their version's schema.
    """
    if not isinstance(attrs, dict):
        attrs = {}
    fmt = attrs.get("format", _FORMATS[kind] if kind == "prior" else None)
    if fmt != _FORMATS[kind]:
        if kind == "root":
            raise VersionError(
                f"{where}: not a priorbake cache (attrs['priorbake'].format is {fmt!r}, "
                f"expected {FORMAT!r}); pass the .zarr folder that `priorbake run` wrote"
            )
        raise VersionError(f"{where}: format {fmt!r} is not a priorbake prior group")
    text = attrs.get("version", default_version)
    major, minor = parse_version(text, where)
    readable = _readable_majors(kind)
    writer = (attrs.get("writer") or {}).get("version")
    if (kind, major) in _READERS:
        _validate(attrs, _READERS[(kind, major)], where)
        return Element(kind, (major, minor), attrs)
    if major > max(readable):
        writer = writer or "a newer priorbake"
        raise VersionError(
            f"{where}: {_what(kind)} {major}.{minor} (written by priorbake {writer}) is newer "
            f"than this priorbake {__version__} reads (format {max(readable)}.x); "
            f"upgrade priorbake to {writer} or later"
        )
    if _migration_path(kind, major):
        raise NeedsMigration(
            f"{where}: {_what(kind)} {major}.{minor} needs a migration to "
            f"{max(readable)}.x; open it for writing (`priorbake run`) to migrate it"
        )
    by = f"priorbake {writer}" if writer else "the priorbake that wrote it"
    raise VersionError(
        f"{where}: {_what(kind)} {major}.{minor} is older than this priorbake reads "
        f"({max(readable)}.x) and no migration exists (read it with {by}); rebake the scene "
        f"with `priorbake run --force`"
    )


def _migration_path(kind: str, major: int) -> bool:
    while (kind, major) not in _READERS:
        if (kind, major) not in _MIGRATIONS:
            return False
        major += 1
    return True


def _validate(instance: dict, schema_name: str, where) -> None:
    if conforms(instance, schema_name):
        return  # certainly valid: no need to import jsonschema (resources.conforms)
    import jsonschema

    validator = jsonschema.Draft202012Validator(schema(schema_name))
    errors = sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        field = ".".join(str(p) for p in err.absolute_path) or "(root)"
        raise InputError(f"{where}: attribute {field}: {err.message} (schemas/{schema_name})")


def _upgrade(kind: str, attrs: dict, group, where, default_version=None) -> dict | None:
    """The element's attributes at a readable version, or None when it already reads."""
    major, _ = parse_version(attrs.get("version", default_version), where)
    if (kind, major) in _READERS:
        return None
    try:
        read_element(kind, attrs, where, default_version=default_version)
    except NeedsMigration:
        pass  # anything else (newer, no migration) propagates
    while (kind, major) not in _READERS:
        attrs = _MIGRATIONS[(kind, major)](dict(attrs), group)
        major += 1
        attrs["version"] = f"{major}.0"
    upgraded = stamp(kind, attrs)  # migrations end at this priorbake's major
    read_element(kind, upgraded, where)
    return upgraded


def migrate_store(path: Path, root_group) -> bool:
    """Upgrade every element of a store to a version this priorbake reads, in place.

    The caller holds the store's lock. Prior groups are upgraded first and the
    root last, each stamped as it is done, so a migration stopped half way is
    taken up again by the next one. Returns True when anything changed.
    """
    key = ATTRS_KEY["root"]
    root_attrs = dict(root_group.attrs.get(key, {}))
    root_version = root_attrs.get("version")
    changed = False
    if "priors" in root_group:
        priors = root_group["priors"]
        for name in sorted(priors.group_keys()):
            group = priors[name]
            attrs = dict(group.attrs.get(ATTRS_KEY["prior"], {}))
            upgraded = _upgrade("prior", attrs, group, Path(path) / "priors" / name, root_version)
            if upgraded is None and "version" not in attrs:
                # Made explicit before the root is restamped by a newer writer.
                upgraded = {**attrs, "version": root_version}
            if upgraded is not None:
                group.attrs[ATTRS_KEY["prior"]] = upgraded
                changed = True
    upgraded = _upgrade("root", root_attrs, root_group, Path(path))
    if upgraded is not None:
        root_group.attrs[key] = upgraded
        changed = True
    return changed


register_reader("root", 1, "cache-1.json")
register_reader("prior", 1, "prior-1.json")


@register_migration("root", 0)
def _root_0_to_1(attrs: dict, group) -> dict:
    # Format 0.x had the same root attributes; only the stamp changes.
    return attrs


@register_migration("prior", 0)
def _prior_0_to_1(attrs: dict, group) -> dict:
    # Format 0.x priors did not list their arrays, status or failed views:
    # they are read off the group.
    from priorbake.cache.integrity import complete_done_views
    from priorbake.cache.store import read_flags

    complete_done_views(group)
    arrays = array_keys(group)
    done = read_flags(group["done"]) if "done" in arrays else None
    attrs.setdefault("arrays", arrays)
    attrs.setdefault("failed", {})
    attrs["status"] = "complete" if done is not None and bool(done.all()) else "partial"
    return attrs
