"""`priorbake inspect`: report what a cache holds, validate it, preview it."""

from __future__ import annotations

import json

import click
from rich.markup import escape

from priorbake.cli.common import out, user_errors


@click.command()
@click.argument("cache_path", type=click.Path())
@click.option(
    "--validate",
    is_flag=True,
    help="Check schema, shapes, NaN fractions and completeness (exit 1 on a problem).",
)
@click.option(
    "--preview",
    type=click.Path(dir_okay=False),
    help="Write a PNG contact sheet: image | depth | normal | confidence.",
)
@click.option("--prior", "priors", multiple=True, help="Only these priors (repeatable).")
@click.option(
    "--strict",
    is_flag=True,
    help="Validate, and fail (exit 1) on warnings too: few confident pixels, near-constant "
    "depth, many unaligned views, normals facing away, NaN over much of a view.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON (strict: no NaN).")
def inspect(
    cache_path: str,
    validate: bool,
    preview: str | None,
    priors: tuple[str, ...],
    as_json: bool,
    strict: bool,
) -> None:
    """Report what a cache holds."""
    from priorbake.cache.reader import open_cache
    from priorbake.report.inspection import inspect_cache, strict_json
    from priorbake.report.preview import write_preview

    validate = validate or strict
    with user_errors():
        if preview:
            from priorbake.report.plots import check_png_path

            check_png_path(preview, "--preview")
        report = inspect_cache(cache_path, validate=validate, priors_wanted=priors)
        if preview:
            write_preview(open_cache(cache_path), preview, list(report["priors"]))
    if as_json:
        out.print_json(json.dumps(strict_json(report), allow_nan=False))
    else:
        print_report(report)
        if preview:
            out.print(f"preview: {preview}")
    if validate and report["problems"]:
        raise click.ClickException(
            f"{len(report['problems'])} problems in {cache_path} (listed above)"
        )
    if strict and report["warnings"]:
        raise click.ClickException(
            f"{len(report['warnings'])} warnings in {cache_path} (listed above; --strict)"
        )


def _fmt(x, digits=4) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def print_report(report: dict) -> None:
    scene = report["scene"]
    out.print(
        f"[bold]{report['path']}[/]  ({report['format']['name']} {report['format']['version']}, "
        f"written by priorbake {report['writer']['version']})"
    )
    out.print(
        f"scene {scene['id']} ({scene['layout']}) from {scene['source']}: {report['views']} views, "
        f"{report['size_range']['width'][1]}x{report['size_range']['height'][1]} max, scale "
        f"{scene['scale']}, sparse points: {scene.get('has_sparse')}"
    )
    if scene.get("poses_digest"):
        out.print(
            f"inputs: poses sha256 {scene['poses_digest'][:16]}…, sparse sha256 "
            f"{scene['sparse_digest'][:16]}…, each image's sha256 in state/image_sha256"
        )
    if not report["priors"]:
        out.print("no priors yet")
    for name, p in report["priors"].items():
        out.print(
            f"\n[bold]{name}[/]: {p['model']} ({p['kind']}), {p['done']}/{p['total']} views done, "
            f"{p['status']}"
        )
        w = p["weights"]
        out.print(
            f"  weights: {w['file']} sha256 {w['sha256'][:16]}… {w['bytes']:,} bytes"
            if w
            else "  weights: none"
        )
        if p.get("runtime"):
            out.print(escape(f"  runtime: {json.dumps(p['runtime'])}"))
        out.print(
            escape(
                f"  options: {json.dumps(p['options'])}  preprocess: {json.dumps(p['preprocess'])}"
            )
        )
        for arr, meta in p["arrays"].items():
            out.print(f"  {arr:<15} {meta['dtype']:<8} {tuple(meta['shape'])}")
        d = p["depth_attrs"]
        out.print(f"  depth: {d['kind']}, units {d['units']}, aligned {d['aligned']}")
        if d.get("note"):
            out.print(f"  [yellow]note:[/] {escape(d['note'])}")
        for key in ("depth_percentiles", "depth_model_percentiles"):
            if p[key]:
                out.print(
                    f"  {key.replace('_percentiles', '')} p1/p50/p99: "
                    + " / ".join(_fmt(p[key][q]) for q in ("p1", "p50", "p99"))
                )
        if p["confidence"]:
            c = p["confidence"]
            derived = p["confidence_attrs"].get("derived")
            share = c["confident_share"]
            with_depth = share["pixels_with_depth"]
            out.print(
                f"  confidence: mean {c['mean']:.3f}; confident (C > {c['threshold']}): "
                f"{100 * share['all_pixels']:.1f}% of all pixels of {c['views_sampled']} views"
                + (
                    f", {100 * with_depth:.1f}% of the pixels with depth"
                    if with_depth is not None
                    else ""
                )
                + (f" (derived: {derived.get('method')})" if derived else "")
            )
        if p.get("depth_share"):
            share = p["depth_share"]
            out.print(
                f"  depth: a value at {100 * share['all_pixels']:.1f}% of all pixels "
                f"of {share['views_sampled']} views"
            )
        a = p["alignment"]
        if d["aligned"] == "native":
            out.print("  alignment: none needed (the model's depth is in scene units)")
        elif d["kind"] != "none":
            out.print(
                f"  alignment: {a['aligned_views']} views aligned, rmse median "
                f"{_fmt(a['rmse_median'])} max {_fmt(a['rmse_max'])} (scene units)"
            )
        if p.get("windows"):
            w = p["windows"]
            seams = w["context_disagreement"]
            out.print(
                f"  windows: {w['context_views']} views also run as context; their aligned depth "
                "there differs from "
                f"the written one by {_fmt(seams['median'], 3)} median, {_fmt(seams['max'], 3)} "
                "max (relative, "
                f"{len(seams['views'])} views compared)"
            )
        for view, reason in p["failed"].items():
            out.print(f"  [red]failed[/] {escape(view)}: {escape(reason)}")
    for problem in report.get("problems", []):
        out.print(f"[red]problem:[/] {escape(problem)}")
    for warning in report.get("warnings", []):
        out.print(f"[yellow]warning:[/] {escape(warning)}")
    if "problems" in report and not report["problems"]:
        warned = len(report["warnings"])
        out.print("validate: no problems" + (f", {warned} warnings" if warned else ""))
