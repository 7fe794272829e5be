"""Window seams: how much a view's depth from a pass where it was context differs from
the depth written from its own pass.

A serial bake measures them as it goes (:class:`priorbake.bake.pipeline`'s context
check). Work units cannot share those per-view rows (two units may hold context
slots of one view), so each unit keeps the context thumbnails of its passes in
its own record (:class:`UnitSeams`) and the store's finishing step fills the
same state arrays from the records (:func:`finish_seams`), with the values a
serial bake of the same plan ends with.
"""

from __future__ import annotations

import base64
from collections.abc import Callable

import numpy as np

__all__ = [
    "THUMB",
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
