"""Files priorbake ships: the JSON Schemas and the model guide.

The schemas' only copy is ``schemas/`` at the top of the repository; the wheel
carries it as the package ``priorbake.schemas``. A source checkout (the package
imported from the repository, editable installs included) reads the folder
itself.
"""

from __future__ import annotations

import json
import re
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["conforms", "model_guide", "schema", "schema_names"]


def _schemas_dir():
    try:
        return resources.files("priorbake.schemas")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parent.parent / "schemas"


def schema_names() -> list[str]:
    """File names of every schema shipped, sorted."""
    return sorted(p.name for p in _schemas_dir().iterdir() if p.name.endswith(".json"))


@cache
def schema(name: str) -> dict:
    """The JSON Schema ``name`` (``"cache-1.json"``) as a dict."""
    return json.loads(_schemas_dir().joinpath(name).read_text("utf-8"))


def model_guide() -> str:
    """The model guide (where each model comes from, its I/O contract), as Markdown."""
    return resources.files("priorbake.models").joinpath("guide.md").read_text("utf-8")


# --------------------------------------------------------------------------- a fast "certainly valid"
# jsonschema costs 30-80 ms to import (its format checkers pull in idna, rfc3339 and more) and a few
# ms to build a validator, on every run that writes a store. The shipped schemas use a small set of
# keywords; for those the check below decides as jsonschema's Draft 2020-12 validator does, and
# answers None ("ask jsonschema") for anything else: only an instance it finds certainly valid
# skips jsonschema, so every error message still comes from jsonschema.

_JSON_TYPES = (dict, list, str, int, float, bool, type(None))
_ANNOTATIONS = frozenset(
    ("$schema", "$id", "$defs", "$comment", "title", "description", "default", "examples",
     "then", "else")  # then/else: decided with their "if"
)  # fmt: skip


def conforms(instance: Any, name: str) -> bool:
    """True when ``instance`` certainly conforms to the shipped schema ``name``; False when
    unsure or invalid (then jsonschema decides and words the error)."""
    root = schema(name)
    return _check(instance, root, root) is True


def _all(results) -> bool | None:
    """Three-valued AND: False when any is False, else None when any is unsure, else True."""
    out: bool | None = True
    for r in results:
        if r is False:
            return False
        if r is None:
            out = None
    return out


def _check(x: Any, s: Any, root: dict) -> bool | None:
    if not isinstance(s, dict) or type(x) not in _JSON_TYPES:
        return None
    results = []
    for key, value in s.items():
        keyword = _KEYWORDS.get(key)
        if keyword is not None:
            results.append(keyword(x, value, s, root))
        elif key not in _ANNOTATIONS:
            results.append(None)  # a keyword not handled here: jsonschema decides
    return _all(results)


def _is_type(x: Any, t: str) -> bool | None:
    if t == "integer":
        if type(x) is float:
            return None if x.is_integer() else False  # 1.0: depends on the draft's checker
        return type(x) is int
    if t == "number":
        return type(x) in (int, float)
    kinds = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
    return type(x) is kinds[t] if t in kinds else None


def _type(x, t, s, root) -> bool | None:
    results = [_is_type(x, one) for one in ([t] if isinstance(t, str) else t)]
    return True if True in results else None if None in results else False


def _equal(a: Any, b: Any) -> bool | None:
    """jsonschema's ``equal`` for scalars (True is not 1); None for containers."""
    if isinstance(a, list | dict) or isinstance(b, list | dict) or type(b) not in _JSON_TYPES:
        return None
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    return bool(a == b)


def _enum(x, values, s, root) -> bool | None:
    results = [_equal(x, v) for v in values]
    return True if True in results else None if None in results else False


def _number(test):
    return lambda x, v, s, root: test(x, v) if type(x) in (int, float) else True


def _sized(kind, test):
    return lambda x, v, s, root: test(len(x), v) if type(x) is kind else True


def _properties(x, props, s, root) -> bool | None:
    if type(x) is not dict:
        return True
    return _all(_check(x[k], sub, root) for k, sub in props.items() if k in x)


def _additional(x, sub, s, root) -> bool | None:
    if type(x) is not dict:
        return True
    if "patternProperties" in s:
        return None
    extra = [k for k in x if k not in s.get("properties", {})]
    if sub is False:
        return not extra
    return _all(_check(x[k], sub, root) for k in extra)


def _items(x, sub, s, root) -> bool | None:
    if type(x) is not list:
        return True
    return None if "prefixItems" in s else _all(_check(item, sub, root) for item in x)


def _ref(x, ref, s, root) -> bool | None:
    if not (isinstance(ref, str) and ref.startswith("#/$defs/")):
        return None
    target = root.get("$defs", {}).get(ref[len("#/$defs/") :])
    return None if target is None else _check(x, target, root)


def _one_of(x, subs, s, root) -> bool | None:
    results = [_check(x, sub, root) for sub in subs]
    return None if None in results else results.count(True) == 1


def _if(x, cond, s, root) -> bool | None:
    met = _check(x, cond, root)
    then = _check(x, s["then"], root) if "then" in s else True
    other = _check(x, s["else"], root) if "else" in s else True
    if met is None:
        return True if then is True and other is True else None
    return then if met else other


_KEYWORDS = {
    "type": _type,
    "const": lambda x, v, s, root: _equal(x, v),
    "enum": _enum,
    "pattern": lambda x, v, s, root: re.search(v, x) is not None if type(x) is str else True,
    "minLength": _sized(str, lambda n, v: n >= v),
    "maxLength": _sized(str, lambda n, v: n <= v),
    "minItems": _sized(list, lambda n, v: n >= v),
    "maxItems": _sized(list, lambda n, v: n <= v),
    "minimum": _number(lambda x, v: x >= v),
    "maximum": _number(lambda x, v: x <= v),
    "exclusiveMinimum": _number(lambda x, v: x > v),
    "exclusiveMaximum": _number(lambda x, v: x < v),
    "required": lambda x, v, s, root: all(k in x for k in v) if type(x) is dict else True,
    "dependentRequired": lambda x, deps, s, root: (
        all(r in x for k, need in deps.items() if k in x for r in need) if type(x) is dict else True
    ),
    "properties": _properties,
    "additionalProperties": _additional,
    "items": _items,
    "$ref": _ref,
    "allOf": lambda x, subs, s, root: _all(_check(x, sub, root) for sub in subs),
    "oneOf": _one_of,
    "if": _if,
}
