"""Window seams: how much a view's depth from a pass where it was context differs from
the depth written from its own pass.

A serial bake measures them as it goes (:class:`ContextCheck`). Work units cannot share those per-view rows (two units may hold context
slots of one view), so each unit keeps the context thumbnails of its passes in
its own record (:class:`UnitSeams`) and the store's finishing step fills the
same state arrays from the records (:func:`finish_seams`), with the values a
serial bake of the same plan ends with.
"""

from __future__ import annotations

import base64
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from priorbake.cache.prior_writer import PriorWriter
    from priorbake.models.base import Batch

__all__ = [
    "THUMB",
    "ContextCheck",
    "UnitSeams",
    "context_slots",
    "finish_seams",
    "relative_difference",
    "thumbnail",
    "window_attrs",
]

#: Longest side of the depth thumbnails that the seam check compares.
THUMB = 96


def thumbnail(depth: np.ndarray, side: int = THUMB) -> np.ndarray:
    """A strided thumbnail (h, w), h and w at most ``side``, of a depth map (H, W)."""
    step = max(1, -(-max(depth.shape) // side))
    return np.ascontiguousarray(depth[step // 2 :: step, step // 2 :: step], dtype=np.float32)


def relative_difference(other: np.ndarray, written: np.ndarray) -> float | None:
    """Median of |other - written| / written over pixels valid in both (None: under 16)."""
    ok = np.isfinite(other) & np.isfinite(written) & (written > 0)
    if ok.sum() < 16:
        return None
    return float(np.median(np.abs(other[ok] - written[ok]) / written[ok]))


def context_slots(batches) -> dict[int, list[int]]:
    """View -> the plan indices of the passes where it is context (its slots, in order)."""
    slots: dict[int, list[int]] = {}
    for k, b in enumerate(batches):
        for j in b.run:
            if j not in b.write:
                slots.setdefault(j, []).append(k)
    return slots


def window_attrs(context_views, read_row: Callable[[int], np.ndarray], names: list[str]) -> dict:
    """The ``windows`` prior attribute from the ``state/context_disagreement`` rows."""
    views = {}
    for i in sorted(context_views):
        row = np.asarray(read_row(i), dtype=np.float64)
        row = row[np.isfinite(row)]
        if row.size:
            views[names[i]] = float(np.median(row))
    values = np.array(list(views.values()), dtype=np.float64)
    return {
        "context_views": len(context_views),
        "context_disagreement": {
            "metric": "median over pixels of |depth as context - depth as written| / depth as written",
            "views": views,
            "median": float(np.median(values)) if values.size else None,
            "max": float(values.max()) if values.size else None,
        },
    }


class UnitSeams:
    """The context thumbnails of one unit's passes, for its record.

    Args:
        batches: the scene's whole plan (the unit's passes are among these objects).
        names: the scene's view names.
    """

    def __init__(self, batches, names: list[str]):
        self.slots = context_slots(batches)
        self.pass_index = {id(b): k for k, b in enumerate(batches)}
        self.own_pass = {i: k for k, b in enumerate(batches) for i in b.write}
        self.names = names
        self.entries: list[dict] = []

    def own(self, i: int, depth: np.ndarray | None) -> None:
        """Own depths are in the store; the finishing step reads them there."""

    def context(self, i: int, batch, depth: np.ndarray) -> None:
        k = self.pass_index[id(batch)]
        thumb = thumbnail(depth)
        self.entries.append(
            {
                "view": self.names[i],
                "slot": self.slots[i].index(k),
                "pass": k,
                "own_pass": self.own_pass.get(i, -1),
                "shape": list(thumb.shape),
                "depth": base64.b64encode(thumb.astype("<f4").tobytes()).decode(),
            }
        )

    def context_views(self, passes) -> list[str]:
        return sorted({self.names[j] for b in passes for j in b.run if j not in b.write})


def finish_seams(prior, records: list[dict]) -> dict:
    """Fill ``state/context_disagreement`` and ``state/context_depth`` from the units'
    records as a serial bake of the plan leaves them, and return ``{"windows": ...}``
    ({} for a prior without context views)."""
    index = {n: i for i, n in enumerate(prior.names)}
    views = {index[n] for r in records for n in r.get("context_views", [])}
    if not views:
        return {}
    state = prior.group["state"]
    width = state["context_disagreement"].shape[1]
    values = prior.rows("context_disagreement", (width,), "float64")
    pending = prior.rows("context_depth", (width, THUMB, THUMB), "float32")
    done = prior.done
    method = prior.read_state("method")
    rows: dict[int, np.ndarray] = {}
    waiting: dict[int, np.ndarray] = {}
    own: dict[int, np.ndarray] = {}
    for e in sorted((e for r in records for e in r.get("context", [])), key=lambda e: e["pass"]):
        i, s = index[e["view"]], e["slot"]
        thumb = np.frombuffer(base64.b64decode(e["depth"]), "<f4").reshape(e["shape"])
        aligned = bool(done[i]) and method is not None and str(method[i]) not in ("", "none")
        if aligned:
            if i not in own:
                own[i] = thumbnail(prior.read_map("depth", i))
            value = relative_difference(thumb, own[i])
            row = rows.setdefault(i, np.full(width, np.nan))
            row[s] = np.nan if value is None else value
        elif not done[i] or e["pass"] < e["own_pass"]:
            # A serial bake keeps the thumbnail until the view's own depth is aligned.
            block = waiting.setdefault(i, np.full((width, THUMB, THUMB), np.nan, np.float32))
            block[s, : thumb.shape[0], : thumb.shape[1]] = thumb
    for i in sorted(views):
        if i in rows:
            values.write(i, rows[i])
        else:
            values.clear(i)
        if i in waiting:
            pending.write(i, waiting[i])
        else:
            pending.clear(i)
    return {"windows": window_attrs(views, values.read, prior.names)}


class ContextCheck:
    """How much a view's aligned depth from a pass where it was context differs
    from the depth written from its own pass: the seams between windows.

    Each (view, pass where it is context) has a slot in two per-view state
    arrays of the prior: ``state/context_disagreement`` (N, K) holds the value
    once both depths are known, ``state/context_depth`` (N, K, 96, 96) holds a
    context thumbnail until the view's own depth is written. Both live in the
    store, so a resumed run ends with the figures of an uninterrupted one.
    """

    def __init__(self, batches: list[Batch], prior: PriorWriter, written: np.ndarray):
        self.slots = context_slots(batches)
        self.context_views = set(self.slots)
        self.pass_index = {id(b): k for k, b in enumerate(batches)}
        width = max(len(v) for v in self.slots.values())
        self.values = prior.rows("context_disagreement", (width,), "float64")
        self.pending = prior.rows("context_depth", (width, THUMB, THUMB), "float32")
        self.prior = prior
        self.written = written.copy()  # views whose own depth is in the store
        self.thumbs: dict[int, np.ndarray | None] = {}

    def _own(self, i: int) -> np.ndarray | None:
        if i not in self.thumbs:
            self.thumbs[i] = thumbnail(self.prior.read_map("depth", i)) if self.written[i] else None
        return self.thumbs[i]

    def _record(self, i: int, slot: int, value: float | None) -> None:
        row = np.array(self.values.read(i), dtype=np.float64)
        row[slot] = np.nan if value is None else value
        self.values.write(i, row)

    def own(self, i: int, depth: np.ndarray | None) -> None:
        """View ``i``'s own depth was written (None: written without scene depth)."""
        self.written[i] = True
        if i not in self.context_views:
            return
        self.thumbs[i] = None if depth is None else thumbnail(depth)
        pending = np.array(self.pending.read(i))
        waiting = [s for s in range(len(self.slots[i])) if np.isfinite(pending[s]).any()]
        own = self.thumbs[i]
        if own is None or not waiting:
            return
        h, w = own.shape
        for s in waiting:
            self._record(i, s, relative_difference(pending[s, :h, :w], own))
        self.pending.clear(i)

    def context(self, i: int, batch: Batch, depth: np.ndarray) -> None:
        slot = self.slots[i].index(self.pass_index[id(batch)])
        thumb = thumbnail(depth)
        own = self._own(i)
        if own is not None:
            self._record(i, slot, relative_difference(thumb, own))
        elif not self.written[i]:
            pending = np.array(self.pending.read(i))
            pending[slot] = np.nan
            pending[slot, : thumb.shape[0], : thumb.shape[1]] = thumb
            self.pending.write(i, pending)
