"""Work units: a bake as a deterministic list of (scene, prior, passes).

A unit is a run of consecutive forward passes of one model over one scene:
one window for a multi-view model, a few dozen single-view passes for a
monocular one (so that a dataset of thousands of scenes is thousands of units,
not millions). Units only ever write their own views, so any two units may
run at once in different processes or machines.

The list depends only on the scenes (in the order named, duplicates dropped),
the model's plan (cameras and view names) and the options: every process of a
job computes the same list and ``--shard K/N`` picks the same units.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from priorbake.errors import InputError
from priorbake.models.base import Batch, PriorModel
from priorbake.scene.types import Scene

__all__ = [
    "UNIT_VIEWS",
    "WorkUnit",
    "dump_units",
    "parse_shard",
    "planning_model",
    "select_shard",
    "unit_record",
    "units_for_scene",
]

#: Views written by one unit of single-view passes (a multi-view window is one unit).
UNIT_VIEWS = 32


@dataclass(frozen=True)
class WorkUnit:
    """One unit: passes ``first .. first + len(passes) - 1`` of a scene's plan.

    Attributes:
        scene: the ``--scene`` value that loads the scene (a spec or a folder).
        scene_id: ``dataset/name``.
        prior: the prior group name.
        index: the unit's position in its scene's list (0-based).
        first: the plan index of its first pass.
        passes: the passes, as view indices into the scene's views.
        names: the scene's view names (shared by every unit of the scene).
        store: the store the unit writes into.
    """

    scene: str
    scene_id: str
    prior: str
    index: int
    first: int
    passes: tuple[Batch, ...]
    names: tuple[str, ...] = field(repr=False)
    store: str = ""

    @property
    def key(self) -> str:
        """``dtu/scan24:vggt:0003``: unique in a bake, and a file name once ``/`` is replaced."""
        return f"{self.scene_id}:{self.prior}:{self.index:04d}"

    @property
    def write(self) -> list[int]:
        return sorted({i for b in self.passes for i in b.write})

    @property
    def run(self) -> list[int]:
        return sorted({i for b in self.passes for i in b.run})


def units_for_scene(
    scene: Scene, spec: str, model: PriorModel, prior: str, store: str, *, unit_views: int = 0
) -> list[WorkUnit]:
    """The units of one scene, in plan order.

    A pass that writes several views (a window) is a unit of its own;
    consecutive passes that write one view each are grouped, at most
    ``unit_views`` (default :data:`UNIT_VIEWS`) to a unit.
    """
    unit_views = unit_views or UNIT_VIEWS
    batches = model.plan(scene)
    names = tuple(v.name for v in scene.views)
    groups: list[tuple[int, list[Batch]]] = []
    written = 0
    for k, batch in enumerate(batches):
        single = len(batch.write) == 1 and len(groups[-1][1][-1].write) == 1 if groups else False
        if single and written + 1 <= unit_views:
            groups[-1][1].append(batch)
            written += len(batch.write)
        else:
            groups.append((k, [batch]))
            written = len(batch.write)
    return [
        WorkUnit(spec, scene.id, prior, n, first, tuple(passes), names, store)
        for n, (first, passes) in enumerate(groups)
    ]


def parse_shard(text: str) -> tuple[int, int]:
    """``"3/16"`` -> (3, 16): shard K of N, 1 <= K <= N."""
    try:
        k, n = (int(p) for p in str(text).split("/"))
    except ValueError:
        raise InputError(f"--shard: expected K/N such as 3/16, got {text!r}") from None
    if n < 1 or not 1 <= k <= n:
        raise InputError(f"--shard: K/N needs 1 <= K <= N, got {text!r}")
    return k, n


def select_shard(units: list[WorkUnit], shard: tuple[int, int] | None) -> list[WorkUnit]:
    """Shard K of N: the units at positions K-1, K-1+N, ... of the whole list.

    Round robin rather than contiguous blocks, so that each shard gets some
    of every scene and the shards finish at about the same time.
    """
    if shard is None:
        return list(units)
    k, n = shard
    return [u for pos, u in enumerate(units) if pos % n == k - 1]


def unit_record(unit: WorkUnit) -> dict:
    """The JSON object ``priorbake plan --json`` prints for a unit."""
    names = unit.names
    return {
        "unit": unit.key,
        "scene": unit.scene_id,
        "prior": unit.prior,
        "index": unit.index,
        "store": unit.store,
        "passes": [
            {
                "pass": unit.first + k,
                "run": [names[i] for i in b.run],
                "write": [names[i] for i in b.write],
            }
            for k, b in enumerate(unit.passes)
        ],
        "run": [names[i] for i in unit.run],
        "write": [names[i] for i in unit.write],
    }


def planning_model(
    name: str,
    *,
    weights: str | Path | None = None,
    spec: str | Path | None = None,
    options: dict | None = None,
) -> PriorModel:
    """A model that can plan but not run: no ONNX session is opened.

    VGGT reads only the declared frame count of its export (a fixed-frame
    export clips ``--max-frames``), when the file is there; single-view
    models plan one view per pass; plane sweep needs no weights at all.
    """
    from priorbake.models.registry import MODELS, default_weights

    options = {k: v for k, v in (options or {}).items() if v is not None}
    if spec is None and name not in MODELS:
        known = ", ".join(sorted(MODELS))
        raise InputError(
            f"--model: unknown model '{name}' (known: {known}); for another single-view model pass --spec FILE"
        )
    if name == "planesweep" and spec is None:
        from priorbake.models.planesweep.model import PlaneSweepModel

        return PlaneSweepModel(**options)
    if name == "vggt" and spec is None:
        from priorbake.models.vggt.model import VGGTModel

        path = Path(weights) if weights else default_weights(name)
        return VGGTModel.planner(path, **options)
    return _SingleViewPlanner(name)


class _SingleViewPlanner(PriorModel):
    """One view per pass (the default plan), for a single-view model's name."""

    kind = "monocular"
    depth_kind = "none"

    def __init__(self, name: str):
        self.name = name

    def attrs(self) -> dict:
        raise NotImplementedError("a planning model has no provenance; load the model to bake")

    def run(self, scene, batch, images):
        raise NotImplementedError("a planning model does not run; load the model to bake")


def dump_units(units: list[WorkUnit]) -> str:
    """One JSON object per line, as ``priorbake plan --json`` prints them."""
    return "\n".join(json.dumps(unit_record(u)) for u in units)
