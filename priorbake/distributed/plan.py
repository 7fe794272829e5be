"""Planning a dataset bake: the scenes, the model's plan of each, the units."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from priorbake.cache.remote import store_location
from priorbake.distributed.units import WorkUnit, planning_model, units_for_scene
from priorbake.scene import expand_scenes, load_scene

__all__ = ["BakeRequest", "plan_bake"]


@dataclass(frozen=True)
class BakeRequest:
    """Everything a worker needs to load the model and the scenes of a bake.

    It is what the driver hands to Ray actors and SLURM tasks (picklable,
    small); each worker opens the model once and loads scenes on demand.
    """

    model: str
    scenes: tuple[str, ...]
    cache_dir: str = "cache"
    data_root: str | None = None
    weights: str | None = None
    spec: str | None = None
    device: str = "auto"
    scale: float = 1.0
    split: str = "train"
    prior: str | None = None
    undistort: bool = False
    force: bool = False
    options: dict = field(default_factory=dict)
    #: Single-view passes per unit (0: :data:`~priorbake.distributed.units.UNIT_VIEWS`).
    unit_views: int = 0

    def load_scene(self, spec: str):
        return load_scene(spec, self.data_root, split=self.split, undistort=self.undistort)

    @classmethod
    def from_options(
        cls, model: str, scenes: list[str], scenes_file: str | Path | None, **kwargs
    ) -> BakeRequest:
        specs = expand_scenes(scenes, scenes_file, kwargs.get("data_root"))
        options = {k: v for k, v in (kwargs.pop("options", None) or {}).items() if v is not None}
        return cls(model=model, scenes=tuple(specs), options=options, **kwargs)


def plan_bake(request: BakeRequest) -> list[WorkUnit]:
    """Every unit of the bake, scene by scene in the order named; no model is run.

    Planning opens no ONNX session (:func:`planning_model`), so it runs on a
    login node or a laptop without the weights' memory.
    """
    model = planning_model(
        request.model, weights=request.weights, spec=request.spec, options=request.options
    )
    prior = request.prior or model.name
    units: list[WorkUnit] = []
    for spec in request.scenes:
        scene = request.load_scene(spec)
        store = store_location(request.cache_dir, scene.id, scene.split)
        units += units_for_scene(scene, spec, model, prior, store, unit_views=request.unit_views)
    return units
