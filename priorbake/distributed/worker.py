"""Running work units: one model session, many units.

A :class:`UnitRunner` opens the model once (a Ray actor or a SLURM task holds
one) and runs units of any scene of the bake, loading a scene when its first
unit comes and keeping it for the next ones.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from priorbake.bake.pipeline import (
    BakeSummary,
    bake_passes,
    prior_attrs,
    scale_scene,
)
from priorbake.bake.provenance import scene_digests
from priorbake.bake.seams import THUMB, UnitSeams, context_slots, finish_seams
from priorbake.bake.summary import summary_attrs
from priorbake.cache.prior_writer import PriorWriter
from priorbake.cache.remote import Location
from priorbake.cache.shared import SharedStore, finish_prior, read_unit_records
from priorbake.distributed.plan import BakeRequest
from priorbake.distributed.units import WorkUnit, units_for_scene
from priorbake.errors import InputError
from priorbake.models.base import DepthKind
from priorbake.scene.types import Scene

__all__ = ["UnitResult", "UnitRunner", "finish", "finish_stores"]


@dataclass
class UnitResult:
    """What one unit did (picklable, for the driver's progress)."""

    unit: str
    store: str
    prior: str
    written: int = 0
    skipped: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    seconds_in_model: float = 0.0
    #: ``host:pid`` of the process that ran it (set by executors with remote workers).
    worker: str = ""


class _UnitPrior:
    """A prior writer for one unit: views go to the store, failures to the unit's record."""

    def __init__(self, writer: PriorWriter):
        self.writer = writer
        self.failed: dict[str, str] = {}
        self.normal_sources: dict[str, int] = {}

    def write_view(self, index, **maps) -> None:
        source = (maps.get("state") or {}).get("normal_source")
        if source:
            self.normal_sources[source] = self.normal_sources.get(source, 0) + 1
        self.writer.write_view(index, **maps)

    def mark_failed(self, index: int, reason: str, code: str = "prediction") -> None:
        # In the unit's record, not in state/failure: units must not race to create that array.
        self.failed[self.writer.names[index]] = reason


class UnitRunner:
    """Runs the units of one bake with one loaded model.

    Args:
        request: the bake (model, options, scenes, cache).
        model: an already loaded model; default: loaded from ``request`` on first use.
    """

    def __init__(self, request: BakeRequest, model=None):
        self.request = request
        self._model = model
        self._scene_spec: str | None = None
        #: (the scene as loaded, the scene at the bake's scale)
        self._scenes: tuple[Scene, Scene] | None = None
        self._units: list[WorkUnit] = []
        self._stores: dict[tuple[str, str], tuple[SharedStore, PriorWriter]] = {}

    @property
    def model(self):
        if self._model is None:
            from priorbake.models.registry import load_model

            r = self.request
            self._model = load_model(
                r.model, weights=r.weights, device=r.device, spec=r.spec, options=r.options
            )
        return self._model

    def _load(self, spec: str) -> tuple[Scene, Scene]:
        if spec != self._scene_spec:
            original = self.request.load_scene(spec)
            scene = scale_scene(original, self.request.scale)
            self._scenes = (original, scene)
            self._scene_spec = spec
            self._units = []
        assert self._scenes is not None, "a scene is loaded once its spec is recorded"
        return self._scenes

    def _writer(self, unit: WorkUnit, scene: Scene) -> tuple[SharedStore, PriorWriter]:
        key = (unit.store, unit.prior)
        if key not in self._stores:
            assert self._scenes is not None, "_writer runs after _load of the unit's scene"
            original = self._scenes[0]
            model = self.model
            store = SharedStore(
                unit.store,
                scene,
                scale=self.request.scale,
                creator=unit.index == 0,
                scene_attrs=scene_digests(original),
            ).open()
            prior = store.prior(
                unit.prior,
                prior_attrs(model),
                has_depth=model.depth_kind != "none",
                has_confidence=model.has_confidence,
                rows=self._seam_rows(),
            )
            self._stores = {key: (store, prior)}  # one scene at a time is enough
        return self._stores[key]

    def _plan(self) -> list:
        return [b for u in self._units for b in u.passes]

    def _measures_seams(self) -> bool:
        """As a serial bake: passes with context views of a model whose depth is aligned."""
        return self.model.depth_kind not in (DepthKind.SCENE, DepthKind.NONE) and any(
            set(b.run) - set(b.write) for b in self._plan()
        )

    def _seam_rows(self) -> dict:
        """The seam state arrays, as a serial bake of the plan makes them."""
        if not self._measures_seams():
            return {}
        width = max(len(s) for s in context_slots(self._plan()).values())
        return {
            "context_disagreement": ((width,), "float64"),
            "context_depth": ((width, THUMB, THUMB), "float32"),
        }

    def _check_unit(self, unit: WorkUnit, scene) -> WorkUnit:
        """The unit as this worker plans it; a different plan is refused, not written."""
        if not self._units:
            self._units = units_for_scene(
                scene,
                unit.scene,
                self.model,
                unit.prior,
                unit.store,
                unit_views=self.request.unit_views,
            )
        mine = self._units[unit.index] if unit.index < len(self._units) else None
        if mine is None or mine.passes != unit.passes or mine.names != unit.names:
            raise InputError(
                f"unit {unit.key}: this worker plans the scene differently (other images, "
                f"cameras or options than the driver); run every worker on the same inputs"
            )
        return mine

    def run(self, unit: WorkUnit, progress=None) -> UnitResult:
        """Bake one unit, unless it is done (every view done and its record written).

        A unit that was stopped part way is run again whole: it writes the
        same bytes for the views it had written, and its record then covers
        all of its views.
        """
        started = time.perf_counter()
        original, scene = self._load(unit.scene)
        mine = self._check_unit(unit, scene)
        store, prior = self._writer(unit, scene)
        result = UnitResult(unit.key, unit.store, unit.prior)
        with store.unit_lock(unit.prior, unit.key):
            done = prior.done
            # A record says this unit ended; a finished group (a serial bake's) says every
            # unit's views were written and summarised, though no unit ran.
            finished = prior.group.attrs.get("priorbake_prior", {}).get("status") == "complete"
            if all(done[i] for i in unit.write) and (
                finished or store.has_record(unit.prior, unit.key)
            ):
                result.skipped = len(unit.write)
                result.seconds = time.perf_counter() - started
                return result
            summary = BakeSummary(Path(unit.store), unit.prior, self.model.name, len(unit.write))
            sink = _UnitPrior(prior)
            # This worker's own pass objects: the seams know passes by identity.
            todo = [(b, list(b.write)) for b in mine.passes]
            seams = UnitSeams(self._plan(), prior.names) if self._measures_seams() else None
            bake_passes(
                original, scene, self.model, sink, todo, summary, progress=progress, seams=seams
            )
            seam_record = {}
            if seams is not None:
                seam_record = {
                    "context": seams.entries,
                    "context_views": seams.context_views(mine.passes),
                }
            store.write_record(
                unit.prior,
                unit.key,
                {
                    **seam_record,
                    "unit": unit.key,
                    "write": [scene.views[i].name for i in unit.write],
                    "methods": dict(sorted(summary.methods.items())),
                    "failed": dict(sorted(sink.failed.items())),
                    "normal_sources": dict(sorted(sink.normal_sources.items())),
                },
            )
        result.written = summary.written
        result.failed = dict(sink.failed)
        result.seconds_in_model = summary.seconds_in_model
        result.seconds = time.perf_counter() - started
        return result

    def close(self) -> None:
        if self._model is not None:
            self._model.close()


def finish(location: Location, prior: str) -> dict:
    """The finishing step of one prior group of a store: status, failures, and the summary
    attributes derived from the arrays exactly as a serial bake derives them."""

    def derive(group) -> dict:
        return {**summary_attrs(group), **finish_seams(group, read_unit_records(location, prior))}

    return finish_prior(location, prior, derive=derive)


def finish_stores(units: list[WorkUnit]) -> dict[tuple[str, str], dict]:
    """The finishing step of every (store, prior) the units wrote into."""
    targets = sorted({(u.store, u.prior) for u in units})
    return {t: finish(*t) for t in targets}
