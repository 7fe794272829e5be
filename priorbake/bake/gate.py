"""Who has the cores: the model's forward pass, or the bake loop's helper threads.

On the CPU, onnxruntime runs a pass on every core, and a helper thread
(decoding, post-processing, writing) that takes a core in the middle of it
stalls the pass twice over: the preempted pool thread's share waits, and the
other pool threads spin at the next barrier. Measured in a bake on 2 cores,
the model's own time grew 10-14 % with the helpers overlapping it at nice +10
(bench/bench_bake.py), about three times the helpers' own CPU. So while a
CPU model runs, the helpers wait; between passes they run side by side (a
decode, a post-process and a store thread), each in sections of one view,
and the next pass waits only for the sections already begun. With the model
on a GPU the helpers overlap it as before: the cores are theirs.

``PRIORBAKE_HELPERS=overlap`` (or ``wait``) overrides the choice, for comparisons.

OpenCV's own worker pool is off while a bake runs (:func:`opencv_in_callers`):
the bake's threads already keep the cores busy, and after every call
(a resize, a cast) the pool's workers spin for more work: 150,000
``sched_yield`` calls in four bakes of 24 views (2,500 without the pool), about
2 ms of CPU a view.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator

__all__ = ["HELPERS_MODES", "CoreGate", "helpers_wait", "opencv_in_callers"]

#: ``wait``: helpers wait while the model runs; ``overlap``: they run beside it.
HELPERS_MODES = ("wait", "overlap")


def helpers_wait(model_on_cpu: bool) -> bool:
    """Whether the helpers should wait for the model's passes (``PRIORBAKE_HELPERS`` wins)."""
    mode = os.environ.get("PRIORBAKE_HELPERS", "").strip().lower()
    if mode in HELPERS_MODES:
        return mode == "wait"
    return model_on_cpu


@contextlib.contextmanager
def opencv_in_callers() -> Iterator[None]:
    """Run OpenCV's functions in the calling thread only, then restore its thread count.

    The setting is OpenCV's, for the whole process (``cv2.setNumThreads``).
    """
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


class CoreGate:
    """A readers-writer gate with the model as the writer, which goes first.

    ``with gate.model():`` waits until no helper section is running, then
    keeps new ones out until the pass is done; ``with gate.helper():`` waits
    while a pass runs or waits to run. Disabled, both return at once.

    A helper section must not wait on anything the model's thread produces
    (a queue it fills): the model's thread may itself be waiting for that
    section to end.
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._cond = threading.Condition()
        self._model = False  # a pass runs or waits to run
        self._helpers = 0

    @contextlib.contextmanager
    def model(self) -> Iterator[None]:
        if not self.enabled:
            yield
            return
        with self._cond:
            self._model = True
            try:
                self._cond.wait_for(lambda: self._helpers == 0)
            except BaseException:  # an interrupt while waiting: let the helpers go on
                self._model = False
                self._cond.notify_all()
                raise
        try:
            yield
        finally:
            with self._cond:
                self._model = False
                self._cond.notify_all()

    @contextlib.contextmanager
    def helper(self) -> Iterator[None]:
        if not self.enabled:
            yield
            return
        with self._cond:
            self._cond.wait_for(lambda: not self._model)
            self._helpers += 1
        try:
            yield
        finally:
            with self._cond:
                self._helpers -= 1
                self._cond.notify_all()
