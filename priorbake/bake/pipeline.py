"""Orchestration: one scene x one model into the cache.

Views stream through a bounded pipeline: a thread pool decodes the images of
the next passes while the model runs the current one, and a writer thread
aligns, post-processes and writes the previous one. At most ``prefetch``
decoded passes and two finished passes (one waiting, one being written) are
held, so memory is set by the pass size, not by the number of views, and the
model never waits on I/O.
"""

from __future__ import annotations

import contextlib
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from priorbake.bake.align import (
    AlignedView,
    ViewFailed,
    align_pass,
    align_view,
    check_prediction,
    finish_view,
)
from priorbake.bake.gate import CoreGate, helpers_wait
from priorbake.bake.provenance import image_digests, scene_digests
from priorbake.bake.seams import ContextCheck, window_attrs
from priorbake.bake.summary import summary_attrs
from priorbake.cache.prior_writer import PriorWriter
from priorbake.cache.writer import CacheWriter
from priorbake.errors import InputError
from priorbake.geometry.confidence import normalize_confidence
from priorbake.geometry.resample import scale_intrinsics
from priorbake.models.base import Batch, BatchResult, DepthKind, PriorModel
from priorbake.scene.images import LoadedImage, load_image
from priorbake.scene.types import Scene, View

__all__ = [
    "MIN_MAP_SIDE",
    "BakeSummary",
    "bake",
    "bake_passes",
    "prior_attrs",
    "scale_scene",
]

#: The shortest side, in pixels, that a --scale may leave a view's maps.
MIN_MAP_SIDE = 16

#: How much lower (a nice increment, Linux) the decode and writer threads run than
#: the model's: on a CPU they share the cores with onnxruntime's threads, and the
#: model, which everything waits on, should not wait for them. bench/bench_bake.py
#: compares values: +19 kept the model's own time closest to its time alone, but on
#: a machine busy with other work +19 threads starve (a 5-view bake once took 8x
#: longer), so the default is +10 (about 1/9 of a contended core's share).
#: PRIORBAKE_HELPER_NICE sets it; 0 turns it off.
HELPER_NICE = int(os.environ.get("PRIORBAKE_HELPER_NICE", "10"))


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
    #: why each view written by this run is not aligned (None: it is)
    unaligned: dict[str, str | None] = field(default_factory=dict)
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
    smallest = min(scene.views, key=lambda v: min(v.size))
    side = min(smallest.size) * scale
    if round(side) < MIN_MAP_SIDE:
        raise InputError(
            f"--scale {scale} makes the maps of {smallest.name} {max(1, round(smallest.size[0] * scale))}x"
            f"{max(1, round(smallest.size[1] * scale))} pixels, smaller than the {MIN_MAP_SIDE} "
            f"pixels a side a prior needs; pass --scale {MIN_MAP_SIDE / min(smallest.size):.3g} or more"
        )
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
    kind = DepthKind(model.depth_kind)
    return {
        "model": base["model"],
        "kind": model.kind,
        "weights": base.get("weights"),
        "runtime": base.get("runtime", {}),
        "preprocess": base.get("preprocess", {}),
        "options": base.get("options", {}),
        "outputs": base.get("outputs", {}),
        "depth": {
            "kind": kind.value,
            "units": "scene" if kind is DepthKind.SCENE else "model",
            "aligned": "native" if kind is DepthKind.SCENE else "none",
        },
        "normal": {"frame": "opencv_camera", "source": "none"},
        "confidence": {"normalization": "minmax" if model.has_confidence else "none"},
    }


def _lower_priority() -> None:
    """Run the calling thread :data:`HELPER_NICE` below its current priority.

    Linux schedules threads as tasks, so setpriority on the thread's native id
    changes that thread only (elsewhere the id is not a pid: nothing is done).
    """
    if HELPER_NICE <= 0 or not sys.platform.startswith("linux"):
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(
            os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + HELPER_NICE)
        )
    except OSError:  # not permitted here: run at the normal priority
        pass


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


@dataclass
class _Finished:
    """A pass as the post-process stage hands it to the store stage: per view to write,
    (index, its maps, normals from the model) or (index, None, why it failed); and the
    aligned depths of its context views (for the seams)."""

    planned: Batch
    views: list[tuple[int, AlignedView | None, Any]]
    context: list[tuple[int, np.ndarray]]


class _Stage(threading.Thread):
    """One helper thread of the writer: takes items from ``inbox`` until None."""

    def __init__(self, name: str, writer: _Writer):
        super().__init__(name=name, daemon=True)
        self.writer = writer
        # One item waiting is enough to keep the model busy; each holds a whole pass.
        self.inbox: queue.Queue = queue.Queue(maxsize=1)

    def run(self) -> None:
        _lower_priority()
        while True:
            item = self.inbox.get()
            if item is None:
                self.done()
                return
            if self.writer.error is not None:
                continue
            try:
                self.handle(item)
            except BaseException as exc:  # handed to the main thread
                self.writer.error = self.writer.error or exc

    def handle(self, item) -> None:
        raise NotImplementedError

    def done(self) -> None:
        pass


class _PostProcess(_Stage):
    """Finishes, aligns and post-processes passes (pure work: no store access)."""

    def handle(self, item) -> None:
        w = self.writer
        if item[0] == "failed":
            w.store.inbox.put(item)
            return
        planned, batch, result, masks, write = item[1:]
        with w.gate.helper():
            result = w.model.finish(w.scene, batch, result)
            offered = align_pass(
                w.scene.views,
                batch,
                result,
                w.model.depth_kind,
                masks,
                getattr(w.model, "alignment", "view"),
            )
        views: list[tuple[int, AlignedView | None, Any]] = []
        for i in write:
            with w.gate.helper():
                views.append(self._view(i, result, masks, offered))
        context = []
        if w.seams is not None:
            with w.gate.helper():
                context = self._context(planned, batch, result, masks, offered)
        # Outside any gated section: the store stage may be waiting for the model.
        w.store.inbox.put(_Finished(planned, views, context))

    def done(self) -> None:
        self.writer.store.inbox.put(None)

    def _view(self, i: int, result: BatchResult, masks, offered):
        w = self.writer
        view = w.scene.views[i]
        pred = result.predictions.get(i)
        try:
            if pred is None:
                raise ViewFailed("the model returned no prediction for this view")
            check_prediction(pred, view.size, w.model.allows_nan)
            out = finish_view(view, pred, w.model.depth_kind, masks.get(i), offered)
        except ViewFailed as exc:
            return i, None, str(exc)
        return i, out, pred.normal is not None

    def _context(self, planned, batch, result, masks, offered) -> list[tuple[int, np.ndarray]]:
        """The aligned depths of the pass's context views (views it runs, not writes)."""
        w = self.writer
        out = []
        for j in batch.run:
            pred = result.predictions.get(j)
            if j in planned.write or pred is None or pred.depth_model is None:
                continue
            conf = None
            if pred.confidence_raw is not None:
                conf = normalize_confidence(pred.confidence_raw.astype(np.float32), masks.get(j))
            depth, alignment = align_view(
                w.scene.views[j],
                pred.depth_model.astype(np.float32),
                w.model.depth_kind,
                conf,
                offered,
            )
            if alignment.aligned:
                out.append((j, np.asarray(depth, np.float32)))
        return out


class _Store(_Stage):
    """Writes finished passes into the prior, in order: every side effect is here."""

    def handle(self, item) -> None:
        w = self.writer
        if isinstance(item, tuple):  # ("failed", index, reason, code)
            w.fail(*item[1:])
            return
        for i, out, info in item.views:
            if out is None:
                w.fail(i, info, "prediction")
                continue
            with w.gate.helper():
                self._write(i, out, model_normals=info)
        if w.seams is not None:
            for j, depth in item.context:
                with w.gate.helper():
                    w.seams.context(j, item.planned, depth)

    def _write(self, i: int, out: AlignedView, *, model_normals: bool) -> None:
        w = self.writer
        w.prior.write_view(
            i,
            depth=out.depth,
            depth_model=out.depth_model,
            confidence=out.confidence,
            confidence_raw=out.confidence_raw,
            normal=out.normal,
            alignment=out.alignment.as_array(),
            alignment_method=out.alignment.code,
            state={
                "method": out.method,
                "normal_source": "model" if model_normals else "depth",
                "image_sha256": w.image_digests[i],
                "unaligned_reason": out.alignment.reason or "",
            },
        )
        summary = w.summary
        summary.methods[out.method] = summary.methods.get(out.method, 0) + 1
        if w.model.depth_kind not in ("scene", "none"):
            summary.unaligned[w.scene.views[i].name] = out.alignment.reason
        if w.seams is not None:
            aligned = out.alignment.aligned
            w.seams.own(i, np.asarray(out.depth, np.float32) if aligned else None)
        summary.written += 1
        if w.progress is not None:
            w.progress(1)


class _Writer:
    """Aligns and writes finished passes behind the model, in two threads: a
    post-process stage (finish, align, normals, confidence) and a store stage
    (the prior's arrays, the summary, the seams), so that between two passes of
    a CPU model a view's post-processing and the previous view's writes share
    the cores. Both work in :class:`~priorbake.bake.gate.CoreGate` sections."""

    def __init__(
        self,
        scene: Scene,
        model: PriorModel,
        prior: PriorWriter,
        summary: BakeSummary,
        progress: Callable[[int], None] | None,
        gate: CoreGate | None = None,
    ):
        self.scene, self.model, self.prior, self.summary = scene, model, prior, summary
        self.progress = progress
        self.gate = gate or CoreGate(False)
        self.error: BaseException | None = None
        self.image_digests: np.ndarray = np.zeros((len(scene.views), 32), np.uint8)
        self.seams: Any = None  # a ContextCheck, or a unit's UnitSeams
        self.post = _PostProcess("priorbake-postprocess", self)
        self.store = _Store("priorbake-store", self)

    @property
    def inbox(self) -> queue.Queue:
        return self.post.inbox

    def start(self) -> None:
        self.post.start()
        self.store.start()

    def join(self) -> None:
        self.post.join()
        self.store.join()

    def fail(self, i: int, reason: str, code: str) -> None:
        self.prior.mark_failed(i, reason, code)
        self.summary.failed[self.scene.views[i].name] = reason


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
    with ThreadPoolExecutor(
        max_workers=2, thread_name_prefix="priorbake-decode", initializer=_lower_priority
    ) as pool:
        # The first pass decodes while the store is opened: it is read-only work,
        # and most bakes start with it (a resumed one drops it unused).
        gate = CoreGate(helpers_wait(model.runs_on_cpu))
        early = pool.submit(_decode, original, scene, model, batches[0], gate) if batches else None
        digests = pool.submit(image_digests, original)
        try:
            return _bake(
                original,
                scene,
                model,
                batches,
                cache_path,
                summary,
                pool,
                early,
                digests,
                force=force,
                scale=scale,
                prefetch=prefetch,
                progress=progress,
                on_start=on_start,
                started=started,
                gate=gate,
            )
        except OSError as exc:
            if exc.filename is None:  # zarr's writes name no file: the store is the one
                raise OSError(exc.errno, exc.strerror, str(cache_path)) from exc
            raise


def _bake(
    original,
    scene,
    model,
    batches,
    cache_path,
    summary,
    pool,
    early,
    digests,
    *,
    force,
    scale,
    prefetch,
    progress,
    on_start,
    started,
    gate,
) -> BakeSummary:
    group_name = summary.prior
    inputs = scene_digests(original)
    with CacheWriter(cache_path, scene, scale=scale, force=force, scene_attrs=inputs) as cache:
        summary.notes.extend(cache.notes)
        prior = cache.prior(
            group_name,
            prior_attrs(model),
            has_depth=model.depth_kind != DepthKind.NONE,
            has_confidence=model.has_confidence,
            force=force,
        )
        summary.notes.extend(n for n in cache.notes if n not in summary.notes)
        damaged = prior.repair_damaged()
        if damaged:
            summary.notes.append(
                f"baking {len(damaged)} views again whose chunks are damaged: {', '.join(damaged)}"
            )
        images = digests.result()
        changed = _changed_images(prior, images)
        if changed:
            summary.notes.append(
                f"baking {len(changed)} views again whose images changed since they were baked: "
                + ", ".join(changed)
            )
        done = prior.done
        todo = [(b, [i for i in b.write if not done[i]]) for b in batches]
        todo = [(b, w) for b, w in todo if w]
        to_write = sum(len(w) for _, w in todo)
        summary.skipped = int(done.sum())
        if on_start is not None:
            on_start(to_write, summary.skipped)
        writer = _Writer(scene, model, prior, summary, progress, gate)
        writer.image_digests = images
        if model.depth_kind not in (DepthKind.SCENE, DepthKind.NONE) and any(
            set(b.run) - set(b.write) for b in batches
        ):
            writer.seams = ContextCheck(batches, prior, done)
        writer.start()
        try:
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
            if writer.error is not None:
                raise writer.error
        except BaseException:
            # The attributes follow the arrays even for a run that stops here;
            # the next run derives them again, so a failure to write them now is no loss.
            with contextlib.suppress(Exception):
                _finish_attrs(prior, model, writer)
                prior.finish(commit=False)
            raise
        _finish_attrs(prior, model, writer)
        summary.status = prior.finish()
        cache.finish()
    summary.seconds = time.perf_counter() - started
    return summary


def _changed_images(prior: PriorWriter, images: np.ndarray) -> list[str]:
    """Mark the done views whose image's sha256 differs from the one they were baked from
    as not done; returns their names. Views baked before digests were recorded are kept."""
    recorded = prior.read_rows("image_sha256")
    if recorded is None:
        return []
    done = prior.done
    changed = [
        i
        for i in np.flatnonzero(done)
        if recorded[i].any() and not np.array_equal(recorded[i], images[i])
    ]
    for i in changed:
        prior.mark_failed(int(i), "its image changed since it was baked", "input_changed")
    return [prior.names[i] for i in changed]


def _decode(original: Scene, scene: Scene, model: PriorModel, batch: Batch, gate: CoreGate):
    """Decode a pass's images and let the model pre-process them (a decode thread).

    A view whose image cannot be used is left out of the pass and returned
    with the reason; the pass runs on the others (None when it writes none).
    """
    images, failed = {}, {}
    for i in batch.run:
        try:
            with gate.helper():
                images[i] = _load(original.views[i], scene.views[i].size)
        except InputError as exc:
            failed[i] = str(exc)
    if failed:
        batch = Batch(
            run=[i for i in batch.run if i not in failed],
            write=[i for i in batch.write if i not in failed],
        )
    masks = {i: images[i].mask for i in batch.run}
    prepared = None
    if batch.write:
        with gate.helper():
            prepared = model.prepare(scene, batch, images)
    return masks, prepared, batch, failed


def _run_passes(original, scene, model, todo, writer, summary, prefetch, pool, early) -> None:
    pending: list[Future] = []

    def submit(k: int) -> None:
        if k < len(todo):
            batch = todo[k][0]
            ready = early.pop(id(batch), None)
            pending.append(
                ready or pool.submit(_decode, original, scene, model, batch, writer.gate)
            )

    for k in range(max(1, prefetch)):
        submit(k)
    for k, (batch, write) in enumerate(todo):
        masks, prepared, ran, failed = pending.pop(0).result()
        submit(k + max(1, prefetch))
        if writer.error is not None:
            break
        for i, reason in failed.items():
            if i in write:
                writer.inbox.put(("failed", i, reason, "image"))
        write = [i for i in write if i not in failed]
        if prepared is None or not write:
            continue
        with writer.gate.model():
            result = model.run(scene, ran, prepared)
        summary.seconds_in_model += float(result.seconds_in_model)
        del prepared
        writer.inbox.put(("pass", batch, ran, result, masks, write))
    for fut in [*pending, *early.values()]:
        fut.cancel()


def _finish_attrs(prior: PriorWriter, model: PriorModel, writer: _Writer) -> None:
    """The prior's summary attributes, derived from its per-view arrays alone."""
    update = summary_attrs(prior)
    if writer.seams is not None:
        update["windows"] = window_attrs(
            writer.seams.context_views, writer.seams.values.read, prior.names
        )
    prior.update_attrs(update)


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
    seams=None,
) -> None:
    """Run some passes and write their views through ``prior``, as :func:`bake` does.

    For work units (:mod:`priorbake.distributed`): ``prior`` is anything with
    :class:`PriorWriter`'s ``write_view`` and ``mark_failed``; nothing else of
    the store is touched, so several processes may run passes of one prior at
    once. ``todo`` holds (pass, views of it to write). ``summary`` gains the
    written count, failures, alignment methods and time in the model; each
    view's state (alignment method, normals' source, image digest) goes to
    ``prior.write_view``. ``seams`` (a :class:`priorbake.bake.seams.UnitSeams`)
    gains the context depths of the passes' aligned context views.
    """
    writer = _Writer(
        scene, model, prior, summary, progress, CoreGate(helpers_wait(model.runs_on_cpu))
    )
    writer.seams = seams
    # Only the views written here are hashed (a unit of a 50,000-view scene reads its own images).
    mine = sorted({i for _, write in todo for i in write})
    writer.image_digests = np.zeros((len(scene.views), 32), dtype=np.uint8)
    if mine:
        writer.image_digests[mine] = image_digests(
            replace(original, views=[original.views[i] for i in mine])
        )
    writer.start()
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="priorbake-decode") as pool:
        try:
            _run_passes(original, scene, model, todo, writer, summary, prefetch, pool, {})
        finally:
            writer.inbox.put(None)
            writer.join()
    if writer.error is not None:
        raise writer.error
