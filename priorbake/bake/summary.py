"""A prior group's summary attributes, derived from its per-view arrays alone.

The serial bake and the finishing step of a bake over work units both call
:func:`summary_attrs`, so a resumed bake, a bake over units and an uninterrupted one end
with the same ``depth`` and ``normal`` attributes.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from priorbake.bake.align import acceptance_attrs
from priorbake.cache.prior_writer import PriorWriter
from priorbake.models.base import DepthKind

__all__ = ["summary_attrs"]

_NOTE_UNALIGNED = (
    "not aligned to scene units ({why}): depth and alignment are NaN, "
    "the model's output is kept in depth_model"
)
#: Methods that are a fit to the sparse points (per view or per pass).
_SPARSE_METHODS = ("sparse", "sparse_weighted", "pass", "pass_weighted")


def summary_attrs(prior: PriorWriter, done: np.ndarray | None = None) -> dict:
    """The ``depth`` and ``normal`` summary of a prior group, derived from its per-view
    state arrays (``done``, ``state/method``, ``state/unaligned_reason``,
    ``state/normal_source``) and its recorded attributes alone, so a resumed bake, a
    bake over work units and an uninterrupted one end with the same attributes
    (``done``: the (N,) flags, when already read)."""
    attrs = prior.attrs
    done = prior.done if done is None else done
    depth_kind = DepthKind(attrs["depth"]["kind"])
    mode = attrs.get("options", {}).get("alignment", "view")
    stored = prior.read_state("method")
    methods = {}
    if stored is not None:
        counts = Counter(str(m) for m, d in zip(stored, done, strict=True) if d and m)
        methods = dict(sorted(counts.items()))
    depth = dict(attrs["depth"])
    if depth_kind not in (DepthKind.SCENE, DepthKind.NONE):
        aligned = {
            "sparse" if m in _SPARSE_METHODS else m
            for m in methods
            if m in (*_SPARSE_METHODS, "sim3") and methods[m]
        }
        unaligned = methods.get("none", 0)
        if aligned and not unaligned:
            depth["aligned"] = aligned.pop() if len(aligned) == 1 else "partial"
            depth["units"] = "scene"
        elif aligned:
            depth["aligned"], depth["units"] = "partial", "scene"
        else:
            depth["aligned"], depth["units"] = "none", "model"
        stored = prior.read_state("unaligned_reason")
        reasons = {}
        if stored is not None:
            reasons = {prior.names[i]: str(r) for i, r in enumerate(stored) if done[i] and r}
        if unaligned:
            distinct = set(reasons.values())
            why = (
                distinct.pop()
                if len(distinct) == 1
                else "the reason per view is in depth.alignment.unaligned"
            )
            depth["note"] = f"{unaligned} views " + _NOTE_UNALIGNED.format(why=why)
        else:
            depth.pop("note", None)
        depth["alignment"] = {
            "views": methods,
            "space": "inverse_depth" if depth_kind == DepthKind.DISPARITY else "depth",
            "rmse_units": "scene",
            "mode": mode,
            "acceptance": acceptance_attrs(),
            "unaligned": reasons,
        }
    normal = dict(attrs["normal"])
    sources = prior.read_state("normal_source")
    if sources is not None:
        found = {str(s) for s, d in zip(sources, done, strict=True) if d and s}
        if found:
            normal["source"] = "model" if "model" in found else "depth"
    return {"depth": depth, "normal": normal}
