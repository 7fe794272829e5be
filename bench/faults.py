"""Fault harness: kills, races, injected crashes, chunk damage and bad inputs, on real runs.

Every run is a real `python -m priorbake run` process on a COLMAP scene
written by tests/support/scenes.py, with ONNX models from tests/support:

1. kills: SIGKILL at a random instant of a bake (plane sweep, a Depth-Anything-
   contract model, a VGGT-contract model with --max-frames 4 --context 2), then
   a rerun; every array and every attribute except timestamps must equal an
   uninterrupted run's.
2. pairs: two runs started at the same instant on one store: exactly one writes,
   the other exits 2 with the lock line.
3. steps: a crash injected at every file commit (each os.rename / os.replace) of
   store and prior creation and of a --force rebake (in-process, the library's
   bake): the rerun completes to the uninterrupted result, and an interrupted
   --force leaves the old prior readable (old or new, never neither).
4. damage: kinds of chunk damage, each found by `inspect --validate` and by the
   reader naming the view (or the camera array), and repaired by a rerun.
5. inputs: bad inputs and faults: exit code, one line, no traceback, nothing
   written lost, no temporary file left.

    make faults                      # or: python bench/faults.py --kills 20 --pairs 40
    python bench/faults.py --kills 3 --pairs 4 --only kills,pairs

It prints one table (markdown) of passed / run per check.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout

import numpy as np  # noqa: E402
import zarr  # noqa: E402

from tests.support.crashes import Killed, killed_at  # noqa: E402
from tests.support.onnx_builders import conv_standin  # noqa: E402
from tests.support.processes import cli_process, instant  # noqa: E402
from tests.support.scenes import write_colmap_scene  # noqa: E402
from tests.support.vggt_builders import DepthFn, vggt_model  # noqa: E402

TIMESTAMPS = {"created", "updated"}
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
RESULTS: list[tuple[str, int, int, str]] = []


def record(check: str, passed: int, total: int, note: str = "") -> None:
    RESULTS.append((check, passed, total, note))
    print(f"  {check}: {passed}/{total} {note}", flush=True)


def priorbake(args, cwd, **kwargs) -> subprocess.Popen:
    for var in ("PRIORBAKE_DATA", "PRIORBAKE_CACHE", "PRIORBAKE_MODELS"):
        ENV.pop(var, None)
    return subprocess.Popen(
        [sys.executable, "-m", "priorbake", *map(str, args)],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        # A harness started in the background (nohup, `&`) inherits SIGINT ignored, and
        # Python then keeps it ignored: give each run the default, as a terminal does.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        **kwargs,
    )


def finish(proc, timeout=900) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def _strip(attrs):
    if isinstance(attrs, dict):
        return {k: _strip(v) for k, v in attrs.items() if k not in TIMESTAMPS}
    return attrs


def snapshot(store: Path) -> dict:
    """Every array's bytes and every attribute except timestamps, read with zarr itself."""
    out = {}

    def walk(group, prefix):
        out[(prefix, "attrs")] = _strip(dict(group.attrs))
        for name, array in group.arrays():
            data = np.asarray(array[...])
            out[(f"{prefix}/{name}", "data")] = (
                data.tolist() if data.dtype.kind in "TUO" else data.tobytes()
            )
        for name, sub in group.groups():
            walk(sub, f"{prefix}/{name}")

    walk(zarr.open_group(str(store), mode="r", use_consolidated=False), "")
    return out


def leftovers(root: Path) -> list[Path]:
    return [
        p for p in root.rglob("*") if p.name.endswith((".tmp", ".partial")) or p.name == ".staging"
    ]


# -- setups ------------------------------------------------------------------


def setups(work: Path) -> dict[str, list]:
    """name -> `priorbake run` arguments (after --scene), on scenes under work/data."""
    write_colmap_scene(work / "data" / "dtu" / "s", n_views=12, size=(128, 96), n_points=200)
    conv_standin(work / "da.onnx", width=16, layers=3)
    vggt_model(
        work / "vggt.onnx",
        depth=DepthFn(fn="linear", scale=2.0, offset=1.0, pass_mean=0.2),
        work_layers=2,
    )
    common = ["--scene", "dtu/s", "--data-root", "data"]
    return {
        "planesweep": ["--model", "planesweep", *common, "--num-planes", "24"],
        "depth-anything contract": ["--model", "depth-anything-v2", *common, "--weights", "da.onnx"],
        "vggt contract (--max-frames 4 --context 2)": [
            "--model", "vggt", *common, "--weights", "vggt.onnx", "--max-frames", "4", "--context", "2",
        ],
    }  # fmt: skip


# -- 1. kills -------------------------------------------------------------------


def kills(work: Path, n: int, seed: int) -> None:
    rng = random.Random(seed)
    for label, args in setups(work).items():
        ref_dir = work / "ref"
        shutil.rmtree(ref_dir, ignore_errors=True)
        t = time.monotonic()
        proc = priorbake(["run", *args, "--cache-dir", ref_dir], work)
        created = None
        while proc.poll() is None:  # when the store appears: kills are drawn from there on
            if created is None and (ref_dir / "dtu" / "s.zarr" / "zarr.json").exists():
                created = time.monotonic() - t
            time.sleep(0.01)
        code, _, err = finish(proc)
        wall = time.monotonic() - t
        created = wall if created is None else created
        assert code == 0, err
        reference = snapshot(ref_dir / "dtu" / "s.zarr")
        ok, wrote = 0, 0
        for k in range(n):
            cache = work / f"kill{k}"
            shutil.rmtree(cache, ignore_errors=True)
            proc = priorbake(["run", *args, "--cache-dir", cache], work)
            # Half the kills at a random instant of the whole run, half at a random instant
            # of the bake proper (after the store appears): a loaded machine's start-up time
            # varies more than a small scene's bake lasts.
            if k % 2 == 0:
                time.sleep(rng.uniform(0.0, wall))
            else:
                while not (cache / "dtu" / "s.zarr" / "zarr.json").exists() and proc.poll() is None:
                    time.sleep(0.005)
                time.sleep(rng.uniform(0.0, wall - created))
            proc.send_signal(signal.SIGKILL)
            proc.communicate()
            store = cache / "dtu" / "s.zarr"
            wrote += int((store / "zarr.json").exists())
            code, _, err = finish(priorbake(["run", *args, "--cache-dir", cache], work))
            same = code == 0 and snapshot(store) == reference and not leftovers(cache)
            ok += int(same)
            if not same:
                print(f"    kill {k} differs (rerun exit {code}): {err.strip()[-300:]}")
            shutil.rmtree(cache, ignore_errors=True)
        record(
            f"SIGKILL at a random instant, rerun equals uninterrupted: {label}",
            ok,
            n,
            f"(uninterrupted run {wall:.1f} s, its store created at {created:.1f} s; "
            f"{wrote} of the kills after the store existed)",
        )


# -- 2. simultaneous pairs -----------------------------------------------------------


def pairs(work: Path, n: int, batch: int = 4) -> None:
    write_colmap_scene(work / "data" / "dtu" / "p", n_views=8, size=(160, 120), n_points=60)
    conv_standin(work / "slow.onnx", width=32, layers=4)
    args = ["run", "--model", "depth-anything-v2", "--scene", "dtu/p", "--data-root", "data"]
    args += ["--weights", "slow.onnx"]
    ok = 0
    for start in range(0, n, batch):
        at = instant(3.0 + batch)
        running = []
        for k in range(start, min(n, start + batch)):
            cache = work / f"pair{k}"
            shutil.rmtree(cache, ignore_errors=True)
            running.append(
                (cache, [cli_process([*args, "--cache-dir", cache], work, at) for _ in range(2)])
            )
        for cache, pair in running:
            results = [(p.wait(timeout=600), *p.communicate()) for p in pair]
            codes = sorted(r[0] for r in results)
            loser = [r for r in results if r[0] == 2]
            good = codes == [0, 2] and loser[0][2].strip().splitlines()[-1].startswith(
                f"Error: {cache}/dtu/p.zarr: locked by a running priorbake (pid "
            )
            ok += int(good)
            if not good:
                print(f"    pair {cache.name}: exit codes {codes}")
            shutil.rmtree(cache, ignore_errors=True)
    record(
        "two runs started at the same instant: one writes, the other exits 2 with the lock line",
        ok,
        n,
    )


# -- 3. a crash at every step ---------------------------------------------------------


def steps(work: Path) -> None:
    from priorbake.bake.pipeline import bake
    from priorbake.models.registry import load_model
    from priorbake.scene import load_scene

    write_colmap_scene(work / "data" / "dtu" / "k", n_views=4, size=(48, 36), n_points=100)
    conv_standin(work / "a.onnx", width=8, layers=1)
    conv_standin(work / "b.onnx", width=8, layers=2)
    scene = load_scene("dtu/k", work / "data")

    def run(store, weights, force=False):
        bake(scene, load_model("depth-anything-v2", weights=work / weights), store, force=force)

    ref = work / "steps-ref.zarr"
    with killed_at(None) as calls:
        run(ref, "a.onnx")
    n_create = calls[0]
    before = snapshot(ref)
    ok = 0
    for k in range(1, n_create + 1):
        store = work / f"steps{k}.zarr"
        with contextlib.suppress(Killed), killed_at(k):
            run(store, "a.onnx")
        run(store, "a.onnx")
        ok += int(snapshot(store) == before and not leftovers(store))
        shutil.rmtree(store)
    record("a crash at every step of store and prior creation, then a rerun", ok, n_create)

    with killed_at(None) as calls:
        run(ref, "b.onnx", force=True)
    n_force = calls[0]
    after = snapshot(ref)
    readable = completed = 0
    for k in range(1, n_force + 1):
        store = work / f"force{k}.zarr"
        run(store, "a.onnx")
        with contextlib.suppress(Killed), killed_at(k):
            run(store, "b.onnx", force=True)
        readable += int(snapshot(store) in (before, after))
        run(store, "b.onnx", force=True)
        completed += int(snapshot(store) == after and not leftovers(store))
        shutil.rmtree(store)
    record(
        "a crash at every step of --force: the old prior or the new, readable", readable, n_force
    )
    record("a crash at every step of --force: the rerun completes the rebake", completed, n_force)


# -- 4. chunk damage ----------------------------------------------------------------------


def _garble(f: Path) -> None:
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 8] = bytes(b ^ 0xA5 for b in data[mid : mid + 8])
    f.write_bytes(bytes(data))


def _flip_crc(f: Path) -> None:
    data = bytearray(f.read_bytes())
    data[-1] ^= 0x01
    f.write_bytes(bytes(data))


DAMAGE = {
    "64 garbled bytes in a depth chunk": ("depth/c/2/0/0", _garble),
    "depth chunk truncated to half": ("depth/c/2/0/0", lambda f: f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])),
    "depth chunk deleted": ("depth/c/2/0/0", lambda f: f.unlink()),
    "depth chunk emptied": ("depth/c/2/0/0", lambda f: f.write_bytes(b"")),
    "one byte appended to a depth_model chunk": ("depth_model/c/1/0/0", lambda f: f.write_bytes(f.read_bytes() + b"\0")),
    "normal chunk deleted": ("normal/c/3/0/0/0", lambda f: f.unlink()),
    "normal chunk garbled": ("normal/c/3/0/0/0", _garble),
    "alignment chunk deleted": ("alignment/c/0/0", lambda f: f.unlink()),
    "checksum bit flipped (alignment)": ("alignment/c/0/0", _flip_crc),
    "done flag chunk garbled": ("done/c/1", _flip_crc),
    "state/method chunk garbled": ("state/method/c/2", _flip_crc),
    "cameras/K chunk deleted": ("../../cameras/K/c/0/0/0", lambda f: f.unlink()),
    "cameras/cam_from_world garbled": ("../../cameras/cam_from_world/c/0/0/0", _garble),
}  # fmt: skip


def damage(work: Path) -> None:
    write_colmap_scene(work / "data" / "dtu" / "d", n_views=4, size=(48, 36), n_points=100)
    conv_standin(work / "d.onnx", width=8, layers=1)
    args = ["run", "--model", "depth-anything-v2", "--scene", "dtu/d", "--data-root", "data"]
    args += ["--weights", "d.onnx", "--cache-dir", "dmg"]
    store = work / "dmg" / "dtu" / "d.zarr"
    assert finish(priorbake(args, work))[0] == 0
    reference = snapshot(store)
    pristine = work / "dmg-pristine"
    shutil.copytree(work / "dmg", pristine)
    names = sorted(p.name for p in (work / "data" / "dtu" / "d" / "images").iterdir())
    found = read = repaired = 0
    for kind, (where, hurt) in DAMAGE.items():
        shutil.rmtree(work / "dmg")
        shutil.copytree(pristine, work / "dmg")
        target = (store / "priors" / "depth-anything-v2" / where).resolve()
        hurt(target)
        camera = "cameras" in where
        if camera:  # the array, shared by every view
            named = "cameras/" + where.split("cameras/")[1].split("/c/")[0]
        else:
            named = names[int(where.split("/c/")[1].split("/")[0])]
        code, out, err = finish(priorbake(["inspect", store, "--validate"], work))
        text = out + err
        found += int(code != 0 and named in text and "Traceback" not in text)
        probe = (
            "import sys, priorbake\n"
            "from priorbake.errors import InputError\n"
            "try:\n"
            "    c = priorbake.open_cache(sys.argv[1]); p = c.prior('depth-anything-v2')\n"
            "    [(v.depth, v.depth_model, v.normal, v.alignment) for v in p]; p.state('method')\n"
            "    print('done flags', p.done.tolist())\n"
            "except InputError as e: print('ERROR', e)\n"
        )
        reader = subprocess.run(
            [sys.executable, "-c", probe, str(store)], capture_output=True, text=True, env=ENV
        )
        said = reader.stdout + reader.stderr
        if kind.startswith("done flag"):  # a damaged flag is no record: the view is not done
            good = "done flags [True, False, True, True]" in said
        else:
            good = "Traceback" not in said and said.startswith("ERROR") and named in said
        read += int(good)
        if not good:
            print(f"    {kind}: reader said {said.strip()[-300:]}")
        code, _, err = finish(priorbake(args, work))
        repaired += int(code == 0 and snapshot(store) == reference)
        if code != 0 or snapshot(store) != reference:
            print(f"    {kind}: rerun exit {code} {err.strip()[-200:]}")
    n = len(DAMAGE)
    record(f"chunk damage found by inspect --validate, naming the view ({n} kinds)", found, n)
    record(
        "chunk damage: the reader raises one error naming it (a damaged done flag: not done)",
        read,
        n,
    )
    record("chunk damage repaired by a rerun (equals the undamaged store)", repaired, n)


# -- 5. bad inputs and faults ----------------------------------------------------------------


def _mount(target: Path, options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    return (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)], capture_output=True
        ).returncode
        == 0
    )


def inputs(work: Path) -> None:
    from priorbake import open_cache

    scene = work / "data" / "dtu" / "b"
    info = write_colmap_scene(scene, n_views=6, size=(96, 72), n_points=150)
    conv_standin(work / "b.onnx", width=16, layers=2)
    base = [
        "run",
        "--model",
        "depth-anything-v2",
        "--scene",
        "dtu/b",
        "--data-root",
        "data",
        "--weights",
        "b.onnx",
    ]
    rows = []

    def check(label, args, expect, *, before=None, pre=None, signal_after=None, done_at_least=None,
              signal_at=None):  # fmt: skip
        proc = priorbake(args, work)
        if signal_after is not None:
            time.sleep(signal_after[1])
            proc.send_signal(signal_after[0])
        if signal_at is not None:  # (signal, store, views): once that many views are done
            sig, store, n = signal_at
            while proc.poll() is None:
                try:
                    if int(open_cache(store).prior("depth-anything-v2").done.sum()) >= n:
                        break
                except Exception:
                    pass
                time.sleep(0.005)
            proc.send_signal(sig)
        code, out, err = finish(proc)
        line = (out + err).strip().splitlines()[-1] if (out + err).strip() else ""
        good = code == expect and line.startswith("Error: ") and "Traceback" not in out + err
        good = good and "Aborted" not in err and "stack trace" not in err.lower()
        if done_at_least is not None:
            store, n = done_at_least
            try:
                good = good and int(open_cache(store).prior("depth-anything-v2").done.sum()) >= n
            except Exception:
                good = good and n == 0
        rows.append((label, good, code, line))

    # Full disk: a tmpfs smaller than the store.
    full = work / "full"
    if _mount(full, "size=160k"):
        check("full disk (160 KiB tmpfs)", [*base, "--cache-dir", full], 2)
        rows[-1] = (*rows[-1][:1], rows[-1][1] and not leftovers(full), *rows[-1][2:])
        subprocess.run(["umount", str(full)])
    # Read-only cache folder: a tmpfs mounted read-only.
    ro = work / "ro"
    if _mount(ro, "ro,size=1m"):
        check("read-only cache folder", [*base, "--cache-dir", ro], 2)
        subprocess.run(["umount", str(ro)])
    # Signals.
    check(
        "SIGTERM in the first second",
        [*base, "--cache-dir", "sig1"],
        143,
        signal_after=(signal.SIGTERM, 0.4),
    )
    check(
        "SIGINT in the first second",
        [*base, "--cache-dir", "sig2"],
        130,
        signal_after=(signal.SIGINT, 0.4),
    )
    # Mid-bake: once 2 of the 6 views are done (a fraction of a timed run's wall
    # landed after the last view once bakes got faster).
    check(
        "SIGTERM mid-bake",
        [*base, "--cache-dir", "sig3"],
        143,
        signal_at=(signal.SIGTERM, work / "sig3" / "dtu" / "b.zarr", 2),
    )
    check(
        "SIGINT mid-bake",
        [*base, "--cache-dir", "sig4"],
        130,
        signal_at=(signal.SIGINT, work / "sig4" / "dtu" / "b.zarr", 2),
    )
    # SIGTERM around the end, the last instants in the interpreter's teardown: the
    # command's own exit code (0) or 143 with the line, never "killed by SIGTERM".
    t = time.monotonic()
    finish(priorbake([*base, "--cache-dir", "timing"], work))
    wall = time.monotonic() - t
    ends = []
    for k in range(12):
        proc = priorbake([*base, "--cache-dir", f"end{k}"], work)
        time.sleep((0.7 + 0.4 * k / 11) * wall)
        proc.send_signal(signal.SIGTERM)
        code, out, err = finish(proc)
        line = (out + err).strip().splitlines()[-1] if (out + err).strip() else ""
        ends.append(code == 0 or (code == 143 and line.startswith("Error: terminated")))
    codes = f"{sum(ends)} of {len(ends)} ended with exit 0 or 143 and the line"
    rows.append(("SIGTERM at 12 instants around the end of a run", all(ends), 0, codes))
    # Bad images: a garbled JPEG and a truncated PNG in the middle of the scene.
    import cv2

    images = info.image_dir
    keep = {n: (images / n).read_bytes() for n in info.names}
    ok, enc = cv2.imencode(".jpg", cv2.imread(str(images / info.names[2])))
    data = bytearray(enc.tobytes())
    mid = (data.find(b"\xff\xda") + len(data)) // 2
    data[mid : mid + 64] = np.random.default_rng(1).integers(0, 256, 64, np.uint8).tobytes()
    (images / info.names[2]).write_bytes(bytes(data))
    (images / info.names[4]).write_bytes(keep[info.names[4]][:200])
    check("garbled JPEG + truncated PNG mid-scene: those views fail", [*base, "--cache-dir", "img"], 1,
          done_at_least=(work / "img" / "dtu" / "b.zarr", 4))  # fmt: skip
    for n, b in keep.items():
        (images / n).write_bytes(b)
    check("--scale 1e-4", [*base, "--cache-dir", "tiny", "--scale", "1e-4"], 2)
    rows[-1] = (*rows[-1][:1], rows[-1][1] and not (work / "tiny").exists(), *rows[-1][2:])
    # A refused --scale change keeps the store as it was.
    assert finish(priorbake([*base, "--cache-dir", "scale"], work))[0] == 0
    meta = {p: p.read_bytes() for p in (work / "scale").rglob("zarr.json")}
    check("a changed --scale, refused", [*base, "--cache-dir", "scale", "--scale", "0.5"], 2)
    rows[-1] = (
        *rows[-1][:1],
        rows[-1][1] and meta == {p: p.read_bytes() for p in (work / "scale").rglob("zarr.json")},
        *rows[-1][2:],
    )
    # A reader polling a store while it is created: one line, never a raw KeyError.
    proc = priorbake([*base, "--cache-dir", "poll"], work)
    raw = 0
    store = work / "poll" / "dtu" / "b.zarr"
    from priorbake.errors import PriorbakeError

    polls = 0
    while proc.poll() is None:
        polls += 1
        try:
            prior = open_cache(store).prior("depth-anything-v2")
            [prior[i].depth for i in np.flatnonzero(prior.done)]
        except PriorbakeError:
            pass  # one clear line ("no cache there", "being created", ...)
        except Exception as exc:
            raw += 1
            print(f"    reader: {type(exc).__name__}: {exc}")
    proc.communicate()
    rows.append(
        (
            "a reader polling while the store is created",
            raw == 0,
            0,
            f"{raw} raw errors in {polls} opens",
        )
    )
    for label, good, code, line in rows:
        record(f"bad input / fault: {label}", int(good), 1, f"exit {code}: {line[:110]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20, help="SIGKILLs per model")
    parser.add_argument("--pairs", type=int, default=40, help="simultaneous pairs")
    parser.add_argument("--only", default="kills,pairs,steps,damage,inputs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    only = set(args.only.split(","))
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="priorbake-faults-") as tmp:
        for name, fn in (
            ("kills", lambda w: kills(w, args.kills, args.seed)),
            ("pairs", lambda w: pairs(w, args.pairs)),
            ("steps", steps),
            ("damage", damage),
            ("inputs", inputs),
        ):
            if name in only:
                work = Path(tmp) / name
                work.mkdir()
                print(f"== {name}", flush=True)
                fn(work)
    print("\n| check | passed | note |\n|---|---|---|")
    for check, passed, total, note in RESULTS:
        print(f"| {check} | {passed}/{total} | {note} |")
    print(f"\n{time.monotonic() - started:.0f} s on {os.cpu_count()} cores")
    if any(p != t for _, p, t, _ in RESULTS):
        sys.exit(1)


if __name__ == "__main__":
    main()
