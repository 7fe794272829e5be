"""geometric_loss against its floor on one 1600x1200 view, measured side by side.

The floor is a plain expression of the same formula that touches the same
tensors the same number of times, without the checks, the NaN handling or
the schedule: the cost of the arithmetic itself. Prints min and median
times over interleaved repeats and the ratio (target <= 2x), for torch
(forward, forward + backward; CPU and CUDA when present) and numpy.

    .venv/bin/python bench/bench_loss.py [--repeats 15] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import priorbake.train as tn  # noqa: E402

H, W = 1200, 1600
K_ITER = 7500
EXP = (K_ITER - 3000) / 3000


def _inputs(rng):
    n_gs = rng.normal(size=(H, W, 3)).astype(np.float32)
    n_gs /= np.linalg.norm(n_gs, axis=-1, keepdims=True)
    n_d = n_gs + 0.1 * rng.normal(size=n_gs.shape).astype(np.float32)
    n_p = n_gs + 0.2 * rng.normal(size=n_gs.shape).astype(np.float32)
    d_gs = rng.uniform(1, 3, size=(H, W)).astype(np.float32)
    d_p = d_gs + rng.normal(0, 0.05, size=(H, W)).astype(np.float32)
    conf = rng.uniform(0, 1, size=(H, W)).astype(np.float32)
    return n_gs, n_d, d_gs, n_p, d_p, conf


def _race(candidates, repeats, sync=lambda: None):
    """Interleave the candidates so that load changes hit them alike."""
    times = {name: [] for name in candidates}
    for fn in candidates.values():  # warm-up
        fn()
    sync()
    for _ in range(repeats):
        for name, fn in candidates.items():
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            times[name].append(time.perf_counter() - t0)
    return times


def _report(title, times, ours, floor):
    lo_o, lo_f = min(times[ours]), min(times[floor])
    med_o, med_f = statistics.median(times[ours]), statistics.median(times[floor])
    print(
        f"{title:<34} ours {lo_o * 1e3:8.2f} ms (median {med_o * 1e3:8.2f})   "
        f"floor {lo_f * 1e3:8.2f} ms (median {med_f * 1e3:8.2f})   "
        f"ratio {lo_o / lo_f:5.2f}x min, {med_o / med_f:5.2f}x median"
    )


def bench_numpy(arrays, repeats):
    n_gs, n_d, d_gs, n_p, d_p, conf = arrays

    def ours():
        return tn.geometric_loss(n_gs, n_d, d_gs, n_p, d_p, conf, K_ITER)

    def floor():
        w = conf ** np.float32(EXP)
        per = 0.1 * (np.abs(n_gs - n_p).sum(-1) + np.abs(n_d - n_p).sum(-1)) + 0.1 * np.abs(
            d_gs - d_p
        )
        return float((w * per).mean())

    assert abs(ours() - floor()) <= 1e-4 * abs(floor())
    _report("numpy forward (cpu)", _race({"ours": ours, "floor": floor}, repeats), "ours", "floor")


def bench_torch(arrays, repeats, device):
    import torch

    import priorbake.train.torch_losses as tt

    n_gs, n_d, d_gs, n_p, d_p, conf = (torch.from_numpy(a).to(device) for a in arrays)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def ours():
        return tt.geometric_loss(n_gs, n_d, d_gs, n_p, d_p, conf, K_ITER)

    def floor():
        w = conf.pow(EXP)
        per = (
            0.1 * ((n_gs - n_p).abs().sum(-1) + (n_d - n_p).abs().sum(-1))
            + 0.1 * (d_gs - d_p).abs()
        )
        return (w * per).mean()

    assert abs(ours().item() - floor().item()) <= 1e-4 * abs(floor().item())
    times = _race({"ours": ours, "floor": floor}, repeats, sync)
    _report(f"torch forward ({device})", times, "ours", "floor")

    leaves = [t.clone().requires_grad_(True) for t in (n_gs, n_d, d_gs)]

    def ours_bw():
        tt.geometric_loss(leaves[0], leaves[1], leaves[2], n_p, d_p, conf, K_ITER).backward()

    def floor_bw():
        w = conf.pow(EXP)
        a, b, c = leaves
        per = 0.1 * ((a - n_p).abs().sum(-1) + (b - n_p).abs().sum(-1)) + 0.1 * (c - d_p).abs()
        (w * per).mean().backward()

    times = _race({"ours": ours_bw, "floor": floor_bw}, repeats, sync)
    _report(f"torch forward+backward ({device})", times, "ours", "floor")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (shared machines: 1)"
    )
    parser.add_argument("--no-numpy", action="store_true")
    args = parser.parse_args()
    arrays = _inputs(np.random.default_rng(0))
    print(f"geometric_loss on one {W}x{H} view, float32, k={K_ITER}, {args.repeats} repeats")
    if not args.no_numpy:
        bench_numpy(arrays, args.repeats)
    try:
        import torch
    except ImportError:
        print("torch not installed: torch rows skipped")
        return
    torch.set_num_threads(args.threads)
    bench_torch(arrays, args.repeats, "cpu")
    if torch.cuda.is_available():
        bench_torch(arrays, max(args.repeats, 50), "cuda")
        print(f"cuda device: {torch.cuda.get_device_name()}")


if __name__ == "__main__":
    main()
