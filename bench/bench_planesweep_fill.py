"""Plane-sweep hole filling (``fill_holes``) on and off, side by side in one run.

On the demo scene (``priorbake demo``'s generator, 24 views 320x240, ground
truth) it prints, for the plane-sweep prior baked without and with filling:
the NaN share of all pixels, the confident share of the foreground (C > 0.5),
AbsRel over the confident pixels and over all valid pixels, and the AbsRel
and largest normalised confidence of the filled pixels. On lego_mini (optional
test data, as bench_planesweep_real.py) it prints the NaN share of the
foreground (alpha > 0) and the confident share, without and with filling.

    .venv/bin/python bench/bench_planesweep_fill.py [--data DIR] [--scale 0.5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import priorbake  # noqa: E402
from priorbake.bake.pipeline import _load, bake, scale_scene  # noqa: E402
from priorbake.evaluate.evaluation import evaluate_cache  # noqa: E402
from priorbake.evaluate.ground_truth import read_ground_truth  # noqa: E402
from priorbake.models.planesweep.model import PlaneSweepModel  # noqa: E402
from priorbake.scene import load_scene  # noqa: E402
from priorbake.scene.synthetic import generate_scene  # noqa: E402


def demo(out: Path) -> None:
    root = generate_scene(out / "demo", n_views=24, size=(320, 240))
    scene = load_scene(str(root))
    priors = {}
    for fill in (False, True):
        path = out / f"demo_{fill}.zarr"
        bake(scene, PlaneSweepModel(fill_holes=fill), path, force=True)
        report = evaluate_cache(path, ["planesweep"])
        priors[fill] = (
            priorbake.open_cache(path).prior("planesweep"),
            report.summary["planesweep"],
        )
    filled_err, filled_conf = [], []
    for i, view in enumerate(scene.views):
        before, after = priors[False][0][i], priors[True][0][i]
        filled = np.isnan(before.depth) & np.isfinite(after.depth)
        gt, _ = read_ground_truth(Path(root), view.name)
        if gt is None or not filled.any():
            continue
        ok = filled & np.isfinite(gt) & (gt > 0)
        filled_err.append(np.abs(after.depth[ok] - gt[ok]) / gt[ok])
        filled_conf.append(after.confidence[filled])
    for fill in (False, True):
        prior, summary = priors[fill]
        nan = np.mean([np.isnan(prior[i].depth).mean() for i in range(len(scene.views))])
        print(
            f"demo, fill_holes={fill}: NaN {100 * nan:.2f}% of the pixels, "
            f"confident {100 * summary['confident_fraction']:.1f}%, "
            f"AbsRel@C {summary['abs_rel_confident']:.4f}, AbsRel {summary['abs_rel']:.4f}, "
            f"normal median {summary.get('normal_median', float('nan')):.1f} deg, "
            f"AUSE ratio {summary.get('ause_ratio', float('nan')):.3f}"
        )
    if filled_err:
        e, c = np.concatenate(filled_err), np.concatenate(filled_conf)
        print(
            f"  filled pixels: {len(c)}, AbsRel mean {e.mean():.4f} median {np.median(e):.4f}, "
            f"largest normalised confidence {c.max():.3f}"
        )


def lego(data: Path, scale: float, out: Path) -> None:
    scene = load_scene(str(data))
    scaled = scale_scene(scene, scale)
    for fill in (False, True):
        path = out / f"lego_{fill}.zarr"
        summary = bake(scene, PlaneSweepModel(fill_holes=fill), path, scale=scale, force=True)
        prior = priorbake.open_cache(path).prior(summary.prior)
        fg = nan = confident = 0
        for i, view in enumerate(scaled.views):
            mask = _load(scene.views[i], view.size).mask
            got = prior[i]
            fg += int(mask.sum())
            nan += int((np.isnan(got.depth) & mask).sum())
            confident += int(((np.nan_to_num(got.confidence) > 0.5) & mask).sum())
        print(
            f"lego_mini, fill_holes={fill}: NaN {100 * nan / fg:.2f}% of the foreground, "
            f"confident {100 * confident / fg:.1f}%"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(os.environ.get("PRIORBAKE_TEST_DATA", "data")) / "lego_mini"
    parser.add_argument("--data", type=Path, default=default)
    parser.add_argument("--scale", type=float, default=0.5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        demo(Path(tmp))
        if args.data.is_dir():
            lego(args.data, args.scale, Path(tmp))
        else:
            print(f"{args.data}: absent, lego_mini skipped")


if __name__ == "__main__":
    main()
