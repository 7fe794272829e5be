"""Whole-process timing shared by the benchmarks: a measured command against its floor.

Each pair runs the floor and the measured command as separate processes, one
after the other (the order swapped every pair, so that neither always runs
second on a warm cache), and reports the median of the per-pair ratios: on a
shared, noisy machine the pairs see the same load, the absolute times do not.
CPU time is the child's user + system time from ``os.wait4``.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass

__all__ = [
    "FLOOR_SCRIPT",
    "Timed",
    "alternate",
    "env_with",
    "floor_command",
    "json_line",
    "run_timed",
]

#: The floor of a bake: open the same ONNX file with onnxruntime's defaults
#: and run it once per forward pass on inputs of the same shapes. Nothing of
#: priorbake is imported. A session that does not get the first provider asked
#: for (CUDA where onnxruntime cannot use it) is an error, not a CPU floor.
FLOOR_SCRIPT = r"""
import json, sys, time
import numpy as np
import onnxruntime as ort
path, name, shapes = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
outputs, threads, providers = json.loads(sys.argv[4]), int(sys.argv[5]), json.loads(sys.argv[6])
options = ort.SessionOptions()
options.log_severity_level = 3
if threads:
    options.intra_op_num_threads = threads
session = ort.InferenceSession(path, sess_options=options, providers=providers)
if session.get_providers()[0] != providers[0]:
    sys.exit(f"floor: asked for {providers[0]}, got {session.get_providers()}")
rng = np.random.default_rng(0)
inside = 0.0
for shape in shapes:
    x = rng.random(shape, dtype=np.float32)
    t0 = time.perf_counter()
    session.run(outputs, {name: x})
    inside += time.perf_counter() - t0
print(json.dumps({"runs": len(shapes), "session_run_s": inside}))
"""


@dataclass
class Timed:
    wall_s: float
    cpu_s: float
    stdout: str


def run_timed(cmd: list[str], env: dict | None = None, cwd: str | None = None) -> Timed:
    """Run ``cmd`` to completion; wall and CPU seconds of that process (and its children)."""
    started = time.perf_counter()
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd
    )
    # communicate() reaps the child before we can wait4 it; read the pipes first.
    out = proc.stdout.read()
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - started
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])}... exited {proc.returncode}:\n{out}\n{err}")
    return Timed(wall, usage.ru_utime + usage.ru_stime, out)


def floor_command(
    model: str,
    input_name: str,
    shapes: list[list[int]],
    outputs: list[str] | None = None,
    threads: int = 0,
    providers: list[str] | None = None,
) -> list[str]:
    """The floor script's command: ``shapes`` one input shape per run; ``outputs``
    the outputs asked for (None: all); ``threads`` intra-op threads (0: onnxruntime's
    default); ``providers`` the execution providers, best first (None: the CPU's)."""
    providers = providers or ["CPUExecutionProvider"]
    args = [str(model), input_name, json.dumps(shapes), json.dumps(outputs), str(threads)]
    args.append(json.dumps(providers))
    return [sys.executable, "-c", FLOOR_SCRIPT, *args]


def alternate(pairs: int, measured, floor, before=None) -> dict:
    """Run ``floor()`` and ``measured()`` (each returning a :class:`Timed`) ``pairs`` times.

    ``measured`` may be a dict of name -> callable: each round then runs the
    floor and every measured command once, in a rotating order. ``before()``
    runs before every measured command (e.g. to delete the cache). Returns, per
    measured command (the key None for a single callable), the lists of both
    and the medians of the wall and CPU ratios to the floor of the same round.
    """
    named = measured if isinstance(measured, dict) else {None: measured}
    runs: dict = {name: [] for name in named}
    floors = []
    order = ["floor", *named]
    for k in range(pairs):
        for which in order[k % len(order) :] + order[: k % len(order)]:
            if which == "floor":
                floors.append(floor())
            else:
                if before is not None:
                    before()
                runs[which].append(named[which]())
    out = {}
    for name, ms in runs.items():
        wall = [m.wall_s / f.wall_s for m, f in zip(ms, floors, strict=True)]
        cpu = [m.cpu_s / f.cpu_s for m, f in zip(ms, floors, strict=True)]
        out[name] = {
            "measured": ms,
            "floor": floors,
            "wall_ratios": wall,
            "cpu_ratios": cpu,
            "wall_ratio": statistics.median(wall),
            "cpu_ratio": statistics.median(cpu),
        }
    return out if isinstance(measured, dict) else out[None]


def json_line(text: str) -> dict:
    """The last line of ``text`` that parses as a JSON object."""
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise ValueError(f"no JSON line in:\n{text}")


def env_with(root: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("COLUMNS", "200")
    return env
