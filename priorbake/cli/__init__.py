"""The command line: the only module that talks to the terminal.

Commands are thin: they call the library and turn its errors into one
``Error: ...`` line (exit 2 for bad input, 1 when a run had failed views).
"""

from __future__ import annotations

import json
import shutil
import sys
from contextlib import contextmanager

import click
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from priorbake import __version__
from priorbake.errors import InputError, PriorbakeError, RunFailed

__all__ = ["main"]

console = Console(stderr=True, highlight=False)
# Wide enough for the eval table; a terminal wider than this gets its own width.
out = Console(highlight=False, soft_wrap=True, width=max(160, shutil.get_terminal_size((160, 24)).columns))


class UserError(click.ClickException):
    """Bad input: one line, exit code 2."""

    exit_code = 2


class Interrupted(click.ClickException):
    """Ctrl-C: what was written is kept; exit code 130 as for SIGINT."""

    exit_code = 130


@contextmanager
def user_errors():
    try:
        yield
    except InputError as exc:
        raise UserError(str(exc)) from None
    except RunFailed as exc:
        raise click.ClickException(str(exc)) from None
    except PriorbakeError as exc:
        raise UserError(str(exc)) from None


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="priorbake")
def main() -> None:
    """Bake geometric priors (depth, normals, confidence) for Gaussian-splatting trainers."""


# -- run ---------------------------------------------------------------------

DEVICES = ["auto", "cpu", "cuda", "tensorrt", "coreml", "dml"]


def _views_per_second(task) -> str:
    speed = task.finished_speed or task.speed
    return f"{speed:.2f} views/s" if speed else "- views/s"


class _RateColumn(TextColumn):
    def __init__(self):
        super().__init__("")

    def render(self, task):
        from rich.text import Text

        return Text(_views_per_second(task))


@main.command()
@click.option("--model", "model_name", required=True, help="vggt, depth-anything-v2, depth-anything-v2-metric, stablenormal, planesweep, or any name with --spec.")
@click.option("--scene", required=True, help="dataset/name under --data-root, or a path to a scene folder.")
@click.option("--data-root", envvar="PRIORBAKE_DATA", type=click.Path(file_okay=False), help="Folder of datasets [env PRIORBAKE_DATA; default ./data].")
@click.option("--cache-dir", envvar="PRIORBAKE_CACHE", default="cache", show_default=True, type=click.Path(file_okay=False), help="Cache root [env PRIORBAKE_CACHE].")
@click.option("--weights", type=click.Path(dir_okay=False), help="ONNX file [default models/<model>.onnx; env PRIORBAKE_MODELS sets the folder].")
@click.option("--spec", type=click.Path(dir_okay=False), help="TOML spec of a single-view model (see models/README.md).")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
@click.option("--scale", type=float, default=1.0, show_default=True, help="Store maps at this fraction of the image size (K scaled to match).")
@click.option("--split", default="train", show_default=True, help="Blender scenes: transforms_<split>.json.")
@click.option("--name", "prior_name", help="Prior group name in the cache [default: the model name].")
@click.option("--max-frames", type=click.IntRange(min=1), help="VGGT: frames in one forward pass [default 32].")
@click.option("--context", type=click.IntRange(min=0), help="VGGT: extra neighbouring views per window, run but not written.")
@click.option("--num-planes", type=click.IntRange(min=2), help="planesweep: depth planes.")
@click.option("--neighbours", type=click.IntRange(min=1), help="planesweep: neighbour views per view.")
@click.option("--resolution", type=click.IntRange(min=16), help="planesweep: long side of the matching resolution.")
@click.option("--confidence", "confidence_mode", type=click.Choice(["model", "consistency"]), default="model", show_default=True, help="consistency: also derive a multi-view consistency confidence (monocular priors).")
@click.option("--undistort", is_flag=True, help="Undistort a distorted COLMAP scene first (into <scene>/priorbake_undistorted).")
@click.option("--force", is_flag=True, help="Replace a cache or prior made from other images, weights or options.")
@click.option("--dry-run", is_flag=True, help="Print the scene and the forward-pass plan; write nothing.")
def run(model_name, scene, data_root, cache_dir, weights, spec, device, scale, split, prior_name,
        max_frames, context, num_planes, neighbours, resolution, confidence_mode, undistort, force, dry_run):
    """Bake one model's priors for one scene into the cache."""
    from priorbake.bake.pipeline import bake
    from priorbake.cache.layout import store_path
    from priorbake.models.registry import load_model
    from priorbake.scene import load_scene

    with user_errors():
        if not scale > 0 or scale > 1:
            raise InputError(f"--scale must be in (0, 1], got {scale}")
        loaded = load_scene(scene, data_root, split=split, undistort=undistort)
        options = {"max_frames": max_frames, "context": context, "num_planes": num_planes,
                   "neighbours": neighbours, "resolution": resolution}
        _check_options(model_name, spec, options)
        model = load_model(model_name, weights=weights, device=device, spec=spec, options=options)
        fallback = getattr(getattr(model, "session", None), "fallback_message", None)
        for note in [*loaded.extras.get("warnings", []), *([fallback] if fallback else [])]:
            console.print(f"[yellow]note:[/] {escape(note)}")
        path = store_path(cache_dir, loaded.id, loaded.split)
        if dry_run:
            _print_plan(loaded, model, path)
            return
        console.print(f"{loaded.id}: {len(loaded.views)} views ({loaded.layout}) -> {path}")
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                      _RateColumn(), TextColumn("eta"), TimeRemainingColumn(), console=console,
                      transient=False) as progress:
            task = progress.add_task(model.name, total=None)

            def on_start(to_write, skipped):
                if skipped:
                    console.print(f"resuming: {skipped} views already done")
                progress.update(task, total=to_write)

            try:
                summary = bake(loaded, model, path, force=force, scale=scale, name=prior_name,
                               progress=lambda n: progress.advance(task, n), on_start=on_start)
            except KeyboardInterrupt:
                progress.stop()
                raise Interrupted(
                    "interrupted; the views written so far are kept: rerun the same command to resume"
                ) from None
        if confidence_mode == "consistency" and summary.status == "complete":
            from priorbake.derive.consistency import compute_consistency

            derived = compute_consistency(path, summary.prior, force=force)
            summary.notes.append(f"consistency confidence in prior '{derived.target}' ({derived.written} views written)")
        _print_summary(summary, model)
        if summary.failed:
            raise RunFailed(
                f"{len(summary.failed)} of {summary.total} views failed (listed above; the others are "
                f"written): fix the cause and rerun to retry them", list(summary.failed))


def _check_options(model_name: str, spec, options: dict) -> None:
    owners = {"max_frames": "vggt", "context": "vggt", "num_planes": "planesweep",
              "neighbours": "planesweep", "resolution": "planesweep"}
    for key, value in options.items():
        if value is not None and (spec is not None or owners[key] != model_name):
            flag = "--" + key.replace("_", "-")
            raise InputError(f"{flag} applies to --model {owners[key]}, not {model_name}; drop it")


def _print_plan(scene, model, path) -> None:
    batches = model.plan(scene)
    out.print(f"scene {scene.id} ({scene.layout}): {len(scene.views)} views, sparse points: {scene.has_sparse}")
    out.print(f"model {model.name}: {len(batches)} forward passes -> {path}")
    names = [v.name for v in scene.views]
    for k, batch in enumerate(batches):
        context = [names[i] for i in batch.run if i not in batch.write]
        line = f"  pass {k + 1}: writes {len(batch.write)} [{', '.join(names[i] for i in batch.write)}]"
        if context:
            line += f" + context {len(context)} [{', '.join(context)}]"
        out.print(line)


def _print_summary(summary, model) -> None:
    table = Table(title=f"{summary.prior} -> {summary.cache_path}", show_header=False, box=None)
    table.add_row("views", f"{summary.written} written, {summary.skipped} already done, {len(summary.failed)} failed, {summary.total} in scene")
    table.add_row("time", f"{summary.seconds:.1f} s ({summary.views_per_second:.2f} views/s), {summary.seconds_in_model:.1f} s in the model")
    if summary.methods:
        table.add_row("alignment", ", ".join(f"{k}: {v}" for k, v in sorted(summary.methods.items())))
    table.add_row("status", summary.status)
    for name, reason in summary.failed.items():
        table.add_row("failed", escape(f"{name}: {reason}"))
    for note in summary.notes:
        table.add_row("note", escape(note))
    out.print(table)


# -- inspect -----------------------------------------------------------------

@main.command()
@click.argument("cache_path", type=click.Path())
@click.option("--validate", is_flag=True, help="Check schema, shapes, NaN fractions and completeness (exit 1 on a problem).")
@click.option("--preview", type=click.Path(dir_okay=False), help="Write a PNG contact sheet: image | depth | normal | confidence.")
@click.option("--prior", "priors", multiple=True, help="Only these priors (repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def inspect(cache_path, validate, preview, priors, as_json):
    """Report what a cache holds."""
    from priorbake.cache.reader import open_cache
    from priorbake.report.inspection import inspect_cache
    from priorbake.report.preview import write_preview

    with user_errors():
        report = inspect_cache(cache_path, validate=validate)
        if priors:
            missing = [p for p in priors if p not in report["priors"]]
            if missing:
                raise InputError(f"--prior {missing[0]}: not in {cache_path} (it has: {', '.join(report['priors']) or 'none'})")
            report["priors"] = {k: v for k, v in report["priors"].items() if k in priors}
        if preview:
            write_preview(open_cache(cache_path), preview, list(report["priors"]))
    if as_json:
        out.print_json(json.dumps(report))
    else:
        _print_report(report)
        if preview:
            out.print(f"preview: {preview}")
    if validate and report["problems"]:
        raise click.ClickException(f"{len(report['problems'])} problems in {cache_path} (listed above)")


def _fmt(x, digits=4) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def _print_report(report: dict) -> None:
    scene = report["scene"]
    out.print(f"[bold]{report['path']}[/]  ({report['format']['name']} {report['format']['version']}, written by priorbake {report['writer']['version']})")
    out.print(f"scene {scene['id']} ({scene['layout']}) from {scene['source']}: {report['views']} views, "
              f"{report['size_range']['width'][1]}x{report['size_range']['height'][1]} max, scale {scene['scale']}, sparse points: {scene.get('has_sparse')}")
    if not report["priors"]:
        out.print("no priors yet")
    for name, p in report["priors"].items():
        out.print(f"\n[bold]{name}[/]: {p['model']} ({p['kind']}), {p['done']}/{p['total']} views done, {p['status']}")
        w = p["weights"]
        out.print(f"  weights: {w['file']} sha256 {w['sha256'][:16]}… {w['bytes']:,} bytes" if w else "  weights: none")
        if p.get("runtime"):
            out.print(escape(f"  runtime: {json.dumps(p['runtime'])}"))
        out.print(escape(f"  options: {json.dumps(p['options'])}  preprocess: {json.dumps(p['preprocess'])}"))
        for arr, meta in p["arrays"].items():
            out.print(f"  {arr:<15} {meta['dtype']:<8} {tuple(meta['shape'])}")
        d = p["depth_attrs"]
        out.print(f"  depth: {d['kind']}, units {d['units']}, aligned {d['aligned']}")
        if d.get("note"):
            out.print(f"  [yellow]note:[/] {escape(d['note'])}")
        for key in ("depth_percentiles", "depth_model_percentiles"):
            if p[key]:
                out.print(f"  {key.replace('_percentiles', '')} p1/p50/p99: " + " / ".join(_fmt(p[key][q]) for q in ("p1", "p50", "p99")))
        if p["confidence"]:
            c = p["confidence"]
            derived = p["confidence_attrs"].get("derived")
            out.print(f"  confidence: mean {c['mean']:.3f}, {100 * c['fraction_above_0.5']:.1f}% above 0.5"
                      + (f" (derived: {derived.get('method')})" if derived else ""))
        a = p["alignment"]
        if d["aligned"] == "native":
            out.print("  alignment: none needed (the model's depth is in scene units)")
        elif d["kind"] != "none":
            out.print(f"  alignment: {a['aligned_views']} views aligned, rmse median {_fmt(a['rmse_median'])} max {_fmt(a['rmse_max'])} (scene units)")
        if p.get("windows"):
            w = p["windows"]
            seams = w["context_disagreement"]
            out.print(f"  windows: {w['context_views']} views also run as context; their aligned depth there differs from "
                      f"the written one by {_fmt(seams['median'], 3)} median, {_fmt(seams['max'], 3)} max (relative, "
                      f"{len(seams['views'])} views compared)")
        for view, reason in p["failed"].items():
            out.print(f"  [red]failed[/] {escape(view)}: {escape(reason)}")
    for problem in report.get("problems", []):
        out.print(f"[red]problem:[/] {escape(problem)}")
    if "problems" in report and not report["problems"]:
        out.print("validate: no problems")


@main.command()
@click.argument("cache_path", type=click.Path())
@click.option("--prior", "prior_name", required=True, help="The prior group to check.")
def status(cache_path, prior_name):
    """Exit 0 when PRIOR is complete in CACHE_PATH, 1 when it is partial or absent (for Makefiles)."""
    from priorbake.cache.reader import open_cache

    with user_errors():
        cache = open_cache(cache_path)
        if prior_name not in cache.priors:
            out.print(f"{prior_name}: absent")
            sys.exit(1)
        prior = cache.prior(prior_name)
        done = int(prior.done.sum())
        out.print(f"{prior_name}: {done}/{len(prior)} views done, {prior.attrs['status']}")
        sys.exit(0 if done == len(prior) else 1)


# -- confidence, export, eval ---------------------------------------------------

@main.command()
@click.argument("cache_path", type=click.Path())
@click.option("--prior", "prior_name", required=True, help="The prior to score (any prior, VGGT included).")
@click.option("--neighbours", type=click.IntRange(min=1), default=4, show_default=True, help="Nearest posed views each view is checked against.")
@click.option("--tau", type=click.FloatRange(min=0, min_open=True), default=0.01, show_default=True, help="Relative depth error at which agreement falls to 1/e.")
@click.option("--use-normals", is_flag=True, help="Also score the agreement of normals.")
@click.option("--depth-prior", help="Take depth from this prior (for normals-only priors such as stablenormal).")
@click.option("--target", help="Prior group to write [default: <prior>+consistency].")
@click.option("--force", is_flag=True, help="Recompute views already done, or with other parameters.")
def confidence(cache_path, prior_name, neighbours, tau, use_normals, depth_prior, target, force):
    """Derive a multi-view consistency confidence for a cached prior."""
    from priorbake.derive.consistency import compute_consistency

    with user_errors():
        with Progress(TextColumn("[bold]consistency"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=console) as progress:
            task = progress.add_task("consistency", total=None)
            summary = compute_consistency(
                cache_path, prior_name, neighbours=neighbours, tau=tau, use_normals=use_normals,
                depth_prior=depth_prior, target=target, force=force,
                progress=lambda done, total: progress.update(task, completed=done, total=total),
            )
    out.print(f"{summary.source} -> {summary.target}: {summary.written} views written, {summary.skipped} already done")
    for name in summary.missing:
        out.print(f"[yellow]skipped[/] {name}: not done in '{summary.source}'")


@main.command()
@click.argument("cache_path", type=click.Path())
@click.option("--prior", "prior_name", required=True, help="The prior to export.")
@click.option("--format", "fmt", type=click.Choice(["cmgs", "nerfstudio", "npy"]), required=True,
              help="cmgs: the authors' trainer (.pt beside images/); nerfstudio: depth .npy + transforms.json + dn-splatter normals; npy: plain arrays + cameras.json.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Output folder [default: the layout's place in the scene folder].")
@click.option("--overwrite", is_flag=True, help="Replace files that exist.")
@click.option("--scene-root", type=click.Path(file_okay=False), help="The scene folder, if it moved since the bake.")
@click.option("--split", help="Blender scenes: the split [default: the baked one].")
def export(cache_path, prior_name, fmt, out_dir, overwrite, scene_root, split):
    """Write a cached prior in the layout another trainer reads."""
    from priorbake.export.formats import export_cache

    with user_errors():
        result = export_cache(cache_path, prior_name, fmt, out_dir, overwrite=overwrite,
                              scene_root=scene_root, split=split)
    meta = result.metadata
    out.print(f"{fmt}: {len(result)} files for {meta.get('views')} views -> {meta.get('out_dir')}")
    out.print(f"depth from {meta.get('depth_source')} ({meta.get('depth_units')} units), confidence: {meta.get('confidence')}")
    for note in meta.get("notes", []):
        out.print(f"note: {note}")


@main.command(name="eval")
@click.argument("cache_path", type=click.Path())
@click.option("--prior", "priors", multiple=True, required=True, help="Prior to evaluate (repeat to compare side by side).")
@click.option("--scene-root", type=click.Path(file_okay=False), help="Scene with ground truth [default: the baked scene].")
@click.option("--per-view/--scene-only", default=True, show_default=True, help="Show a row per view.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--plot", type=click.Path(dir_okay=False), help="Write the sparsification curves as a PNG.")
def eval_(cache_path, priors, scene_root, per_view, as_json, plot):
    """Measure priors against the scene's ground-truth depth and normals."""
    from priorbake.evaluate.evaluation import evaluate_cache, plot_sparsification

    with user_errors():
        report = evaluate_cache(cache_path, list(priors), scene_root)
        if plot:
            plot_sparsification(report, plot)
    if as_json:
        out.print_json(report.dumps())
        return
    _print_eval(report, per_view)
    if plot:
        out.print(f"sparsification plot: {plot}")


def _print_eval(report, per_view: bool) -> None:
    from priorbake.evaluate.evaluation import TABLE_COLUMNS

    table = Table(*[title for _, title, _ in TABLE_COLUMNS], title=f"eval {report.cache_path}")
    for row in report.table_rows(per_view=per_view):
        table.add_row(*[escape(c) for c in row])
    out.print(table)
    out.print("depth: AbsRel, RMSE (scene units), d<1.25; normals: angular error in degrees over the foreground; "
              "@C: pixels with C > 0.5; AUSE against the oracle ordering (rnd: a random ordering)")
    for note in report.notes:
        out.print(f"note: {escape(note)}")


# -- demo ----------------------------------------------------------------------

@main.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="demo-out", show_default=True, help="Where the scene, cache and images go.")
@click.option("--model", "model_name", default="planesweep", show_default=True, help="Any model `run` takes.")
@click.option("--weights", type=click.Path(dir_okay=False), help="Weights for a model that needs them.")
@click.option("--views", type=click.IntRange(16, 32), default=24, show_default=True, help="Cameras around the objects.")
@click.option("--size", default="320x240", show_default=True, help="Image size WxH.")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
def demo(out_dir, model_name, weights, views, size, device):
    """Generate a synthetic scene, bake priors, then inspect and evaluate them."""
    import time
    from pathlib import Path

    from priorbake.bake.pipeline import bake
    from priorbake.cache.layout import store_path
    from priorbake.cache.reader import open_cache
    from priorbake.evaluate.evaluation import evaluate_cache, plot_sparsification
    from priorbake.models.registry import load_model
    from priorbake.report.inspection import inspect_cache
    from priorbake.report.preview import write_preview
    from priorbake.scene import load_scene
    from priorbake.scene.synthetic import generate_scene

    with user_errors():
        try:
            width, height = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise InputError(f"--size {size!r}: expected WIDTHxHEIGHT, e.g. 320x240") from None
        out_path = Path(out_dir)
        started = time.perf_counter()
        root = generate_scene(out_path / "data" / "demo" / "synthetic", n_views=views, size=(width, height))
        console.print(f"scene: {views} views {width}x{height} with ground truth -> {root} ({time.perf_counter() - started:.1f} s)")
        scene = load_scene(str(root))
        model = load_model(model_name, weights=weights, device=device)
        path = store_path(out_path / "cache", scene.id)
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), _RateColumn(),
                      TimeRemainingColumn(), console=console) as progress:
            task = progress.add_task(model.name, total=None)
            summary = bake(scene, model, path, force=True,
                           progress=lambda n: progress.advance(task, n),
                           on_start=lambda todo, done: progress.update(task, total=todo))
        _print_summary(summary, model)
        _print_report(inspect_cache(path))
        report = evaluate_cache(path, [summary.prior])
        _print_eval(report, per_view=False)
        preview = write_preview(open_cache(path), out_path / "preview.png")
        plot = plot_sparsification(report, out_path / "sparsification.png")
        (out_path / "eval.json").write_text(report.dumps())
    out.print(f"preview: {preview}\nsparsification curves: {plot}\neval: {out_path / 'eval.json'}")
    if summary.prior == "planesweep":
        out.print("targets (planesweep, demo scene):")
        for check in report.target_checks(summary.prior):
            value = "-" if check["value"] is None else f"{check['value']:.4g}"
            verdict = "met" if check["ok"] else ("missed" if check["by"] is None else f"missed by {check['by']:.4g}")
            out.print(f"  {check['name']} {check['op']} {check['bound']}: {value} ({verdict})")
    out.print(f"demo finished in {time.perf_counter() - started:.1f} s")


# -- models ------------------------------------------------------------------

@main.command()
@click.option("--models-dir", envvar="PRIORBAKE_MODELS", type=click.Path(file_okay=False), help="Where weights are looked for [env PRIORBAKE_MODELS; default ./models].")
def models(models_dir):
    """List the models priorbake knows and whether their weights are in place."""
    from priorbake.models.registry import MODELS, default_weights

    table = Table("model", "kind", "weights", "status")
    for info in MODELS.values():
        if not info.needs_weights:
            table.add_row(info.name, info.kind, "-", "ready (no weights)")
            continue
        path = default_weights(info.name, models_dir)
        table.add_row(info.name, info.kind, str(path), "found" if path.is_file() else "missing (see models/README.md)")
    out.print(table)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
