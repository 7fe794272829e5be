"""Multi-view consistency confidence for cached priors: a confidence for priors that have none.

A monocular prior (Depth-Anything, StableNormal, ...) carries no confidence,
which is why it hurts reconstruction where it is wrong. Once its depth is
aligned to scene units, the scene's other posed views can vouch for it:
:mod:`priorbake.derive.reprojection` scores each pixel by how well the nearest views'
depths agree with it (the score is defined there). This module runs that score
over a cache: :func:`iter_consistency` yields it view by view with memory
bounded by the neighbourhood size, not by the number of views, and
:func:`compute_consistency` stores it as a derived prior group.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from priorbake.derive.reprojection import (
    _clean_depth,
    _interp_flag,
    _relative_homography,  # noqa: F401
    _remap_coords,  # noqa: F401
    _Workspace,  # noqa: F401
    consistency_confidence,
)
from priorbake.errors import InputError
from priorbake.geometry.cameras import view_neighbours

if TYPE_CHECKING:
    from priorbake.cache.reader import Cache

__all__ = [
    "ConsistencyResult",
    "ConsistencySummary",
    "compute_consistency",
    "derived_prior_name",
    "iter_consistency",
]

DERIVED_SUFFIX = "+consistency"


class _LRU(Mapping):
    """At most ``capacity`` maps in memory, loaded on demand by ``load(index)``."""

    def __init__(self, load: Callable[[int], np.ndarray], capacity: int):
        self._load = load
        self._capacity = max(int(capacity), 1)
        self._items: OrderedDict[int, np.ndarray] = OrderedDict()

    def __getitem__(self, index: int) -> np.ndarray:
        index = int(index)
        if index in self._items:
            self._items.move_to_end(index)
            return self._items[index]
        value = self._load(index)
        self._items[index] = value
        while len(self._items) > self._capacity:
            self._items.popitem(last=False)
        return value

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)


@dataclass(frozen=True)
class ConsistencyResult:
    """One view's derived confidence: (H, W) float32 maps at the view's size."""

    index: int
    name: str
    confidence: np.ndarray
    raw: np.ndarray


@dataclass
class ConsistencySummary:
    """What :func:`compute_consistency` did."""

    source: str
    target: str
    written: int = 0
    skipped: int = 0
    missing: list[str] = field(default_factory=list)
    parameters: dict = field(default_factory=dict)


def derived_prior_name(prior: str) -> str:
    """The prior group that holds ``prior``'s maps with the consistency confidence."""
    return f"{prior}{DERIVED_SUFFIX}"


def _parameters(
    neighbours, tau, occlusion, use_normals, tau_normal_deg, interpolation, depth_prior
):
    return {
        "method": "consistency",
        "score": (
            "mean over neighbours with evidence of exp(-(rel_err/tau)^2); occluded = no evidence"
        ),
        "neighbours": int(neighbours),
        "tau": float(tau),
        "occlusion": float(3.0 * tau if occlusion is None else occlusion),
        "use_normals": bool(use_normals),
        "tau_normal_deg": float(tau_normal_deg),
        "interpolation": interpolation,
        "depth_prior": depth_prior,
    }


def _open(cache: Cache | str | Path) -> Cache:
    import priorbake

    return priorbake.open_cache(cache) if isinstance(cache, str | Path) else cache


def _inputs(cache: Cache, prior: str, depth_prior: str | None, use_normals: bool):
    """(source, geometry prior, (N,) views done in both), or InputError for inputs that
    cannot be scored: checked before anything is written."""
    source = cache.prior(prior)
    geometry_prior = cache.prior(depth_prior) if depth_prior else source
    if "depth" not in geometry_prior.arrays:
        raise InputError(
            f"{cache.path}: prior '{geometry_prior.name}' has no depth to project; "
            "pass --depth-prior with a prior that has aligned depth (the cache has: "
            f"{', '.join(cache.priors)})"
        )
    aligned = (geometry_prior.attrs.get("depth") or {}).get("aligned", "none")
    if aligned == "none":
        raise InputError(
            f"{cache.path}: prior '{geometry_prior.name}' depth is not aligned to scene units, so "
            "views "
            f"cannot be compared; rebake it on a scene with sparse points or poses"
        )
    if use_normals and "normal" not in source.arrays:
        raise InputError(f"{cache.path}: prior '{prior}' has no normals; drop --use-normals")
    done = np.asarray(source.done, dtype=bool) & np.asarray(geometry_prior.done, dtype=bool)
    done_idx = np.flatnonzero(done)
    if len(done_idx) < 2:
        raise InputError(
            f"{cache.path}: prior '{prior}' has {len(done_idx)} finished views; consistency needs "
            "2 or more"
        )
    return source, geometry_prior, done


def iter_consistency(
    cache: Cache | str | Path,
    prior: str,
    *,
    neighbours: int = 4,
    tau: float = 0.01,
    occlusion: float | None = None,
    use_normals: bool = False,
    tau_normal_deg: float = 10.0,
    interpolation: str = "linear",
    depth_prior: str | None = None,
    indices: Sequence[int] | None = None,
) -> Iterator[ConsistencyResult]:
    """Yield the consistency confidence of every done view of a cached prior.

    Neighbours are the ``neighbours`` nearest done views
    (:func:`priorbake.geometry.view_neighbours`). At most 2 (neighbours + 1)
    depth maps (and normal maps) are held at once, whatever the number of views.

    Args:
        cache: a cache path or an open :class:`priorbake.cache.Cache`.
        prior: the prior to score.
        depth_prior: take the geometry (aligned depth) from this prior instead,
            e.g. for a normals-only prior; its normals are then ``prior``'s.
        indices: only these views (default: every view done in the priors).
        Others: see :func:`consistency_score`.
    Yields:
        :class:`ConsistencyResult` per view, in index order.
    """
    _interp_flag(interpolation)
    cache = _open(cache)
    source, geometry_prior, done = _inputs(cache, prior, depth_prior, use_normals)
    done_idx = np.flatnonzero(done)
    local = view_neighbours(cache.cam_from_world[done_idx], neighbours)
    nbr_of = {int(v): done_idx[row] for v, row in zip(done_idx, local, strict=True)}
    capacity = 2 * (local.shape[1] + 1)
    depths = _LRU(lambda i: _clean_depth(geometry_prior[i].depth), capacity)
    normals = _LRU(lambda i: source[i].normal, capacity) if use_normals else None
    wanted = done_idx if indices is None else [int(i) for i in indices if done[int(i)]]
    for i in wanted:
        confidence, raw = consistency_confidence(
            int(i),
            depths,
            cache.K,
            cache.cam_from_world,
            nbr_of[int(i)],
            normals=normals,
            tau=tau,
            occlusion=occlusion,
            tau_normal_deg=tau_normal_deg,
            interpolation=interpolation,
        )
        yield ConsistencyResult(int(i), cache.names[int(i)], confidence, raw)


def compute_consistency(
    cache_path: str | Path,
    prior: str,
    *,
    neighbours: int = 4,
    tau: float = 0.01,
    occlusion: float | None = None,
    use_normals: bool = False,
    tau_normal_deg: float = 10.0,
    interpolation: str = "linear",
    depth_prior: str | None = None,
    target: str | None = None,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> ConsistencySummary:
    """Compute and store the consistency confidence of a cached prior.

    The result goes to the prior group ``target`` (default ``"<prior>+consistency"``):
    a copy of ``prior``'s maps (depth, depth_model, normal, alignment) with
    ``confidence`` and ``confidence_raw`` set to the derived ones, and
    attrs["confidence"] = {"normalization": "minmax", "derived": {method, source,
    parameters}}. The source prior is never modified, so a model's own confidence
    (VGGT's) stays beside the second opinion, and trainers and exports read the
    derived group like any prior. ``target=prior`` writes in place; that is
    allowed only for a group whose confidence arrays exist and are themselves
    derived. Views already done in the target are kept unless ``force``; other
    parameters than the stored ones are refused unless ``force``.

    Args:
        cache_path: the cache's ``.zarr`` folder.
        prior: the prior to score. Others: see :func:`iter_consistency`.
        progress: called as ``progress(views_finished, views_total)``.
    Returns:
        A :class:`ConsistencySummary`.
    """
    import priorbake
    from priorbake.cache.writer import CacheWriter

    cache = priorbake.open_cache(cache_path)
    source = cache.prior(prior)
    target = target or derived_prior_name(prior)
    params = _parameters(
        neighbours, tau, occlusion, use_normals, tau_normal_deg, interpolation, depth_prior
    )
    derived = {**params, "source": prior, "source_updated": source.attrs.get("updated")}
    summary = ConsistencySummary(source=prior, target=target, parameters=params)
    in_place = target == prior
    if in_place:
        own = (source.attrs.get("confidence") or {}).get("derived") is None
        if "confidence" not in source.arrays or own:
            what = (
                "its model's own confidence"
                if "confidence" in source.arrays
                else "no confidence arrays"
            )
            raise InputError(
                f"{cache.path}: prior '{prior}' has {what}; write the consistency confidence to "
                f"'{derived_prior_name(prior)}' (the default target) instead"
            )
    attrs = _target_attrs(source.attrs, derived)
    _interp_flag(interpolation)
    _inputs(cache, prior, depth_prior, use_normals)  # refused before the target group is made
    with CacheWriter.open_existing(cache.path) as cw:
        source_done = np.asarray(source.done, dtype=bool)
        if in_place:
            previous = (source.attrs.get("confidence") or {}).get("derived") or {}
            # Writing in place updates the group's own timestamp: not a parameter.
            stale = sorted(
                k for k, v in derived.items() if k != "source_updated" and previous.get(k) != v
            )
            if "tau" in previous and stale and not force:  # a bare marker has no parameters yet
                raise InputError(
                    f"{cache.path}: prior '{prior}' has a consistency confidence with other "
                    f"{', '.join(stale)}; pass --force to recompute it"
                )
            pw = cw.prior(prior, source.attrs)
            # The group's done flags belong to its depth, so every view is recomputed.
            kept = np.zeros(len(cache), bool)
        else:
            pw = cw.prior(
                target,
                attrs,
                has_depth="depth" in source.arrays,
                has_confidence=True,
                force=force,
                name_option="--target",
            )
            kept = np.zeros(len(cache), bool) if force else np.asarray(pw.done, bool) & source_done
        wanted = [int(i) for i in np.flatnonzero(source_done & ~kept)]
        summary.skipped = int(np.count_nonzero(kept))
        summary.missing = [cache.names[i] for i in np.flatnonzero(~source_done)]
        total = len(wanted)
        results = iter_consistency(
            cache,
            prior,
            neighbours=neighbours,
            tau=tau,
            occlusion=occlusion,
            use_normals=use_normals,
            tau_normal_deg=tau_normal_deg,
            interpolation=interpolation,
            depth_prior=depth_prior,
            indices=wanted,
        )
        for result in results:
            if in_place:
                pw.write_view(result.index, confidence=result.confidence, confidence_raw=result.raw)
            else:
                view = source[result.index]
                maps = {"normal": view.normal, "alignment": view.alignment}
                if "depth" in source.arrays:
                    maps.update(depth=view.depth, depth_model=view.depth_model)
                pw.write_view(
                    result.index, confidence=result.confidence, confidence_raw=result.raw, **maps
                )
            summary.written += 1
            if progress is not None:
                progress(summary.written, total)
        pw.update_attrs({"confidence": {"normalization": "minmax", "derived": derived}})
        pw.finish()
        cw.finish()
    return summary


def _target_attrs(source_attrs: dict, derived: dict) -> dict:
    """The derived group's attributes: the source's provenance plus the consistency parameters.

    The parameters go into ``options`` too, so reopening the group with other
    parameters (or after the source was rebaked) is refused unless forced.
    """
    skip = {"arrays", "status", "failed", "created", "updated"}
    attrs = {k: v for k, v in source_attrs.items() if k not in skip}
    attrs["options"] = {**(source_attrs.get("options") or {}), "consistency": derived}
    attrs["confidence"] = {"normalization": "minmax", "derived": derived}
    return attrs
