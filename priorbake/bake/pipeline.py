"""Orchestration: one scene x one model into the cache.

Views stream through a bounded pipeline: a thread pool decodes the images of
the next passes while the model runs the current one, and a writer thread
aligns, post-processes and writes the previous one. At most ``prefetch``
decoded passes and two finished passes (one waiting, one being written) are
held, so memory is set by the pass size, not by the number of views, and the
model never waits on I/O.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from priorbake.bake.align import (
    ViewFailed,
    check_prediction,
    finish_view,
    pass_similarity,
    scene_depth,
)
from priorbake.cache.writer import CacheWriter, PriorWriter
from priorbake.errors import InputError
from priorbake.geometry.confidence import normalize_confidence
from priorbake.geometry.resample import scale_intrinsics
from priorbake.models.base import Batch, BatchResult, PriorModel
from priorbake.scene.images import LoadedImage, load_image
from priorbake.scene.types import Scene, View

__all__ = ["BakeSummary", "bake", "bake_passes", "prior_attrs", "scale_scene"]

_NOTE_UNALIGNED = (
    "not aligned to scene units (no sparse points{sim}): depth and alignment are NaN, "
    "the model's output is kept in depth_model"
)


@dataclass
class BakeSummary:
    """What one bake did."""

    cache_path: Path
    prior: str
    model: str
    total: int
    written: int = 0
    skipped: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    seconds_in_model: float = 0.0
    methods: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    status: str = "partial"

    @property
    def views_per_second(self) -> float:
        return self.written / self.seconds if self.seconds > 0 else 0.0


def scale_scene(scene: Scene, scale: float) -> Scene:
    """The scene with every view's size, K and sparse pixels scaled by ``scale``."""
    if not 0 < scale <= 1:
        raise InputError(f"--scale must be in (0, 1], got {scale}")
    if scale == 1.0:
        return scene
    views = []
    for v in scene.views:
        size = (max(1, round(v.size[0] * scale)), max(1, round(v.size[1] * scale)))
        factor = np.array([size[0] / v.size[0], size[1] / v.size[1]])
        views.append(
            replace(
                v,
                size=size,
                K=scale_intrinsics(v.K, v.size, size),
                points2d=None if v.points2d is None else v.points2d * factor,
            )
        )
    return replace(scene, views=views)


def prior_attrs(model: PriorModel) -> dict:
    """The prior group's attributes before any view is written."""
    base = model.attrs()
    kind = model.depth_kind
    return {
        "model": base["model"],
        "kind": model.kind,
        "weights": base.get("weights"),
        "runtime": base.get("runtime", {}),
        "preprocess": base.get("preprocess", {}),
        "options": base.get("options", {}),
        "outputs": base.get("outputs", {}),
        "depth": {
            "kind": kind,
            "units": "scene" if kind == "scene" else "model",
            "aligned": "native" if kind == "scene" else "none",
        },
        "normal": {"frame": "opencv_camera", "source": "none"},
        "confidence": {"normalization": "minmax" if model.has_confidence else "none"},
    }


def _load(view: View, size: tuple[int, int]) -> LoadedImage:
    """Decode ``view`` (at its file's size) and resample it to the stored ``size``."""
    image = load_image(view)
    if tuple(view.size) == tuple(size):
        return image
    rgb = cv2.resize(image.rgb, tuple(size), interpolation=cv2.INTER_AREA)
    mask = None
    if image.mask is not None:
        mask = (
            cv2.resize(image.mask.astype(np.uint8), tuple(size), interpolation=cv2.INTER_NEAREST)
            > 0
        )
    return LoadedImage(rgb=np.clip(rgb, 0.0, 1.0), mask=mask)


def _thumbnail(depth: np.ndarray, side: int = 96) -> np.ndarray:
    step = max(1, -(-max(depth.shape) // side))
    return np.ascontiguousarray(depth[step // 2 :: step, step // 2 :: step])


def _relative_difference(other: np.ndarray, written: np.ndarray) -> float | None:
    ok = np.isfinite(other) & np.isfinite(written) & (written > 0)
    if ok.sum() < 16:
        return None
    return float(np.median(np.abs(other[ok] - written[ok]) / written[ok]))


class _ContextCheck:
    """How much a view's aligned depth from a pass where it was context differs
    from the depth written from its own pass: the seams between windows.

    Thumbnails (at most 96 pixels a side) are kept only for views that are
    context somewhere, so memory stays small whatever the scene.
    """

    def __init__(self, batches: list[Batch]):
        self.context_views = {j for b in batches for j in b.run if j not in b.write}
        self.written: dict[int, np.ndarray] = {}
        self.pending: dict[int, list[np.ndarray]] = {}
        self.results: dict[int, list[float]] = {}

    def _record(self, i: int, value: float | None) -> None:
        if value is not None:
            self.results.setdefault(i, []).append(value)

    def own(self, i: int, depth: np.ndarray) -> None:
        if i in self.context_views:
            self.written[i] = _thumbnail(depth)
            for other in self.pending.pop(i, []):
                self._record(i, _relative_difference(other, self.written[i]))

    def context(self, i: int, depth: np.ndarray) -> None:
        thumb = _thumbnail(depth)
        if i in self.written:
            self._record(i, _relative_difference(thumb, self.written[i]))
        else:
            self.pending.setdefault(i, []).append(thumb)


class _Writer(threading.Thread):
    """Aligns and writes finished passes behind the model."""

    def __init__(
        self,
        scene: Scene,
        model: PriorModel,
        prior: PriorWriter,
        summary: BakeSummary,
        progress: Callable[[int], None] | None,
    ):
        super().__init__(name="priorbake-writer", daemon=True)
        self.scene, self.model, self.prior, self.summary = scene, model, prior, summary
        self.progress = progress
        # One pass waiting is enough to keep the model busy; each one waiting
        # holds a whole pass's outputs.
        self.inbox: queue.Queue = queue.Queue(maxsize=1)
        self.error: BaseException | None = None
        self.normal_sources: Counter = Counter()
        self.seams: _ContextCheck | None = None

    def run(self) -> None:
        while True:
            item = self.inbox.get()
            if item is None:
                return
            if self.error is not None:
                continue
            try:
                self._write(*item)
            except BaseException as exc:  # handed to the main thread
                self.error = exc

    def _write(
        self,
        batch: Batch,
        result: BatchResult,
        masks: dict[int, np.ndarray | None],
        write: list[int],
    ) -> None:
        result = self.model.finish(self.scene, batch, result)
        similarity = None
        if result.cam_from_world:
            similarity = pass_similarity(result.cam_from_world, self.scene.views)
        for i in write:
            view = self.scene.views[i]
            pred = result.predictions.get(i)
            try:
                if pred is None:
                    raise ViewFailed("the model returned no prediction for this view")
                check_prediction(pred, view.size, self.model.allows_nan)
                out = finish_view(view, pred, self.model.depth_kind, masks.get(i), similarity)
            except ViewFailed as exc:
                self.prior.mark_failed(i, str(exc))
                self.summary.failed[view.name] = str(exc)
                continue
            self.prior.write_view(
                i,
                depth=out.depth,
                depth_model=out.depth_model,
                confidence=out.confidence,
                confidence_raw=out.confidence_raw,
                normal=out.normal,
                alignment=out.alignment,
            )
            self.summary.methods[out.method] = self.summary.methods.get(out.method, 0) + 1
            if out.method == "none" and isinstance(similarity, str):
                note = f"no per-pass similarity to fall back on: {similarity}"
                if note not in self.summary.notes:
                    self.summary.notes.append(note)
            if self.seams is not None and out.method != "none":
                self.seams.own(i, out.depth)
            self.normal_sources["model" if pred.normal is not None else "depth"] += 1
            self.summary.written += 1
            if self.progress is not None:
                self.progress(1)
        if self.seams is not None:
            self._check_context(batch, result, masks, similarity)

    def _check_context(self, batch, result, masks, similarity) -> None:
        for j in batch.run:
            pred = result.predictions.get(j)
            if j in batch.write or pred is None or pred.depth_model is None:
                continue
            conf = None
            if pred.confidence_raw is not None:
                conf = normalize_confidence(pred.confidence_raw.astype(np.float32), masks.get(j))
            depth, _, method = scene_depth(
                self.scene.views[j],
                pred.depth_model.astype(np.float32),
                self.model.depth_kind,
                conf,
                similarity,
            )
            if method != "none":
                self.seams.context(j, depth)


def bake(
    scene: Scene,
    model: PriorModel,
    cache_path: str | Path,
    *,
    force: bool = False,
    scale: float = 1.0,
    name: str | None = None,
    prefetch: int = 1,
    progress: Callable[[int], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
) -> BakeSummary:
    """Bake one model's priors for a scene into ``cache_path``; resumes a partial run.

    Args:
        scene: the loaded scene.
        model: the prior model.
        cache_path: the store (``<cache-dir>/<dataset>/<scene>.zarr``).
        force: replace a store or prior group made from other images, weights or options.
        scale: store maps at this fraction of the image resolution (K scaled to match).
        name: prior group name (default: the model's name).
        prefetch: passes decoded ahead of the model.
        progress: called with the number of views just written.
        on_start: called once with (views to write, views already done).

    Returns:
        A :class:`BakeSummary`; ``failed`` lists views whose output was unusable.
    """
    started = time.perf_counter()
    original, scene = scene, scale_scene(scene, scale)
    batches = model.plan(scene)
    group_name = name or model.name
    summary = BakeSummary(Path(cache_path), group_name, model.name, total=len(scene.views))
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="priorbake-decode") as pool:
        # The first pass decodes while the store is opened: it is read-only work,
        # and most bakes start with it (a resumed one drops it unused).
        early = pool.submit(_decode, original, scene, model, batches[0]) if batches else None
        return _bake(
            original,
            scene,
            model,
            batches,
            cache_path,
            summary,
            pool,
            early,
            force=force,
            scale=scale,
            prefetch=prefetch,
            progress=progress,
            on_start=on_start,
            started=started,
        )


def _bake(
    original,
    scene,
    model,
    batches,
    cache_path,
    summary,
    pool,
    early,
    *,
    force,
    scale,
    prefetch,
    progress,
    on_start,
    started,
) -> BakeSummary:
    group_name = summary.prior
    with CacheWriter(cache_path, scene, scale=scale, force=force) as cache:
        summary.notes.extend(cache.notes)
        prior = cache.prior(
            group_name,
            prior_attrs(model),
            has_depth=model.depth_kind != "none",
            has_confidence=model.has_confidence,
            force=force,
        )
        summary.notes.extend(n for n in cache.notes if n not in summary.notes)
        done = prior.done
        todo = [(b, [i for i in b.write if not done[i]]) for b in batches]
        todo = [(b, w) for b, w in todo if w]
        to_write = sum(len(w) for _, w in todo)
        summary.skipped = int(done.sum())
        prior.clear_failed(i for _, w in todo for i in w)
        if on_start is not None:
            on_start(to_write, summary.skipped)
        writer = _Writer(scene, model, prior, summary, progress)
        if model.depth_kind not in ("scene", "none") and any(
            set(b.run) - set(b.write) for b in batches
        ):
            writer.seams = _ContextCheck(batches)
        writer.start()
        try:
            _run_passes(
                original,
                scene,
                model,
                todo,
                writer,
                summary,
                prefetch,
                pool,
                {id(batches[0]): early} if early is not None else {},
            )
        finally:
            writer.inbox.put(None)
            writer.join()
            _finish_attrs(prior, model, summary, writer)
        if writer.error is not None:
            raise writer.error
        summary.status = prior.finish()
        cache.finish()
    summary.seconds = time.perf_counter() - started
    return summary


def _decode(original: Scene, scene: Scene, model: PriorModel, batch: Batch):
    """Decode a pass's images and let the model pre-process them (a decode thread)."""
    images = {i: _load(original.views[i], scene.views[i].size) for i in batch.run}
    masks = {i: images[i].mask for i in batch.run}
    return masks, model.prepare(scene, batch, images)


def _run_passes(original, scene, model, todo, writer, summary, prefetch, pool, early) -> None:
    pending: list[Future] = []

    def submit(k: int) -> None:
        if k < len(todo):
            batch = todo[k][0]
            ready = early.pop(id(batch), None)
            pending.append(ready or pool.submit(_decode, original, scene, model, batch))

    for k in range(max(1, prefetch)):
        submit(k)
    for k, (batch, write) in enumerate(todo):
        masks, prepared = pending.pop(0).result()
        submit(k + max(1, prefetch))
        if writer.error is not None:
            break
        result = model.run(scene, batch, prepared)
        summary.seconds_in_model += float(result.seconds_in_model)
        del prepared
        writer.inbox.put((batch, result, masks, write))
    for fut in [*pending, *early.values()]:
        fut.cancel()


def _finish_attrs(
    prior: PriorWriter, model: PriorModel, summary: BakeSummary, writer: _Writer
) -> None:
    attrs = prior.attrs
    methods = dict(attrs["depth"].get("alignment", {}).get("views", {}))
    for key, count in summary.methods.items():
        methods[key] = methods.get(key, 0) + count
    depth = dict(attrs["depth"])
    if model.depth_kind not in ("scene", "none"):
        aligned = [m for m in methods if m in ("sparse", "sim3") and methods[m]]
        unaligned = methods.get("none", 0)
        if aligned and not unaligned:
            depth["aligned"] = aligned[0] if len(aligned) == 1 else "partial"
            depth["units"] = "scene"
        elif aligned:
            depth["aligned"], depth["units"] = "partial", "scene"
        else:
            depth["aligned"], depth["units"] = "none", "model"
        if unaligned:
            sim = (
                ", no predicted cameras"
                if model.depth_kind != "relative"
                else ", no usable similarity"
            )
            depth["note"] = f"{unaligned} views " + _NOTE_UNALIGNED.format(sim=sim)
        else:
            depth.pop("note", None)
        depth["alignment"] = {
            "views": methods,
            "space": "inverse_depth" if model.depth_kind == "disparity" else "depth",
            "rmse_units": "scene",
        }
    update = {}
    if writer.seams is not None:
        update["windows"] = _window_attrs(attrs.get("windows"), writer.seams, prior.names)
    normal = dict(attrs["normal"])
    if writer.normal_sources:
        normal["source"] = "model" if writer.normal_sources.get("model") else "depth"
    prior.update_attrs({"depth": depth, "normal": normal, **update})


def _window_attrs(previous: dict | None, seams: _ContextCheck, names: list[str]) -> dict:
    views = dict((previous or {}).get("context_disagreement", {}).get("views", {}))
    for i, values in seams.results.items():
        views[names[i]] = float(np.median(values))
    values = np.array(list(views.values()), dtype=np.float64)
    return {
        "context_views": len(seams.context_views),
        "context_disagreement": {
            "metric": "median over pixels of |depth as context - depth as written| / depth as written",
            "views": views,
            "median": float(np.median(values)) if values.size else None,
            "max": float(values.max()) if values.size else None,
        },
    }


def bake_passes(
    original: Scene,
    scene: Scene,
    model: PriorModel,
    prior,
    todo: list[tuple[Batch, list[int]]],
    summary: BakeSummary,
    *,
    prefetch: int = 1,
    progress: Callable[[int], None] | None = None,
) -> dict[str, int]:
    """Run some passes and write their views through ``prior``, as :func:`bake` does.

    For work units (:mod:`priorbake.distributed`): ``prior`` is anything with
    :class:`PriorWriter`'s ``write_view`` and ``mark_failed``; nothing else of
    the store is touched, so several processes may run passes of one prior at
    once. ``todo`` holds (pass, views of it to write). ``summary`` gains the
    written count, failures, alignment methods and time in the model.

    Returns:
        How many views got their normals from the model and from depth.
    """
    writer = _Writer(scene, model, prior, summary, progress)
    writer.start()
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="priorbake-decode") as pool:
        try:
            _run_passes(original, scene, model, todo, writer, summary, prefetch, pool, {})
        finally:
            writer.inbox.put(None)
            writer.join()
    if writer.error is not None:
        raise writer.error
    return dict(writer.normal_sources)
