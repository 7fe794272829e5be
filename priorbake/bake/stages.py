"""The threads behind the model: a post-process stage and a store stage.

The post-process thread finishes, aligns and post-processes each pass (pure
work, no store access); the store thread writes its views, their state and
the window seams into the prior, in order, so every side effect happens in
one thread. Between two passes of a CPU model they share the cores with the
decode threads; all of them work in :class:`~priorbake.bake.gate.CoreGate`
sections of one view.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from priorbake.bake.align import (
    AlignedView,
    ViewFailed,
    align_pass,
    align_view,
    check_prediction,
    finish_view,
)
from priorbake.bake.gate import CoreGate
from priorbake.cache.prior_writer import PriorWriter
from priorbake.geometry.confidence import normalize_confidence
from priorbake.models.base import Batch, BatchResult, PriorModel
from priorbake.scene.types import Scene

if TYPE_CHECKING:
    from priorbake.bake.pipeline import BakeSummary

__all__ = ["HELPER_NICE", "Writer", "lower_priority"]

#: How much lower (a nice increment, Linux) the decode and writer threads run than
#: the model's: on a CPU they share the cores with onnxruntime's threads, and the
#: model, which everything waits on, should not wait for them. bench/bench_bake.py
#: compares values: +19 kept the model's own time closest to its time alone, but on
#: a machine busy with other work +19 threads starve (a 5-view bake once took 8x
#: longer), so the default is +10 (about 1/9 of a contended core's share).
#: PRIORBAKE_HELPER_NICE sets it; 0 turns it off.
HELPER_NICE = int(os.environ.get("PRIORBAKE_HELPER_NICE", "10"))


def lower_priority() -> None:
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

    def __init__(self, name: str, writer: Writer):
        super().__init__(name=name, daemon=True)
        self.writer = writer
        # One item waiting is enough to keep the model busy; each holds a whole pass.
        self.inbox: queue.Queue = queue.Queue(maxsize=1)

    def run(self) -> None:
        lower_priority()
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


class Writer:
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
