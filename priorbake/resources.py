"""Files priorbake ships: the JSON Schemas and the model guide.

The schemas' only copy is ``schemas/`` at the top of the repository; the wheel
carries it as the package ``priorbake.schemas``. A source checkout (the package
imported from the repository, editable installs included) reads the folder
itself.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from pathlib import Path

__all__ = ["model_guide", "schema", "schema_names"]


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
