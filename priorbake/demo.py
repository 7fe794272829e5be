"""The whole job on a generated scene: generate, bake, inspect, evaluate, draw.

No weights are needed with the default plane-sweep model; the CLI's ``priorbake
demo`` prints what :func:`run_demo` returns.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from priorbake.bake.pipeline import BakeSummary, bake
from priorbake.cache.layout import store_path
from priorbake.cache.reader import open_cache
from priorbake.errors import InputError
from priorbake.evaluate.evaluation import EvalReport, evaluate_cache
from priorbake.models.registry import load_model
from priorbake.report.inspection import inspect_cache
from priorbake.report.plots import plot_sparsification
from priorbake.report.preview import write_preview
from priorbake.scene import load_scene
from priorbake.scene.synthetic import generate_scene

__all__ = ["DemoResult", "run_demo"]


@dataclass
class DemoResult:
    """What a demo run made: the scene folder, the bake, its report and the files written."""

    scene_root: Path
    cache_path: Path
    summary: BakeSummary
    inspection: dict
    evaluation: EvalReport
    preview: Path
    #: None for a prior without confidence (nothing to sparsify by).
    plot: Path | None
    eval_json: Path
    started: float


def run_demo(
    out_dir: str | Path,
    *,
    model_name: str = "planesweep",
    weights: str | Path | None = None,
    views: int = 24,
    size: tuple[int, int] = (320, 240),
    device: str = "auto",
    on_scene: Callable[[Path, float], None] | None = None,
    progress: Callable[[int], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
) -> DemoResult:
    """Generate a synthetic scene under ``out_dir``, bake ``model_name``, inspect and evaluate.

    ``on_scene(root, seconds)`` is called once the scene is generated; ``progress``
    and ``on_start`` are passed to :func:`priorbake.bake.pipeline.bake`.
    """
    out_path = Path(out_dir)
    width, height = size
    if width < 16 or height < 16:
        raise InputError(f"--size {width}x{height}: the demo's images need 16x16 pixels or more")
    started = time.perf_counter()
    root = generate_scene(out_path / "data" / "demo" / "synthetic", n_views=views, size=size)
    if on_scene is not None:
        on_scene(root, time.perf_counter() - started)
    scene = load_scene(str(root))
    path = store_path(out_path / "cache", scene.id)
    with load_model(model_name, weights=weights, device=device) as model:
        summary = bake(scene, model, path, force=True, progress=progress, on_start=on_start)
    inspection = inspect_cache(path)
    report = evaluate_cache(path, [summary.prior])
    preview = write_preview(open_cache(path), out_path / "preview.png")
    # A monocular prior has no confidence, so no sparsification curve to plot.
    plot = plot_sparsification(report, out_path / "sparsification.png") if report.curves else None
    eval_json = out_path / "eval.json"
    eval_json.write_text(report.dumps())
    return DemoResult(root, path, summary, inspection, report, preview, plot, eval_json, started)
