"""What every prior model gives the bake loop.

A model plans its forward passes over a scene (:class:`Batch`), runs one pass
on decoded images and returns, per view, maps already resampled to that view's
own size (:class:`ViewPrediction`). Alignment to scene units, normals from
depth, confidence normalisation and writing are the bake loop's job
(``priorbake.bake.pipeline``), so that every model gets them the same way.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Generic, Self, TypeVar

import numpy as np

from priorbake.scene.images import LoadedImage
from priorbake.scene.types import Scene

__all__ = ["Batch", "BatchResult", "DepthKind", "PriorModel", "StateT", "ViewPrediction"]


class DepthKind(StrEnum):
    """What ``ViewPrediction.depth_model`` holds; the value is what the cache stores.

    Model specs name their depth outputs ``disparity``, ``relative_depth`` and
    ``metric_depth`` (``priorbake.models.spec.model.DEPTH_OUTPUT_KINDS`` maps them here).
    """

    #: Affine-invariant inverse depth (Depth-Anything relative).
    DISPARITY = "disparity"
    #: Depth up to scale and shift (VGGT, per forward pass).
    RELATIVE = "relative"
    #: Metric depth (Depth-Anything metric), still aligned when sparse points exist.
    METRIC = "metric"
    #: Already in scene units (plane sweep), never re-aligned.
    SCENE = "scene"
    #: The model predicts no depth (StableNormal).
    NONE = "none"


#: The type of a model's own state between :meth:`PriorModel.run` and :meth:`PriorModel.finish`.
StateT = TypeVar("StateT")


@dataclass
class ViewPrediction:
    """A model's maps for one view, at the view's own size (H, W).

    Attributes:
        depth_model: (H, W) float32 raw model depth or disparity, or None.
        confidence_raw: (H, W) float32 raw model confidence, or None.
        normal: (H, W, 3) float32 normals predicted by the model, converted to
            the OpenCV camera frame (unit, facing the camera), or None.
    """

    depth_model: np.ndarray | None = None
    confidence_raw: np.ndarray | None = None
    normal: np.ndarray | None = None


@dataclass
class Batch:
    """One forward pass: the views fed to the model, and those written from it.

    ``write`` is a subset of ``run``; the rest of ``run`` is context.
    """

    run: list[int]
    write: list[int]

    def __post_init__(self) -> None:
        missing = set(self.write) - set(self.run)
        if missing:
            raise ValueError(f"Batch writes views it does not run: {sorted(missing)}")


@dataclass
class BatchResult(Generic[StateT]):
    """What one forward pass returns.

    Attributes:
        predictions: one :class:`ViewPrediction` per index of ``batch.run``.
        cam_from_world: model-predicted (3, 4) cameras in the model's own frame,
            per view index (VGGT's ``pose_enc``), or None. The bake loop uses
            them for a per-pass similarity to the scene's cameras.
        seconds_in_model: time spent inside ``session.run`` for this pass.
        state: the model's own record of the pass (a dataclass the model
            defines): what :meth:`PriorModel.run` hands :meth:`PriorModel.finish`,
            and what ``finish`` reports back; the bake loop never reads it.
    """

    predictions: dict[int, ViewPrediction]
    cam_from_world: dict[int, np.ndarray] | None = None
    seconds_in_model: float = 0.0
    state: StateT | None = None


class PriorModel(ABC, Generic[StateT]):
    """A prior model as the bake loop sees it.

    Attributes set by subclasses:
        name: the prior group name in the cache (``"vggt"``).
        kind: ``"multiview"`` or ``"monocular"``.
        depth_kind: a :class:`DepthKind`.
        has_confidence: the model returns ``confidence_raw``.
        allows_nan: NaN marks pixels without a value (plane sweep); otherwise
            any NaN or Inf in a prediction fails that view.
    """

    name: str
    kind: str
    depth_kind: DepthKind
    #: Whether the model gives a raw confidence map (creates the confidence arrays).
    has_confidence: bool = False
    #: Whether NaN in a prediction means "no value here" rather than a failed view.
    allows_nan: bool = False

    @property
    def runs_on_cpu(self) -> bool:
        """Whether the forward passes run on the CPU cores the bake loop's helper
        threads use (they then wait while a pass runs: :mod:`priorbake.bake.gate`)."""
        return True

    @abstractmethod
    def attrs(self) -> dict[str, Any]:
        """Provenance for ``priorbake_prior``: ``model``, ``weights`` ({file, sha256,
        bytes} or None), ``runtime``, ``preprocess``, ``options``, ``outputs``.

        Two runs may share one prior group only when these are equal.
        """

    def plan(self, scene: Scene) -> list[Batch]:
        """Forward passes over the scene; default: one view per pass."""
        return [Batch(run=[i], write=[i]) for i in range(len(scene.views))]

    def prepare(self, scene: Scene, batch: Batch, images: dict[int, LoadedImage]) -> Any:
        """Pre-process a pass's images; the bake loop calls it in its decode threads.

        Whatever it returns is what :meth:`run` gets as ``images``; the default
        hands the decoded images on unchanged.
        """
        return images

    @abstractmethod
    def run(self, scene: Scene, batch: Batch, images: Any) -> BatchResult[StateT]:
        """Run one pass; ``images`` holds every index of ``batch.run`` (as
        :meth:`prepare` returned them, or decoded images when called directly)."""

    def finish(
        self, scene: Scene, batch: Batch, result: BatchResult[StateT]
    ) -> BatchResult[StateT]:
        """Post-process a pass's raw outputs into predictions; the bake loop calls it
        in its writer thread, off the model's path. The default returns ``result``."""
        return result

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the session."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
