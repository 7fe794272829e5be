"""Window planning: group a scene's views into forward passes of neighbouring cameras.

A multi-view model's memory grows with the frames of one pass (VGGT: about
21 GB for 100 frames on an H100), so a large scene runs in windows. A window
runs at most ``max_frames`` views: the views it writes, plus up to ``context``
extra neighbouring views that are run (so the model sees their overlap) but
written by another window. Every view is written by exactly one window.

The plan depends only on the cameras and the view names: the views are put in
a canonical order (sorted by name, or by index when there are no names), and
everything after that is a deterministic function of that order, so the order
of the images on disk never changes which views share a pass.

Grouping: ``n = ceil(V / (max_frames - context))`` windows of balanced sizes
(they differ by at most one view). Each window is seeded at the unassigned
view farthest from the centroid of the unassigned camera centres (the edge of
what is left, so that windows peel off the trajectory from one end instead of
leaving scattered leftovers) and takes the unassigned views nearest to that
seed, by :func:`priorbake.geometry.view_neighbours`' distance (camera centres
in baseline units plus the angle between optical axes). Context views are the
views outside the window that rank nearest to any of its members.
"""

from __future__ import annotations

import numpy as np

from priorbake.errors import InputError, ShapeError
from priorbake.geometry.cameras import (
    camera_centers,
    neighbour_baseline,
    neighbour_scores,
    optical_axes,
    view_neighbours,
)
from priorbake.models.base import Batch

__all__ = ["describe_plan", "plan_windows"]


def _canonical_order(n_views: int, names: list[str] | None) -> np.ndarray:
    """(V,) original indices in canonical order (sorted by name, else by index)."""
    if names is None:
        return np.arange(n_views)
    if len(names) != n_views:
        raise ShapeError(f"names: expected {n_views} names (one per camera), got {len(names)}")
    if len(set(names)) != n_views:
        raise InputError(
            "view names must be unique to plan windows; the scene has duplicate image names"
        )
    return np.array(sorted(range(n_views), key=lambda i: names[i]), dtype=np.int64)


def _balanced_sizes(n_views: int, per_window: int) -> list[int]:
    n_windows = -(-n_views // per_window)
    base, extra = divmod(n_views, n_windows)
    return [base + 1 if k < extra else base for k in range(n_windows)]


def plan_windows(
    cam_from_world: np.ndarray,
    max_frames: int,
    context: int = 0,
    names: list[str] | None = None,
) -> list[Batch]:
    """Windows of neighbouring views, each one forward pass of at most ``max_frames`` views.

    Args:
        cam_from_world: (V, 3, 4) float scene cameras.
        max_frames: views per pass (``--max-frames``), >= 1.
        context: extra neighbouring views per pass that are run but not written
            (``--context``), >= 0; clipped to ``max_frames - 1`` so that every
            window writes at least one view (``--max-frames 1`` runs one view
            per pass and no context).
        names: (V,) view names; the plan is a function of the cameras and names
            only. None: the index order is the canonical order.
    Returns:
        Batches in plan order. ``write`` sets partition ``range(V)``; ``run``
        and ``write`` are listed in canonical order. When ``V <= max_frames``
        the plan is one pass that runs and writes every view.
    """
    cams = np.asarray(cam_from_world, dtype=np.float64)
    if cams.ndim != 3 or cams.shape[1:] != (3, 4) or cams.shape[0] == 0:
        raise ShapeError(f"cam_from_world: expected shape (V, 3, 4) with V >= 1, got {cams.shape}")
    if (
        isinstance(max_frames, bool)
        or not isinstance(max_frames, int | np.integer)
        or max_frames < 1
    ):
        raise InputError(f"--max-frames must be a whole number >= 1, got {max_frames!r}")
    if isinstance(context, bool) or not isinstance(context, int | np.integer) or context < 0:
        raise InputError(f"--context must be a whole number >= 0, got {context!r}")
    n_views = cams.shape[0]
    canon = _canonical_order(n_views, names)
    if n_views <= max_frames:
        everything = [int(i) for i in canon]
        return [Batch(run=everything, write=list(everything))]

    context = min(int(context), int(max_frames) - 1)
    per_window = int(max_frames) - context
    cams_c = cams[canon]
    centres = camera_centers(cams_c)
    axes = optical_axes(cams_c)
    baseline = neighbour_baseline(centres)

    unassigned = np.ones(n_views, dtype=bool)
    groups: list[np.ndarray] = []
    for size in _balanced_sizes(n_views, per_window):
        remaining = np.flatnonzero(unassigned)
        spread = np.linalg.norm(centres[remaining] - centres[remaining].mean(axis=0), axis=1)
        seed = int(remaining[int(np.argmax(spread))])  # argmax: first of ties, canonical order
        others = remaining[remaining != seed]
        near = _nearest(others, neighbour_scores(centres, axes, baseline, seed, others), size - 1)
        members = np.concatenate([[seed], near]).astype(np.int64)
        unassigned[members] = False
        groups.append(members)

    # Context: the views outside a window that rank nearest to any of its
    # members. Each member's first (size - 1 + context) neighbours hold at
    # least `context` views outside the window, so those lists are enough.
    lists = None
    if context:
        lists = view_neighbours(cams_c, max(len(g) for g in groups) - 1 + context)
    batches = []
    for members in groups:
        extra = np.zeros(0, dtype=np.int64)
        if lists is not None:
            candidates = lists[members].ravel()
            ranks = np.broadcast_to(np.arange(1, lists.shape[1] + 1), lists[members].shape).ravel()
            outside = ~np.isin(candidates, members)
            candidates, ranks = candidates[outside], ranks[outside]
            by_view = np.lexsort((ranks, candidates))  # each view's best rank first
            candidates, ranks = candidates[by_view], ranks[by_view]
            first = np.r_[True, candidates[1:] != candidates[:-1]]
            candidates, ranks = candidates[first], ranks[first]
            extra = candidates[np.lexsort((candidates, ranks))][:context]
        write = np.sort(members)
        run = np.sort(np.concatenate([members, extra]))
        batches.append(
            Batch(run=[int(canon[k]) for k in run], write=[int(canon[k]) for k in write])
        )
    return batches


def _nearest(views: np.ndarray, score: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` views of lowest score, ties by index, lowest first (O(n), not a full sort)."""
    if count <= 0:
        return views[:0]
    if count < len(views):
        cut = np.partition(score, count - 1)[count - 1]
        keep = score <= cut
        views, score = views[keep], score[keep]
    return views[np.lexsort((views, score))][:count]


def describe_plan(batches: list[Batch], names: list[str]) -> list[str]:
    """Lines for ``--dry-run``: a summary, then one line per window.

    Args:
        batches: a plan (:func:`plan_windows` or any model's ``plan``).
        names: (V,) view names, indexed like the batches.
    Returns:
        ``["60 views in 4 passes of at most 16 frames (60 written, 0 context runs)",
        "pass 1/4: 15 frames, writes 15: a.png, b.png, ...; context 0", ...]``.
    """
    written = sum(len(b.write) for b in batches)
    context_runs = sum(len(b.run) - len(b.write) for b in batches)
    largest = max((len(b.run) for b in batches), default=0)
    lines = [
        f"{len(names)} views in {len(batches)} passes of at most {largest} frames "
        f"({written} written, {context_runs} context runs)"
    ]
    for k, batch in enumerate(batches):
        write = set(batch.write)
        context = [i for i in batch.run if i not in write]
        line = (
            f"pass {k + 1}/{len(batches)}: {len(batch.run)} frames, writes {len(batch.write)}: "
            + ", ".join(names[i] for i in batch.write)
        )
        line += f"; context {len(context)}" + (
            ": " + ", ".join(names[i] for i in context) if context else ""
        )
        lines.append(line)
    return lines
