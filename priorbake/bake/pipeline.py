"""Orchestration: one scene x one model into the cache.

Views stream through a bounded pipeline: a thread pool decodes the images of
the next passes while the model runs the current one, and the writer's two
threads (:mod:`priorbake.bake.stages`) post-process and write the previous
ones. At most ``prefetch`` decoded passes and three finished ones (waiting,
post-processed, being written) are held, so memory is set by the pass size,
not by the number of views, and the model never waits on I/O.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from priorbake.bake.gate import CoreGate, helpers_wait, opencv_in_callers
from priorbake.bake.provenance import image_digests, scene_digests
from priorbake.bake.seams import ContextCheck, window_attrs
from priorbake.bake.stages import Writer, lower_priority
from priorbake.bake.summary import summary_attrs
from priorbake.cache.prior_writer import PriorWriter
from priorbake.cache.writer import CacheWriter
from priorbake.errors import InputError
from priorbake.geometry.resample import scale_intrinsics
from priorbake.models.base import Batch, DepthKind, PriorModel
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
    with (
        opencv_in_callers(),
        ThreadPoolExecutor(
            max_workers=2, thread_name_prefix="priorbake-decode", initializer=lower_priority
        ) as pool,
    ):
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
        writer = Writer(scene, model, prior, summary, progress, gate)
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
                prior.finish(commit=False, derive=lambda done: _finish_attrs(prior, writer, done))
            raise
        summary.status = prior.finish(derive=lambda done: _finish_attrs(prior, writer, done))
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


def _finish_attrs(prior: PriorWriter, writer: Writer, done: np.ndarray) -> dict:
    """The prior's summary attributes, derived from its per-view arrays alone
    (``done``: its (N,) flags)."""
    update = summary_attrs(prior, done)
    if writer.seams is not None:
        update["windows"] = window_attrs(
            writer.seams.context_views, writer.seams.values.read, prior.names
        )
    return update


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
    writer = Writer(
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
