"""resources.conforms: a fast "certainly valid" that never disagrees with jsonschema."""

from __future__ import annotations

import copy
import json
import random
import tomllib

import jsonschema
import pytest
import zarr

from priorbake.models.spec.model import _specs_dir, builtin_specs
from priorbake.resources import conforms, schema, schema_names
from tests.cache.test_cache import ATTRS, make_scene, write_all


def _written_attrs(tmp_path) -> dict[str, list[dict]]:
    """The root and prior attributes a real write leaves, per schema."""
    path = tmp_path / "c.zarr"
    write_all(path, make_scene(tmp_path / "scene"))
    group = zarr.open_group(str(path), mode="r")
    return {
        "cache-1.json": [dict(group.attrs["priorbake"])],
        "prior-1.json": [dict(group["priors/p"].attrs["priorbake_prior"])],
    }


def _specs() -> list[dict]:
    return [
        tomllib.loads((_specs_dir() / f"{name}.toml").read_text("utf-8"))
        for name in builtin_specs()
    ]


#: Values a mutation puts in place of any value: each JSON type, and the ones
#: where Python and JSON Schema disagree (True is not 1; 1.0 may be an integer).
REPLACEMENTS = [None, True, False, 0, 1, -1, 1.0, 0.5, 2, 3, "", "x", "a" * 64, [], {}, [1],
                {"a": 1}]  # fmt: skip


def _paths(x, prefix=()):
    yield prefix
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, (*prefix, i))


def _mutants(instance, rng: random.Random, n: int):
    paths = [p for p in _paths(instance) if p]
    for _ in range(n):
        out = copy.deepcopy(instance)
        path = rng.choice(paths)
        parent = out
        for part in path[:-1]:
            parent = parent[part]
        what = rng.random()
        if what < 0.2 and isinstance(parent, dict):
            del parent[path[-1]]
        elif what < 0.3 and isinstance(parent, dict):
            parent[f"extra{rng.randrange(3)}"] = rng.choice(REPLACEMENTS)
        else:
            parent[path[-1]] = copy.deepcopy(rng.choice(REPLACEMENTS))
        yield out


@pytest.fixture(scope="module")
def instances(tmp_path_factory) -> dict[str, list[dict]]:
    found = _written_attrs(tmp_path_factory.mktemp("attrs"))
    found["prior-1.json"].append(
        {**ATTRS, "status": "partial", "arrays": ["done"], "weights": None}
    )
    found["model-spec.schema.json"] = _specs()
    return found


def test_every_shipped_schema_is_covered(instances):
    assert sorted(instances) == schema_names()


def test_what_priorbake_writes_and_ships_is_certainly_valid(instances):
    # The fast path is what keeps jsonschema out of `priorbake run`: it must hold for these.
    for name, found in instances.items():
        for instance in found:
            assert conforms(instance, name), (name, instance)


def test_certainly_valid_only_where_jsonschema_finds_no_error(instances):
    rng = random.Random(0)
    taken = 0
    for name, found in instances.items():
        validator = jsonschema.Draft202012Validator(schema(name))
        for instance in found:
            for mutant in _mutants(instance, rng, 400):
                fast = conforms(mutant, name)
                errors = list(validator.iter_errors(mutant))
                assert not (fast and errors), (name, json.dumps(mutant), errors[0].message)
                taken += fast
    assert taken > 100  # mutants that stay valid (an extra key, 1 for 2) take the fast path too


@pytest.mark.parametrize(
    ("instance", "sub"),
    [
        (1.0, {"type": "integer"}),  # jsonschema's draft decides
        (True, {"enum": [1]}),  # True is not 1
        ([1], {"const": [1]}),  # containers: jsonschema compares
        ("x", {"format": "date"}),  # keywords not handled here
    ],
)
def test_unsure_cases_are_left_to_jsonschema(monkeypatch, instance, sub):
    from priorbake import resources

    monkeypatch.setattr(resources, "schema", lambda name: sub)
    assert not conforms(instance, "any.json")
