"""Window planning: partition, neighbourhood, determinism, bad options."""

from __future__ import annotations

import math

import numpy as np
import pytest

from priorbake.errors import InputError, ShapeError
from priorbake.geometry.cameras import look_at
from priorbake.models.vggt.windows import describe_plan, plan_windows


def ring(n: int, radius: float = 4.0, z: float = 1.5) -> np.ndarray:
    return np.stack(
        [
            look_at(
                (radius * math.cos(2 * math.pi * i / n), radius * math.sin(2 * math.pi * i / n), z)
            )
            for i in range(n)
        ]
    )


def ring_names(n: int) -> list[str]:
    return [f"{i:04d}.png" for i in range(n)]


def check_partition(batches, n_views: int, max_frames: int, context: int) -> None:
    written = [i for b in batches for i in b.write]
    assert sorted(written) == list(range(n_views)), "every view written exactly once"
    for b in batches:
        assert len(b.run) <= max_frames
        assert set(b.write) <= set(b.run)
        assert len(set(b.run)) == len(b.run)
        assert len(b.run) - len(b.write) <= context


def ring_gap(i: int, j: int, n: int) -> int:
    d = abs(i - j) % n
    return min(d, n - d)


@pytest.mark.parametrize("context", [0, 3])
def test_ring_of_60_with_16_frames_partitions_into_arcs(context):
    n, max_frames = 60, 16
    batches = plan_windows(ring(n), max_frames, context, ring_names(n))
    check_partition(batches, n, max_frames, context)
    per_window = max_frames - context
    assert len(batches) == math.ceil(n / per_window)
    sizes = [len(b.write) for b in batches]
    assert max(sizes) - min(sizes) <= 1, f"balanced windows, got {sizes}"
    for b in batches:
        # a window of neighbouring cameras on a ring is one contiguous arc
        members = sorted(b.write)
        assert max(ring_gap(a, c, n) for a in members for c in members) == len(members) - 1, members
        # context views sit right next to the arc
        for c in set(b.run) - set(b.write):
            assert min(ring_gap(c, m, n) for m in members) <= math.ceil(context / 2) + 1


def test_plan_does_not_depend_on_image_order():
    n = 60
    cams, names = ring(n), ring_names(n)
    reference = plan_windows(cams, 16, 2, names)
    ref_named = [
        (tuple(names[i] for i in b.run), tuple(names[i] for i in b.write)) for b in reference
    ]
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(n)
        shuffled = plan_windows(cams[perm], 16, 2, [names[i] for i in perm])
        named = [
            (tuple(names[perm[i]] for i in b.run), tuple(names[perm[i]] for i in b.write))
            for b in shuffled
        ]
        # same windows, same order, each listed in name order whatever the disk order
        assert named == ref_named
    assert plan_windows(cams, 16, 2, names) == reference


def test_separate_clusters_are_never_mixed():
    # two rings of 12 cameras far apart: with 12 frames a window is exactly one ring
    a = ring(12)
    b = ring(12)
    b[:, :, 3] -= b[:, :, :3] @ np.array([100.0, 0.0, 0.0])  # shift ring b by 100 along x
    cams = np.concatenate([a, b])
    names = [f"a{i:02d}.png" for i in range(12)] + [f"b{i:02d}.png" for i in range(12)]
    batches = plan_windows(cams, 12, 0, names)
    assert sorted(sorted(bt.write) for bt in batches) == [list(range(12)), list(range(12, 24))]


def test_max_frames_one_runs_one_view_per_pass_and_ignores_context():
    batches = plan_windows(ring(7), 1, 4, ring_names(7))
    assert len(batches) == 7
    assert all(b.run == b.write and len(b.run) == 1 for b in batches)
    check_partition(batches, 7, 1, 0)


def test_window_larger_than_scene_is_one_pass_with_everything():
    names = ["c.png", "a.png", "b.png"]
    batches = plan_windows(ring(3), 16, 5, names)
    assert len(batches) == 1
    # listed in name order
    assert batches[0].run == batches[0].write == [1, 2, 0]


def test_context_is_clipped_to_leave_one_written_view():
    batches = plan_windows(ring(10), 4, 9, ring_names(10))
    check_partition(batches, 10, 4, 3)
    assert len(batches) == 10 and all(len(b.write) == 1 and len(b.run) == 4 for b in batches)


def test_without_names_the_index_order_is_canonical():
    batches = plan_windows(ring(20), 8, 1)
    check_partition(batches, 20, 8, 1)
    assert all(b.run == sorted(b.run) for b in batches)


@pytest.mark.parametrize(
    "max_frames, context, match",
    [
        (0, 0, "--max-frames"),
        (-3, 0, "--max-frames"),
        (2.5, 0, "--max-frames"),
        (True, 0, "--max-frames"),
        (4, -1, "--context"),
        (4, 1.5, "--context"),
    ],
)
def test_bad_options_are_input_errors(max_frames, context, match):
    with pytest.raises(InputError, match=match):
        plan_windows(ring(5), max_frames, context)


def test_bad_cameras_and_names():
    with pytest.raises(ShapeError, match=r"\(V, 3, 4\)"):
        plan_windows(np.zeros((5, 4, 4)), 2)
    with pytest.raises(ShapeError, match=r"\(V, 3, 4\)"):
        plan_windows(np.zeros((0, 3, 4)), 2)
    with pytest.raises(ShapeError, match="expected 5 names"):
        plan_windows(ring(5), 2, 0, ["a", "b"])
    with pytest.raises(InputError, match="unique"):
        plan_windows(ring(3), 2, 0, ["a", "a", "b"])


def test_describe_plan_lists_every_pass():
    names = ring_names(10)
    batches = plan_windows(ring(10), 4, 1, names)
    lines = describe_plan(batches, names)
    assert (
        lines[0]
        == f"10 views in {len(batches)} passes of at most 4 frames (10 written, {len(batches)} context runs)"
    )
    assert len(lines) == len(batches) + 1
    for line, b in zip(lines[1:], batches, strict=True):
        assert f"writes {len(b.write)}: " + ", ".join(names[i] for i in b.write) in line
        ctx = [names[i] for i in b.run if i not in b.write]
        assert line.endswith(f"; context {len(ctx)}: " + ", ".join(ctx))


# -- the spatial index against the former V x V computation ------------------------


def _brute_neighbours(cams: np.ndarray, k: int) -> np.ndarray:
    """The V x V reference: every pair's score, fully sorted (ties by index)."""
    from priorbake.geometry.cameras import camera_centers

    centres = camera_centers(cams)
    n = len(centres)
    dist = np.linalg.norm(centres[:, None, :] - centres[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    baseline = float(np.median(dist.min(axis=1)))
    baseline = baseline if np.isfinite(baseline) and baseline > 0 else 1.0
    axes = cams[:, 2, :3] / np.linalg.norm(cams[:, 2, :3], axis=1, keepdims=True)
    cos = np.einsum("ai,bi->ab", axes, axes)
    score = dist / baseline + 2.0 * (1.0 - np.clip(cos, -1.0, 1.0))
    np.fill_diagonal(score, np.inf)
    order = np.lexsort((np.broadcast_to(np.arange(n), score.shape), score), axis=1)
    return order[:, : min(k, n - 1)]


@pytest.mark.parametrize("layout", ["cloud", "clusters", "duplicates", "facing_away"])
def test_view_neighbours_equal_the_full_pairwise_order(layout):
    from priorbake.geometry.cameras import look_at, view_neighbours

    rng = np.random.default_rng(7)
    n = 300
    if layout == "cloud":
        centres = rng.normal(size=(n, 3)) * 3
    elif layout == "clusters":
        centres = (
            rng.normal(size=(6, 3))[rng.integers(0, 6, n)] * 10 + rng.normal(size=(n, 3)) * 0.1
        )
    elif layout == "duplicates":
        centres = np.repeat(rng.normal(size=(n // 5, 3)) * 3, 5, axis=0)
    else:  # cameras side by side, every other one turned round: the angle term decides
        centres = np.stack([np.arange(n) * 0.01, np.zeros(n), np.full(n, 2.0)], axis=1)
    targets = centres + rng.normal(size=(n, 3))
    if layout == "facing_away":
        targets = centres + np.where(np.arange(n)[:, None] % 2, 1.0, -1.0) * np.array([0, 1.0, 0])
    cams = np.stack([look_at(c, t) for c, t in zip(centres, targets, strict=True)])
    for k in (1, 8, 40):
        np.testing.assert_array_equal(
            view_neighbours(cams, k, chunk=64), _brute_neighbours(cams, k)
        )


def test_planning_memory_does_not_grow_with_the_square_of_the_views():
    import tracemalloc

    from priorbake.geometry.cameras import look_at

    n = 3000
    angle = np.linspace(0, 8 * np.pi, n)
    centres = np.stack([np.cos(angle) * (1 + angle), np.sin(angle) * (1 + angle), angle * 0.1], 1)
    cams = np.stack([look_at(c, (0.0, 0.0, 0.0)) for c in centres])
    tracemalloc.start()
    batches = plan_windows(cams, 32, 4)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert sorted(i for b in batches for i in b.write) == list(range(n))
    # The former V x V planning held four (V, V) 8-byte matrices (over 280 MB here).
    assert peak < 30 * 2**20, f"planning {n} views traced {peak / 2**20:.0f} MB"
