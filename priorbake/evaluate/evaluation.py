"""Priors of a cache against ground truth, view by view and pooled over the scene.

:func:`evaluate_cache` compares one or more priors of a cache with the scene's
ground truth and returns an :class:`EvalReport`;
:func:`priorbake.report.plots.plot_sparsification` draws its confidence curves. The
pure metrics live in :mod:`priorbake.evaluate.metrics` and the ground-truth readers in
:mod:`priorbake.evaluate.ground_truth`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from priorbake.errors import InputError
from priorbake.evaluate.ground_truth import ground_truth_paths, read_ground_truth

# The private helpers are shared so that pooled and per-view numbers come from the same code.
from priorbake.evaluate.metrics import (
    CONFIDENT,
    SPARSIFICATION_STEPS,
    curve_area,
    depth_arrays,
    depth_stats,
    error_split,
    normal_angular_error,
    sparsification,
)
from priorbake.geometry.affine_depth import apply_scale_shift
from priorbake.geometry.fitting import fit_scale_shift
from priorbake.models.base import DepthKind

__all__ = [
    "EvalReport",
    "TABLE_COLUMNS",
    "evaluate_cache",
]

_ALIGN_GT = "per-view fit to ground truth"


# --------------------------------------------------------------------------- evaluating a cache

#: (key in the table row, column title, format)
TABLE_COLUMNS = (
    ("prior", "prior", "{}"),
    ("view", "view", "{}"),
    ("alignment", "alignment", "{}"),
    ("abs_rel", "AbsRel", "{:.4f}"),
    ("rmse", "RMSE", "{:.4f}"),
    ("delta_1_25", "d<1.25", "{:.3f}"),
    ("normal_mean", "N mean", "{:.1f}"),
    ("normal_median", "N med", "{:.1f}"),
    ("confident_fraction", "C>0.5", "{:.1%}"),
    ("abs_rel_confident", "AbsRel@C", "{:.4f}"),
    ("normal_median_confident", "N med@C", "{:.1f}"),
    ("abs_rel_above", "err C>0.5", "{:.4f}"),
    ("abs_rel_below", "err C<=0.5", "{:.4f}"),
    ("ause", "AUSE", "{:.4f}"),
    ("ause_random", "AUSE rnd", "{:.4f}"),
)

#: The demo's targets for planesweep: (summary key, comparison, bound).
DEMO_TARGETS = (
    ("confident_fraction", ">=", 0.5),
    ("abs_rel_confident", "<=", 0.03),
    ("normal_median_confident", "<=", 15.0),
    ("ause_ratio", "<=", 0.5),
)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


@dataclass
class EvalReport:
    """Evaluation of one or more priors of a cache.

    Attributes:
        cache_path: the cache evaluated. scene_root: where the ground truth came from.
        priors: the priors, in the order asked for.
        rows: one dict per view per prior (keys of :data:`TABLE_COLUMNS` and more).
        summary: per prior, the same metrics pooled over every evaluated pixel of the scene.
        curves: per prior, pooled sparsification ``fractions``, ``curve``, ``oracle``,
            ``random`` (S,) lists, or absent for priors without confidence.
        notes: what was skipped or assumed.
    """

    cache_path: str
    scene_root: str
    priors: list[str]
    rows: list[dict] = field(default_factory=list)
    summary: dict[str, dict] = field(default_factory=dict)
    curves: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        """Everything, JSON-serialisable (NaN becomes null)."""
        return _jsonable(
            {
                "cache": self.cache_path,
                "scene_root": self.scene_root,
                "priors": self.priors,
                "confidence_threshold": CONFIDENT,
                "error": "depth: absolute relative error; normal: angle in degrees",
                "views": self.rows,
                "summary": self.summary,
                "sparsification": self.curves,
                "notes": self.notes,
            }
        )

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2, allow_nan=False)

    def table_rows(self, per_view: bool = True) -> list[list[str]]:
        """Rows of strings in :data:`TABLE_COLUMNS` order: views (if ``per_view``),
        then one ``scene`` row per prior; missing values are ``-``."""
        out = []
        rows = list(self.rows) if per_view else []
        rows += [dict(s, prior=p, view="scene") for p, s in self.summary.items()]
        for row in rows:
            cells = []
            for key, _, fmt in TABLE_COLUMNS:
                v = row.get(key)
                if v is None or (isinstance(v, float) and not math.isfinite(v)):
                    cells.append("-")
                else:
                    cells.append(fmt.format(v))
            out.append(cells)
        return out

    def target_checks(self, prior: str = "planesweep") -> list[dict]:
        """The demo's targets for one prior: {name, value, op, bound, ok, by}.

        ``by`` is how far the value misses the bound (0 when met).
        """
        s = self.summary.get(prior, {})
        checks = []
        for key, op, bound in DEMO_TARGETS:
            v = s.get(key)
            if v is None or not math.isfinite(v):
                checks.append(
                    {"name": key, "value": None, "op": op, "bound": bound, "ok": False, "by": None}
                )
                continue
            ok = v >= bound if op == ">=" else v <= bound
            by = 0.0 if ok else abs(v - bound)
            checks.append({"name": key, "value": v, "op": op, "bound": bound, "ok": ok, "by": by})
        return checks


def _fit_to_gt(
    depth_model: np.ndarray, gt: np.ndarray, fg: np.ndarray, kind: str
) -> np.ndarray | None:
    """Per-view least-squares scale and shift of an unaligned prior to the ground truth."""
    ok = fg & np.isfinite(depth_model) & np.isfinite(gt) & (gt > 0)
    if ok.sum() < 2:
        return None
    x = depth_model[ok].astype(np.float64)
    target = (
        1.0 / gt[ok].astype(np.float64)
        if kind == DepthKind.DISPARITY
        else gt[ok].astype(np.float64)
    )
    try:
        scale, shift = fit_scale_shift(x, target)
    except InputError:
        return None
    return apply_scale_shift(depth_model, scale, shift, kind).astype(np.float32)


class _Pool:
    """Per-pixel values of one prior, gathered over views for the scene summary."""

    def __init__(self):
        self.depth_err: list[np.ndarray] = []  # abs rel error, pixels with depth
        self.depth_sq: list[np.ndarray] = []
        self.depth_ratio: list[np.ndarray] = []
        self.depth_conf: list[np.ndarray] = []
        self.normal_err: list[np.ndarray] = []
        self.normal_conf: list[np.ndarray] = []
        self.foreground = 0
        self.confident = 0
        self.has_conf = False


def _stats(err, sq, ratio, nerr) -> dict:
    out = depth_stats(err, sq, ratio)
    if len(nerr):
        out.update(normal_mean=float(nerr.mean()), normal_median=float(np.median(nerr)))
    else:
        out.update(normal_mean=math.nan, normal_median=math.nan)
    return out


def _metrics(pool: _Pool, steps: int) -> tuple[dict, dict | None]:
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    err, sq, ratio = cat(pool.depth_err), cat(pool.depth_sq), cat(pool.depth_ratio)
    nerr = cat(pool.normal_err)
    out = _stats(err, sq, ratio, nerr)
    out["foreground_pixels"] = pool.foreground
    out["depth_coverage"] = (
        len(err) / pool.foreground
        if pool.foreground and len(err)
        else (0.0 if pool.foreground else math.nan)
    )
    curves = None
    if pool.has_conf:
        dconf, nconf = cat(pool.depth_conf), cat(pool.normal_conf)
        conf_d = dconf > CONFIDENT
        conf_n = nconf > CONFIDENT
        sub = _stats(err[conf_d], sq[conf_d], ratio[conf_d], nerr[conf_n])
        out.update({f"{k}_confident": v for k, v in sub.items()})
        out["confident_fraction"] = (
            pool.confident / pool.foreground if pool.foreground else math.nan
        )
        # sparsification on depth error where there is depth, else on the normal angle
        e, c = (err, dconf) if len(err) else (nerr, nconf)
        split = error_split(e, c) if len(e) else {"above": math.nan, "below": math.nan}
        key = "abs_rel" if len(err) else "normal"
        out[f"{key}_above"], out[f"{key}_below"] = split["above"], split["below"]
        if len(e):
            fractions, curve, oracle = sparsification(e, c, steps)
            a = curve_area(fractions, curve - oracle)
            r = curve_area(fractions, float(e.mean()) - oracle)
            out.update(
                ause=a, ause_random=r, ause_ratio=a / r if r > 0 else math.nan, ause_error=key
            )
            curves = {
                "error": key,
                "fractions": fractions,
                "curve": curve,
                "oracle": oracle,
                "random": np.full(steps, float(e.mean())),
            }
    return out, curves


def evaluate_cache(
    cache_path: str | Path,
    priors: Sequence[str],
    scene_root: str | Path | None = None,
    *,
    steps: int = SPARSIFICATION_STEPS,
) -> EvalReport:
    """Compare priors of a cache with the scene's ground truth, per view and per scene.

    Depth is taken as stored (scene units, after the prior's own alignment);
    a prior without aligned depth gets a per-view least-squares scale and shift
    to the ground truth (in inverse depth for disparity), stated in the row's
    ``alignment``. Normals are compared over the foreground (pixels with
    ground truth). With a confidence, the same metrics over C > 0.5, the mean
    error above and below C = 0.5 and sparsification / AUSE are added.

    Args:
        cache_path: the cache store.
        priors: prior names to compare side by side.
        scene_root: the scene with the ground truth; default: the scene folder
            recorded in the cache.
        steps: sparsification fractions.
    Returns:
        An :class:`EvalReport`.
    Raises:
        InputError: a prior the cache lacks, a scene without ground truth,
            ground truth of another size than the prior.
    """
    from priorbake.cache.reader import open_cache

    cache = open_cache(cache_path)
    have = ", ".join(cache.priors) or "none"
    if not priors:
        raise InputError(
            f"{cache.path}: name at least one --prior to evaluate (the cache has: {have})"
        )
    for name in priors:
        if name not in cache.priors:
            raise InputError(
                f"{cache.path}: no prior '{name}' (the cache has: {have}); pick one with --prior"
            )
    if scene_root is None:
        source = cache.scene.get("source")
        if not source:
            raise InputError(
                f"{cache.path}: the cache records no scene folder; pass the scene folder with "
                "--scene-root"
            )
        scene_root = Path(source)
        if not scene_root.is_dir():
            raise InputError(
                f"{cache.path}: the scene folder it was baked from ({scene_root}) is gone; pass "
                "the scene folder with --scene-root"
            )
    scene_root = Path(scene_root)
    report = EvalReport(str(cache.path), str(scene_root), list(priors))

    gts = {}
    for i, name in enumerate(cache.names):
        depth, normal = read_ground_truth(scene_root, name, cache.cam_from_world[i], cache.K[i])
        if depth is not None or normal is not None:
            gts[i] = (depth, normal)
    if not gts:
        looked = ground_truth_paths(scene_root, cache.names[0])
        tried = ", ".join(str(p.relative_to(scene_root)) for ps in looked.values() for p in ps)
        raise InputError(
            f"{scene_root}: no ground truth for the cache's views (looked for {tried} and the "
            "same for the other "
            "views); eval needs ground-truth depth or normal maps beside the images"
        )
    if len(gts) < len(cache.names):
        report.notes.append(
            f"{len(cache.names) - len(gts)} of {len(cache.names)} views have no ground truth and "
            "were skipped"
        )

    for prior_name in priors:
        prior = cache.prior(prior_name)
        depth_kind = prior.attrs.get("depth", {}).get("kind", "none")
        aligned_how = prior.attrs.get("depth", {}).get("aligned", "none")
        pool = _Pool()
        skipped = 0
        for i, (gt_depth, gt_normal) in gts.items():
            view = prior[i]
            if not view.done:
                skipped += 1
                continue
            w, h = view.size
            gt_any = gt_depth if gt_depth is not None else gt_normal
            assert gt_any is not None  # gts holds only views with some ground truth
            gt_shape = gt_any.shape[:2]
            if gt_shape != (h, w):
                what = ground_truth_paths(scene_root, view.name)[
                    "depth" if gt_depth is not None else "normal"
                ][0]
                raise InputError(
                    f"{what}: ground truth is {gt_shape[1]}x{gt_shape[0]} but prior "
                    f"'{prior_name}' stores "
                    f"{view.name} at {w}x{h}; evaluate a cache baked at the images' resolution "
                    "(--scale 1)"
                )
            fg = np.isfinite(gt_any) if gt_depth is not None else np.isfinite(gt_any).all(axis=-1)
            row: dict = {"prior": prior_name, "view": view.name, "foreground_pixels": int(fg.sum())}
            pred = None
            if view.depth is not None and np.isfinite(view.depth).any():
                pred = view.depth
                row["alignment"] = f"prior ({aligned_how})"
            elif view.depth_model is not None and gt_depth is not None:
                pred = _fit_to_gt(view.depth_model, gt_depth, fg, depth_kind)
                row["alignment"] = _ALIGN_GT
            else:
                row["alignment"] = "none"
            conf = view.confidence
            view_pool = _Pool()
            view_pool.foreground = int(fg.sum())
            view_pool.has_conf = conf is not None
            if pred is not None and gt_depth is not None:
                ok, err, sq, ratio = depth_arrays(pred, gt_depth, fg)
                view_pool.depth_err.append(err)
                view_pool.depth_sq.append(sq)
                view_pool.depth_ratio.append(ratio)
                if conf is not None:
                    view_pool.depth_conf.append(conf[ok].astype(np.float64))
                    view_pool.confident = int((fg & np.isfinite(pred) & (conf > CONFIDENT)).sum())
            elif conf is not None:
                view_pool.confident = int((fg & (conf > CONFIDENT)).sum())
            if view.normal is not None and gt_normal is not None:
                ang = normal_angular_error(view.normal, gt_normal)
                okn = fg & np.isfinite(ang)
                view_pool.normal_err.append(ang[okn])
                if conf is not None:
                    view_pool.normal_conf.append(conf[okn].astype(np.float64))
            metrics, _ = _metrics(view_pool, steps)
            row.update(metrics)
            report.rows.append(row)
            for attr in (
                "depth_err",
                "depth_sq",
                "depth_ratio",
                "depth_conf",
                "normal_err",
                "normal_conf",
            ):
                getattr(pool, attr).extend(getattr(view_pool, attr))
            pool.foreground += view_pool.foreground
            pool.confident += view_pool.confident
            pool.has_conf = pool.has_conf or view_pool.has_conf
        if skipped:
            report.notes.append(f"{prior_name}: {skipped} views not baked yet were skipped")
        if pool.foreground == 0:
            raise InputError(
                f"{cache.path}: prior '{prior_name}' has no finished view with ground truth; "
                "finish the bake first"
            )
        summary, curves = _metrics(pool, steps)
        alignments = sorted({r["alignment"] for r in report.rows if r["prior"] == prior_name})
        summary["alignment"] = ", ".join(alignments)
        summary["views"] = sum(1 for r in report.rows if r["prior"] == prior_name)
        report.summary[prior_name] = summary
        if curves is not None:
            report.curves[prior_name] = curves
        if _ALIGN_GT in alignments:
            report.notes.append(
                f"{prior_name}: depth is not in scene units; alignment: {_ALIGN_GT}"
            )
    return report
