"""The core gate: helpers wait while a CPU model's pass runs (priorbake.bake.gate)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import priorbake.bake.pipeline as pipeline
from priorbake.bake.gate import CoreGate, helpers_wait
from priorbake.cache.prior_writer import PriorWriter
from priorbake.models.registry import load_model
from priorbake.scene import load_scene
from tests.support.onnx_builders import da2_model
from tests.support.scenes import write_colmap_scene


def _in_thread(fn) -> threading.Thread:
    thread = threading.Thread(target=fn, daemon=True)
    thread.start()
    return thread


def test_the_model_waits_for_a_helper_section_begun_and_keeps_new_ones_out():
    gate = CoreGate(True)
    events: list[str] = []
    inside, release = threading.Event(), threading.Event()

    def helper():
        with gate.helper():
            inside.set()
            release.wait(5)
            events.append("helper 1 ends")

    first = _in_thread(helper)
    assert inside.wait(5)

    def model():
        with gate.model():
            events.append("model runs")
            time.sleep(0.05)
            events.append("model ends")

    runner = _in_thread(model)
    deadline = time.monotonic() + 5
    while not gate._model and time.monotonic() < deadline:  # the pass asks for the cores
        time.sleep(0.001)
    time.sleep(0.05)
    assert events == []  # the pass waits for the section already begun
    second = _in_thread(lambda: (gate.helper().__enter__(), events.append("helper 2 enters")))
    release.set()
    for t in (first, runner, second):
        t.join(5)
    assert events == ["helper 1 ends", "model runs", "model ends", "helper 2 enters"]


def test_a_disabled_gate_never_waits():
    gate = CoreGate(False)
    with gate.model(), gate.helper(), gate.helper():
        pass


def test_an_interrupt_while_the_model_waits_lets_the_helpers_go_on():
    gate = CoreGate(True)
    entered = threading.Event()
    helper = gate.helper()
    helper.__enter__()  # a helper section holds the gate
    model = gate.model()

    def interrupt_wait(predicate, timeout=None):
        raise KeyboardInterrupt

    gate._cond.wait_for = interrupt_wait  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        model.__enter__()
    del gate._cond.wait_for
    helper.__exit__(None, None, None)
    t = _in_thread(lambda: (gate.helper().__enter__(), entered.set()))
    assert entered.wait(5), "a helper stayed shut out after the interrupted pass"
    t.join(5)


@pytest.mark.parametrize(
    "env, on_cpu, expected",
    [("", True, True), ("", False, False), ("overlap", True, False), ("WAIT", False, True)],
)
def test_helpers_wait_on_the_cpu_unless_told(monkeypatch, env, on_cpu, expected):
    monkeypatch.setenv("PRIORBAKE_HELPERS", env)
    assert helpers_wait(on_cpu) is expected


@pytest.mark.parametrize("mode, overlaps", [("wait", False), ("overlap", True)])
def test_no_helper_work_runs_during_a_cpu_pass(tmp_path, monkeypatch, mode, overlaps):
    """Decoding and writing are watched while a pass runs. Waiting, a pass sleeps 60 ms,
    long enough for the next view's decode and the last view's writes to run beside it
    if nothing stopped them; overlapping, a pass waits (up to 2 s) for one of them."""
    write_colmap_scene(tmp_path / "scene", n_views=6, size=(64, 48), image_mode="inverse_depth")
    weights = tmp_path / "da2.onnx"
    da2_model(weights, scale=2.0, offset=0.3)
    model = load_model("depth-anything-v2", weights=weights, device="cpu")
    assert model.runs_on_cpu
    monkeypatch.setenv("PRIORBAKE_HELPERS", mode)
    running, seen = threading.Event(), threading.Event()
    during: list[str] = []
    run, load, write_view = model.run, pipeline._load, PriorWriter.write_view

    def slow_run(*args, **kwargs):
        running.set()
        try:
            if overlaps:
                seen.wait(2)
            else:
                time.sleep(0.06)
            return run(*args, **kwargs)
        finally:
            running.clear()

    def watched(name, fn):
        def inner(*args, **kwargs):
            was = running.is_set()
            out = fn(*args, **kwargs)
            if was or running.is_set():
                during.append(name)
                seen.set()
            return out

        return inner

    monkeypatch.setattr(model, "run", slow_run)
    monkeypatch.setattr(pipeline, "_load", watched("decode", load))
    monkeypatch.setattr(PriorWriter, "write_view", watched("write", write_view))
    summary = pipeline.bake(load_scene(str(tmp_path / "scene")), model, tmp_path / "c.zarr")
    assert summary.written == 6 and summary.methods == {"sparse": 6}
    assert bool(during) is overlaps, during


def test_both_modes_write_the_same_store(tmp_path, monkeypatch):
    write_colmap_scene(tmp_path / "scene", n_views=5, size=(64, 48), image_mode="inverse_depth")
    weights = tmp_path / "da2.onnx"
    da2_model(weights, scale=2.0, offset=0.3)
    scene = load_scene(str(tmp_path / "scene"))
    priors = {}
    for mode in ("wait", "overlap"):
        monkeypatch.setenv("PRIORBAKE_HELPERS", mode)
        model = load_model("depth-anything-v2", weights=weights, device="cpu")
        pipeline.bake(scene, model, tmp_path / f"{mode}.zarr")
        from priorbake import open_cache

        priors[mode] = open_cache(tmp_path / f"{mode}.zarr").prior("depth-anything-v2")
    for i in range(5):
        a, b = priors["wait"][i], priors["overlap"][i]
        for key in ("depth", "depth_model", "normal"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


def test_opencv_runs_in_the_bake_threads_and_gets_its_pool_back(tmp_path, monkeypatch):
    """While a bake runs, OpenCV has no worker pool of its own (its workers spun for
    work after every resize); after it, also one that fails, the count is as before."""
    import cv2

    from priorbake.bake.gate import opencv_in_callers

    write_colmap_scene(tmp_path / "scene", n_views=3, size=(64, 48), image_mode="inverse_depth")
    weights = tmp_path / "da2.onnx"
    da2_model(weights, scale=2.0, offset=0.3)
    model = load_model("depth-anything-v2", weights=weights, device="cpu")
    seen: list[int] = []
    load = pipeline._load

    def counted(*args, **kwargs):
        seen.append(cv2.getNumThreads())
        return load(*args, **kwargs)

    monkeypatch.setattr(pipeline, "_load", counted)
    before = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        summary = pipeline.bake(load_scene(str(tmp_path / "scene")), model, tmp_path / "c.zarr")
        assert summary.written == 3 and seen == [1, 1, 1]
        assert cv2.getNumThreads() == 2
        with pytest.raises(RuntimeError, match="stop"), opencv_in_callers():
            assert cv2.getNumThreads() == 1
            raise RuntimeError("stop")
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)
