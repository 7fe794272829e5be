"""The documentation: its links resolve, nothing points outside the repository, and the plain
zarr reader of docs/cache-format.md reads a store the way priorbake does."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import priorbake
from priorbake.cache import CacheWriter
from priorbake.scene.types import Scene, View
from tests.support.paths import REPO

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
# Split so that this file does not contain what it looks for.
OUTSIDE = "../" + "shared"
ALLOWED_OUTSIDE = {"tests/support/paths.py"}

_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
_FENCE = re.compile(r"^\s*(```|~~~)")


def _prose(text: str) -> list[str]:
    """The lines of a Markdown file outside fenced code blocks."""
    lines, fenced = [], False
    for line in text.splitlines():
        if _FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            lines.append(line)
    return lines


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {
        _anchor(line.lstrip("#"))
        for line in _prose(path.read_text("utf-8"))
        if re.match(r"^#{1,6} ", line)
    }


def _links(path: Path) -> list[str]:
    return [m for line in _prose(path.read_text("utf-8")) for m in _LINK.findall(line)]


def test_docs_exist():
    names = {p.name for p in DOCS}
    assert {"README.md", "architecture.md", "cache-format.md", "conventions.md"} <= names


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_relative_links_resolve(doc):
    broken = []
    for target in _links(doc):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, fragment = target.partition("#")
        resolved = (doc.parent / file_part).resolve() if file_part else doc
        if not resolved.exists():
            broken.append(f"{target} (no {resolved})")
        elif fragment and resolved.suffix == ".md" and fragment not in _anchors(resolved):
            broken.append(f"{target} (no heading #{fragment} in {resolved.name})")
        elif REPO.resolve() not in (resolved, *resolved.parents):
            broken.append(f"{target} (outside the repository)")
    assert broken == [], f"{doc.name}: broken links: {broken}"


def test_no_tracked_file_refers_outside_the_repository():
    if shutil.which("git") is not None and (REPO / ".git").exists():
        files = subprocess.run(
            ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True
        ).stdout.split(b"\0")
        names = [f.decode() for f in files if f]
    else:  # an unpacked source tree: every file but the ignored kinds
        ignored = {".venv", ".git", "__pycache__", ".pytest_cache", ".ruff_cache", ".mypy_cache"}
        names = [
            str(p.relative_to(REPO))
            for p in REPO.rglob("*")
            if p.is_file() and not ignored & set(p.relative_to(REPO).parts)
        ]
    needle = OUTSIDE.encode()
    offenders = []
    for name in names:
        path = REPO / name
        if name in ALLOWED_OUTSIDE or not path.is_file():
            continue
        if needle in path.read_bytes():
            offenders.append(name)
    assert offenders == [], f"files that refer to {OUTSIDE}: {offenders}"


def _plain_zarr_reader():
    """``read_depth`` from the code block under "Reading it with a plain zarr client"."""
    text = (REPO / "docs" / "cache-format.md").read_text("utf-8")
    section = text.split("## Reading it with a plain zarr client", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    tree = ast.parse(code)
    # The imports and the function; the example call names a store that is not here.
    tree.body = [
        n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom | ast.FunctionDef)
    ]
    namespace: dict = {}
    exec(compile(tree, "docs/cache-format.md", "exec"), namespace)
    return namespace["read_depth"]


def _store_with_two_sizes(root: Path) -> Path:
    """A store of 3 views (8x6, 5x4, 8x6) whose first two are written, the third not."""
    views = []
    for i, (w, h) in enumerate(((8, 6), (5, 4), (8, 6))):
        image = root / "images" / f"{i:04d}.png"
        image.parent.mkdir(parents=True, exist_ok=True)
        image.write_bytes(b"x" * (10 + i))
        K = np.array([[10.0 + i, 0, w / 2], [0, 11.0, h / 2], [0, 0, 1]])
        cam_from_world = np.hstack([np.eye(3), [[float(i)], [0.0], [1.0]]])
        views.append(View(image.name, image, (w, h), K, cam_from_world))
    scene = Scene("docs/scene", "colmap", root, root / "images", views)
    attrs = {
        "model": "m",
        "kind": "monocular",
        "weights": None,
        "runtime": {},
        "preprocess": {},
        "options": {},
        "outputs": {},
        "depth": {"kind": "scene", "units": "scene", "aligned": "native"},
        "normal": {"frame": "opencv_camera", "source": "depth"},
        "confidence": {"normalization": "none"},
    }
    path = root / "cache" / "docs" / "scene.zarr"
    rng = np.random.default_rng(0)
    with CacheWriter(path, scene) as cache:
        prior = cache.prior("m", attrs)
        for i in (0, 1):
            w, h = views[i].size
            depth = rng.uniform(1, 2, (h, w)).astype(np.float32)
            depth[0, 0] = np.nan
            prior.write_view(i, depth=depth, normal=np.zeros((h, w, 3), np.float32))
        prior.finish()
        cache.finish()
    return path


def test_plain_zarr_reader_matches_open_cache(tmp_path):
    read_depth = _plain_zarr_reader()
    path = _store_with_two_sizes(tmp_path)
    cache = priorbake.open_cache(path)
    for name in ("0000.png", "0001.png"):
        view = cache.prior("m")[name]
        depth, K, cam_from_world = read_depth(str(path), "m", name)
        assert depth.dtype == np.float32
        assert depth.shape == (view.size[1], view.size[0])
        np.testing.assert_array_equal(depth, view.depth)
        np.testing.assert_array_equal(K, view.K)
        np.testing.assert_array_equal(cam_from_world, view.cam_from_world)
    with pytest.raises(ValueError, match="0002.png of prior m is not written yet"):
        read_depth(str(path), "m", "0002.png")


@pytest.mark.parametrize(
    "doc", [*DOCS, REPO / "priorbake" / "models" / "guide.md"], ids=lambda p: p.name
)
def test_repository_paths_named_in_docs_exist(doc):
    """A path such as `priorbake/models/spec/builtin/x.toml` that a doc tells users to copy
    or read is there (the model guide named a priorbake/specs/ folder that never was)."""
    named = set(
        re.findall(r"`((?:priorbake|bench|docs|tests|schemas)/[\w./-]+\.\w+)`", doc.read_text())
    )
    missing = sorted(p for p in named if not (REPO / p).exists())
    assert missing == [], f"{doc.name} names files that do not exist: {missing}"
