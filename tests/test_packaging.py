"""The wheel carries what an installed priorbake reads: every schema, the built-in specs, the guide."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from tests.support.paths import REPO as REPO_ROOT

ROOT = REPO_ROOT


def _tree_packages() -> list[str]:
    pkgs = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "priorbake").rglob("__init__.py")
    }
    return sorted(pkgs | {"priorbake.schemas", "priorbake.models.spec.builtin"})


def test_the_listed_packages_are_the_tree():
    listed = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert sorted(listed) == _tree_packages()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        pytest.fail(f"pip wheel failed: {proc.stderr[-2000:]}")
    (whl,) = out.glob("priorbake-*.whl")
    return whl


def test_wheel_has_every_schema_and_the_guide(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for schema in sorted((ROOT / "schemas").glob("*.json")):
        assert f"priorbake/schemas/{schema.name}" in names
    assert "priorbake/models/guide.md" in names
    for spec in (ROOT / "priorbake" / "models" / "spec" / "builtin").glob("*.toml"):
        assert f"priorbake/models/spec/builtin/{spec.name}" in names


def test_installed_package_loads_every_schema(wheel, tmp_path):
    target = tmp_path / "site"
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(target)
    code = (
        "import priorbake, priorbake.resources as r, priorbake.models.spec.model as s;"
        f"assert priorbake.__file__.startswith({str(target)!r}), priorbake.__file__;"
        "names = r.schema_names(); [r.schema(n) for n in names];"
        "print(len(names), len(s.builtin_specs()), len(r.model_guide()))"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    n_schemas, n_specs, guide_chars = (int(x) for x in proc.stdout.split())
    assert n_schemas == len(list((ROOT / "schemas").glob("*.json")))
    assert n_specs == 3
    assert guide_chars > 1000
