"""What `priorbake inspect` reports: statistics and checks of a cache, as plain dicts."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from priorbake.cache.reader import Cache, Prior, open_cache
from priorbake.errors import InputError
from priorbake.geometry.cameras import pixel_rays, separable_rays

__all__ = [
    "CONFIDENT",
    "WARN_MAX_FACING_AWAY",
    "WARN_MAX_NAN",
    "WARN_MAX_UNALIGNED",
    "WARN_MIN_CONFIDENT",
    "WARN_MIN_DEPTH_SPREAD",
    "inspect_cache",
    "strict_json",
    "validate_prior",
]

#: Views sampled for depth percentiles and confidence statistics.
_SAMPLE_VIEWS = 16
#: The paper's confident-pixel threshold on normalised confidence.
CONFIDENT = 0.5
#: Warn when fewer of all the pixels (of the views written) are confident.
WARN_MIN_CONFIDENT = 0.05
#: Warn for a view whose depth (p95 - p5) / median is under this: near-constant depth.
WARN_MIN_DEPTH_SPREAD = 0.05
#: Warn when more of the views written are not aligned to scene units.
WARN_MAX_UNALIGNED = 0.25
#: Warn for a view where more of the valid normals face away from the camera.
WARN_MAX_FACING_AWAY = 0.10
#: Warn for a view where NaN covers more of its pixels (depth, or depth_model if unaligned).
WARN_MAX_NAN = 0.75


def strict_json(value):
    """``value`` with every NaN or infinity replaced by None, so that
    ``json.dumps(..., allow_nan=False)`` accepts it (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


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
    depth_values: list[np.ndarray] = []
    model_values: list[np.ndarray] = []
    conf_values: list[np.ndarray] = []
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
    codes = prior.alignment_method
    table = attrs["depth"].get("alignment", {}).get("acceptance", {}).get("codes", {})
    reasons = attrs["depth"].get("alignment", {}).get("unaligned", {})
    per_view = [
        {
            "name": prior.names[i],
            "method": table.get(str(int(codes[i]))) if codes is not None else None,
            "scale": float(alignment[i, 0]),
            "shift": float(alignment[i, 1]),
            "rmse": float(rmse[i]),
            "unaligned": reasons.get(prior.names[i]),
        }
        for i in range(len(prior))
        if done[i]
    ]
    finite_rmse = rmse[done & np.isfinite(rmse)]
    conf = np.concatenate(conf_values) if conf_values else np.zeros(0)
    with_depth = None
    if conf_values and depth_values and len(depth_values) == len(conf_values):
        has_depth = np.concatenate(depth_values)
        if not np.isfinite(has_depth).any() and model_values:
            has_depth = np.concatenate(model_values)
        with_depth = np.isfinite(has_depth)
    finite_conf = np.isfinite(conf)
    confident = finite_conf & (np.nan_to_num(conf) > CONFIDENT)
    conf = conf[finite_conf]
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
            "threshold": CONFIDENT,
            "views_sampled": len(conf_values),
            # what each share is a share of: every pixel of the views, or the
            # pixels where the prior has a depth
            "confident_share": {
                "all_pixels": float(confident.mean()),
                "pixels_with_depth": float(confident[with_depth].mean())
                if with_depth is not None and with_depth.any()
                else None,
            },
        },
        "depth_share": {
            "all_pixels": float(np.isfinite(np.concatenate(depth_values)).mean()),
            "views_sampled": len(depth_values),
        }
        if depth_values
        else None,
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


def _facing_away(normal: np.ndarray, K: np.ndarray) -> float | None:
    """Share of the valid normals of a view that face away from its camera (n . ray > 0)."""
    h, w = normal.shape[:2]
    valid = np.isfinite(normal).all(axis=-1)
    if not valid.any():
        return None
    axes = separable_rays(K, (w, h))
    with np.errstate(invalid="ignore", over="ignore"):
        if axes is None:
            facing = np.einsum("hwc,hwc->hw", normal, pixel_rays(K, (w, h)))
        else:
            x, y = (a.astype(np.float32) for a in axes)
            facing = normal[..., 0] * x[None, :] + normal[..., 1] * y[:, None] + normal[..., 2]
    return float((facing[valid] > 0).mean())


def _depth_spread(depth: np.ndarray) -> float | None:
    """(p95 - p5) / |median| of a view's finite depth; None with under 16 values."""
    values = depth[np.isfinite(depth)]
    if values.size < 16:
        return None
    p5, p50, p95 = np.percentile(values, [5, 50, 95])
    return float((p95 - p5) / abs(p50)) if p50 != 0 else float("inf")


def _views_line(count: int, total: int, worst: tuple[str, float], fmt: str) -> str:
    return f"{count} of {total} views (worst {worst[0]}: {fmt.format(worst[1])})"


def validate_prior(cache: Cache, prior: Prior) -> tuple[list[str], list[str]]:
    """Problems and warnings of one prior group.

    Problems (the store is wrong): shapes, views not done, maps all NaN,
    confidence outside [0, 1]. Warnings (the prior is probably not worth
    training with): few confident pixels (:data:`WARN_MIN_CONFIDENT`),
    near-constant depth (:data:`WARN_MIN_DEPTH_SPREAD`), many views not
    aligned (:data:`WARN_MAX_UNALIGNED`), normals facing away from the camera
    (:data:`WARN_MAX_FACING_AWAY`), NaN over much of a view (:data:`WARN_MAX_NAN`).

    Returns:
        (problems, warnings), one line each.
    """
    problems, warnings = [], []
    n = len(cache)
    width, height = int(cache.sizes[:, 0].max()), int(cache.sizes[:, 1].max())
    for name in prior.arrays:
        shape = tuple(prior.group[name].shape)
        expected = {
            "normal": (n, height, width, 3),
            "alignment": (n, 3),
            "alignment_method": (n,),
            "done": (n,),
        }.get(name, (n, height, width))
        if shape != expected:
            problems.append(f"{prior.name}/{name}: shape {shape}, expected {expected}")
    done = prior.done
    if not done.all():
        problems.append(
            f"{prior.name}: {int((~done).sum())} of {n} views not done (rerun `priorbake run` to finish)"
        )
    elif prior.attrs.get("status") != "complete":
        # Every unit ended but the bake's finishing step (summary attributes, windows) did not run.
        problems.append(
            f"{prior.name}: every view is done but the bake was not finished (status "
            f"{prior.attrs.get('status')!r}): `priorbake status {cache.path} --prior {prior.name} --finish`"
        )
    depth_attrs = prior.attrs["depth"]
    aligned = depth_attrs["units"] == "scene"
    needs_alignment = depth_attrs["kind"] not in ("scene", "none")
    confident = pixels = 0
    unaligned, nan_views, flat_views, away_views = 0, [], [], []
    for i in np.flatnonzero(done):
        view = prior[int(i)]
        view_aligned = not np.isnan(view.alignment[0]) or not needs_alignment
        maps = {
            "depth_model": view.depth_model,
            "normal": view.normal,
            "confidence": view.confidence,
        }
        if aligned and view_aligned:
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
            confident += int((c > CONFIDENT).sum())
            pixels += view.confidence.size
        if needs_alignment and not view_aligned:
            unaligned += 1
        depth = view.depth if view_aligned else view.depth_model
        if depth is not None:
            nan = float(np.isnan(depth).mean())
            if nan > WARN_MAX_NAN:
                nan_views.append((view.name, nan))
            spread = _depth_spread(depth)
            if spread is not None and spread < WARN_MIN_DEPTH_SPREAD:
                flat_views.append((view.name, spread))
        if view.normal is not None:
            away = _facing_away(view.normal, view.K)
            if away is not None and away > WARN_MAX_FACING_AWAY:
                away_views.append((view.name, away))
    written = int(done.sum())
    if pixels and confident < WARN_MIN_CONFIDENT * pixels:
        warnings.append(
            f"{prior.name}: {100 * confident / pixels:.1f}% of all pixels are confident "
            f"(C > {CONFIDENT}; warned under {100 * WARN_MIN_CONFIDENT:.0f}%)"
        )
    if written and unaligned > WARN_MAX_UNALIGNED * written:
        warnings.append(
            f"{prior.name}: {unaligned} of {written} views are not aligned to scene units "
            f"(warned over {100 * WARN_MAX_UNALIGNED:.0f}%; the reasons are in inspect --json, "
            "depth_attrs.alignment.unaligned)"
        )
    if nan_views:
        worst = max(nan_views, key=lambda v: v[1])
        warnings.append(
            f"{prior.name}/depth: NaN covers more than {100 * WARN_MAX_NAN:.0f}% of the pixels in "
            + _views_line(len(nan_views), written, worst, "{:.0%}")
        )
    if flat_views:
        worst = min(flat_views, key=lambda v: v[1])
        warnings.append(
            f"{prior.name}/depth: near-constant ((p95 - p5) / median under {WARN_MIN_DEPTH_SPREAD}) in "
            + _views_line(len(flat_views), written, worst, "{:.3g}")
        )
    if away_views:
        worst = max(away_views, key=lambda v: v[1])
        warnings.append(
            f"{prior.name}/normal: more than {100 * WARN_MAX_FACING_AWAY:.0f}% of the normals face "
            "away from the camera in " + _views_line(len(away_views), written, worst, "{:.0%}")
        )
    return problems, warnings


def inspect_cache(
    path: str | Path, *, validate: bool = False, priors_wanted: Sequence[str] | None = None
) -> dict:
    """A cache's scene, views and per-prior statistics (and, with ``validate``,
    ``problems`` and ``warnings``: see :func:`validate_prior`).

    ``priors_wanted``: report and validate only these priors (InputError for one the
    cache does not have).
    """
    cache = open_cache(path)
    names = list(cache.priors) if not priors_wanted else list(priors_wanted)
    missing = [p for p in names if p not in cache.priors]
    if missing:
        raise InputError(
            f"--prior {missing[0]}: not in {path} (it has: {', '.join(cache.priors) or 'none'})"
        )
    priors: dict[str, dict] = {}
    report: dict[str, Any] = {
        "path": str(cache.path),
        "format": {"name": cache.attrs["format"], "version": cache.attrs["version"]},
        "writer": cache.attrs["writer"],
        "scene": cache.scene,
        "views": len(cache),
        "size_range": {
            "width": [int(cache.sizes[:, 0].min()), int(cache.sizes[:, 0].max())],
            "height": [int(cache.sizes[:, 1].min()), int(cache.sizes[:, 1].max())],
        },
        "priors": priors,
    }
    problems, warnings = [], []
    for name in names:
        prior = cache.prior(name)
        if validate:  # first: damaged views then count as not done below
            problems.extend(prior.validate_chunks())
        priors[name] = _prior_report(prior)
        if validate:
            found, warned = validate_prior(cache, prior)
            problems.extend(found)
            warnings.extend(warned)
    if validate:
        report["problems"] = problems
        report["warnings"] = warnings
    return report
