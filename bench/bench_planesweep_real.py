"""Plane sweep on real inputs: coverage of the foreground and cross-view consistency.

On lego_mini from the optional test data ($PRIORBAKE_TEST_DATA/lego_mini: 17 NeRF-synthetic views of 800 x 800 on a sphere
around the object, alpha masks; not shipped with priorbake) it bakes the
plane-sweep prior as ``priorbake run --model planesweep`` does and prints,
over the foreground (alpha > 0):

* the share that is confident (normalised C > 0.5; target >= 25 %),
* the share of the confident pixels whose depth agrees with a neighbour's
  (the point reprojected into one of the 2 nearest views lands on a depth
  within 1 % of its own there): a cross-view consistency check,
* the share that is confident and consistent.

Then it runs ``priorbake demo``'s bake and evaluation and prints its targets
(README's demo targets).

    .venv/bin/python bench/bench_planesweep_real.py [--data DIR] [--scale 0.5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import priorbake  # noqa: E402
from priorbake.bake.pipeline import _load, bake  # noqa: E402
from priorbake.derive.reprojection import warp_depth  # noqa: E402
from priorbake.geometry.cameras import view_neighbours  # noqa: E402
from priorbake.models.planesweep.model import PlaneSweepModel  # noqa: E402
from priorbake.scene import load_scene  # noqa: E402

#: a confident point agrees with a neighbour when their depths differ by less than this
AGREEMENT = 0.01


def lego(data: Path, scale: float, model: PlaneSweepModel, out: Path) -> dict:
    from priorbake.bake.pipeline import scale_scene

    scene = load_scene(str(data))
    started = time.perf_counter()
    summary = bake(scene, model, out / "lego.zarr", scale=scale, force=True)
    seconds = time.perf_counter() - started
    prior = priorbake.open_cache(out / "lego.zarr").prior(summary.prior)
    scaled = scale_scene(scene, scale)
    cams = np.stack([v.cam_from_world for v in scaled.views])
    nbrs = view_neighbours(cams, 2)
    fg = confident = consistent = 0
    per_view = []
    for i, view in enumerate(scaled.views):
        mask = _load(scene.views[i], view.size).mask
        got = prior[i]
        conf = np.nan_to_num(got.confidence) > 0.5
        agree = np.zeros(mask.shape, bool)
        for j in nbrs[i]:
            z, sampled = warp_depth(
                got.depth,
                view.K,
                view.cam_from_world,
                prior[int(j)].depth,
                scaled.views[j].K,
                scaled.views[j].cam_from_world,
            )
            with np.errstate(invalid="ignore"):
                agree |= np.abs(sampled - z) < AGREEMENT * z
        fg += int(mask.sum())
        confident += int((conf & mask).sum())
        consistent += int((conf & mask & agree).sum())
        per_view.append((conf & mask).sum() / max(mask.sum(), 1))
    return {
        "views": len(scaled.views),
        "size": scaled.views[0].size,
        "seconds": seconds,
        "confident": confident / fg,
        "consistent_of_confident": consistent / max(confident, 1),
        "confident_and_consistent": consistent / fg,
        "worst_view": float(np.min(per_view)),
        "best_view": float(np.max(per_view)),
    }


def demo(out: Path) -> list[str]:
    from priorbake.demo import run_demo

    result = run_demo(out / "demo")
    lines = []
    for check in result.evaluation.target_checks(result.summary.prior):
        value = "-" if check["value"] is None else f"{check['value']:.4g}"
        verdict = "met" if check["ok"] else "missed"
        lines.append(f"  {check['name']} {check['op']} {check['bound']}: {value} ({verdict})")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(os.environ.get("PRIORBAKE_TEST_DATA", "data")) / "lego_mini"
    parser.add_argument("--data", type=Path, default=default)
    parser.add_argument("--scale", type=float, default=0.5)
    parser.add_argument("--no-demo", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        if args.data.is_dir():
            r = lego(args.data, args.scale, PlaneSweepModel(), out)
            w, h = r["size"]
            print(
                f"lego_mini, {r['views']} views at {w}x{h}, plane sweep defaults, {r['seconds']:.1f} s:\n"
                f"  confident (C > 0.5): {100 * r['confident']:.1f}% of the foreground "
                f"(per view {100 * r['worst_view']:.1f}-{100 * r['best_view']:.1f}%; target >= 25%)\n"
                f"  consistent with a neighbour (depth within {100 * AGREEMENT:.0f}%): "
                f"{100 * r['consistent_of_confident']:.1f}% of the confident pixels, "
                f"{100 * r['confident_and_consistent']:.1f}% of the foreground"
            )
        else:
            print(f"{args.data}: absent, lego_mini skipped")
        if not args.no_demo:
            print("demo scene (priorbake demo), plane sweep defaults:")
            print("\n".join(demo(out)))


if __name__ == "__main__":
    main()
