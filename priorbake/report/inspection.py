"""What `priorbake inspect` reports: statistics and checks of a cache, as plain dicts."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from priorbake.cache.reader import Cache, Prior, open_cache

__all__ = ["inspect_cache", "validate_prior"]

#: Views sampled for depth percentiles and confidence statistics.
_SAMPLE_VIEWS = 16


def _percentiles(values: np.ndarray) -> dict | None:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    p = np.percentile(values, [1, 5, 50, 95, 99])
    return {f"p{q}": float(v) for q, v in zip((1, 5, 50, 95, 99), p, strict=True)}


def _sample(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, _SAMPLE_VIEWS)).round().astype(int))


def _prior_report(prior: Prior) -> dict:
    attrs = prior.attrs
    done = prior.done
    arrays = {
        name: {"dtype": str(prior.group[name].dtype), "shape": list(prior.group[name].shape)}
        for name in sorted(prior.arrays)
    }
    depth_values, model_values, conf_values = [], [], []
    for i in _sample(len(prior)):
        if not done[i]:
            continue
        view = prior[int(i)]
        for data, out in (
            (view.depth, depth_values),
            (view.depth_model, model_values),
            (view.confidence, conf_values),
        ):
            if data is not None:
                out.append(data.ravel()[:: max(1, data.size // 20000)])
    alignment = prior.alignment
    rmse = alignment[:, 2]
    per_view = [
        {
            "name": prior.names[i],
            "scale": float(alignment[i, 0]),
            "shift": float(alignment[i, 1]),
            "rmse": float(rmse[i]),
        }
        for i in range(len(prior))
        if done[i]
    ]
    finite_rmse = rmse[done & np.isfinite(rmse)]
    conf = np.concatenate(conf_values) if conf_values else np.zeros(0)
    conf = conf[np.isfinite(conf)]
    return {
        "model": attrs["model"],
        "kind": attrs["kind"],
        "status": attrs["status"],
        "done": int(done.sum()),
        "total": int(len(prior)),
        "failed": dict(attrs.get("failed", {})),
        "weights": attrs.get("weights"),
        "runtime": attrs.get("runtime"),
        "preprocess": attrs.get("preprocess"),
        "options": attrs.get("options"),
        "depth_attrs": attrs["depth"],
        "normal_attrs": attrs["normal"],
        "confidence_attrs": attrs["confidence"],
        "arrays": arrays,
        "depth_percentiles": _percentiles(np.concatenate(depth_values)) if depth_values else None,
        "depth_model_percentiles": _percentiles(np.concatenate(model_values))
        if model_values
        else None,
        "confidence": None
        if conf.size == 0
        else {
            "mean": float(conf.mean()),
            "fraction_above_0.5": float((conf > 0.5).mean()),
        },
        "alignment": {
            "aligned_views": int(finite_rmse.size),
            "rmse_median": float(np.median(finite_rmse)) if finite_rmse.size else None,
            "rmse_max": float(finite_rmse.max()) if finite_rmse.size else None,
            "per_view": per_view,
        },
        "windows": attrs.get("windows"),
        "created": attrs.get("created"),
        "updated": attrs.get("updated"),
    }


def validate_prior(cache: Cache, prior: Prior) -> list[str]:
    """Problems of one prior group: shapes, NaN fractions, completeness."""
    problems = []
    n = len(cache)
    width, height = int(cache.sizes[:, 0].max()), int(cache.sizes[:, 1].max())
    for name in prior.arrays:
        shape = tuple(prior.group[name].shape)
        expected = {"normal": (n, height, width, 3), "alignment": (n, 3), "done": (n,)}.get(
            name, (n, height, width)
        )
        if shape != expected:
            problems.append(f"{prior.name}/{name}: shape {shape}, expected {expected}")
    done = prior.done
    if not done.all():
        problems.append(
            f"{prior.name}: {int((~done).sum())} of {n} views not done (rerun `priorbake run` to finish)"
        )
    aligned = prior.attrs["depth"]["units"] == "scene"
    for i in np.flatnonzero(done):
        view = prior[int(i)]
        maps = {
            "depth_model": view.depth_model,
            "normal": view.normal,
            "confidence": view.confidence,
        }
        if aligned and not np.isnan(view.alignment[0]):
            maps["depth"] = view.depth
        for key, data in maps.items():
            if data is None:
                continue
            nan = float(np.isnan(data).mean())
            if nan >= 0.999 and key != "normal":
                problems.append(f"{prior.name}/{key}: view {view.name} is all NaN")
        if view.confidence is not None:
            c = view.confidence[np.isfinite(view.confidence)]
            if c.size and (c.min() < 0 or c.max() > 1):
                problems.append(f"{prior.name}/confidence: view {view.name} outside [0, 1]")
    return problems


def inspect_cache(path: str | Path, *, validate: bool = False) -> dict:
    """A cache's scene, views and per-prior statistics (and problems with ``validate``)."""
    cache = open_cache(path)
    report = {
        "path": str(cache.path),
        "format": {"name": cache.attrs["format"], "version": cache.attrs["version"]},
        "writer": cache.attrs["writer"],
        "scene": cache.scene,
        "views": len(cache),
        "size_range": {
            "width": [int(cache.sizes[:, 0].min()), int(cache.sizes[:, 0].max())],
            "height": [int(cache.sizes[:, 1].min()), int(cache.sizes[:, 1].max())],
        },
        "priors": {},
    }
    problems = []
    for name in cache.priors:
        prior = cache.prior(name)
        if validate:  # first: damaged views then count as not done below
            problems.extend(prior.validate_chunks())
        report["priors"][name] = _prior_report(prior)
        if validate:
            problems.extend(validate_prior(cache, prior))
    if validate:
        report["problems"] = problems
    return report
