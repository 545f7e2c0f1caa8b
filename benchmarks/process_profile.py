"""Where `rig process` spends its time on one take from scratch: CPU seconds per part, per thread.

    python benchmarks/process_profile.py SESSION [--repeats 3] [--packaging]

Runs `rig process SESSION` from scratch (its work folder removed, no digest remembered) with timers round its
parts (wrapping the functions where the pipeline looks them up; nothing else changes), and prints, per part,
the CPU time its threads spent in it (``time.thread_time``: not inflated by other jobs' load the way wall-clock
time is), exclusive of the parts nested in it, and its share; then decoding both videos alone for comparison.
The decode rows are ``cap.read()`` in the decode threads (FFmpeg decodes in threads of its own, which no row
sees: the CPU of decoding alone is printed for that); "rest" rows are a pass's own work outside the rows
named (queues, the frames file's writes and hash, the signal rows' stacking). Medians over ``--repeats`` runs.
With ``--packaging`` it times what process_bench.py calls packaging instead (every stage computed once first,
then each run with the tracking and sync cached and the wall pass not) against decoding the wall alone.
"""

from __future__ import annotations

import argparse
import collections
import functools
import importlib
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench_common import decode_all

from rig.package.take import PackageConfig
from rig.session.manifest import load_session

_local = threading.local()
_totals: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])  # part -> [wall s, cpu s]
_lock = threading.Lock()


def _timed(label: str, f: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(f)
    def run(*args: Any, **kwargs: Any) -> Any:
        stack = getattr(_local, "stack", None)
        if stack is None:
            stack = _local.stack = []
        stack.append([0.0, 0.0])  # time spent in nested timed parts
        w0, c0 = time.perf_counter(), time.thread_time()
        try:
            return f(*args, **kwargs)
        finally:
            w, c = time.perf_counter() - w0, time.thread_time() - c0
            inner = stack.pop()
            with _lock:
                _totals[label][0] += w - inner[0]
                _totals[label][1] += c - inner[1]
            if stack:
                stack[-1][0] += w
                stack[-1][1] += c
    return run


def _patch(module: str, attr: str, label: str) -> None:
    owner: Any = importlib.import_module(module)
    *path, name = attr.split(".")
    for p in path:
        owner = getattr(owner, p)
    setattr(owner, name, _timed(label, getattr(owner, name)))


class _TimedCapture:
    def __init__(self, cap: Any, label: str) -> None:
        self._cap, self._read = cap, _timed(label, cap.read)

    def read(self) -> Any:
        return self._read()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._cap, name)


def _gc_timer(phase: str, info: dict[str, Any]) -> None:
    """Time the garbage collector's passes as a part of their own (subtracted from the part they interrupt)."""
    if phase == "start":
        _local.gc = (time.perf_counter(), time.thread_time())
        return
    w0, c0 = getattr(_local, "gc", (time.perf_counter(), time.thread_time()))
    w, c = time.perf_counter() - w0, time.thread_time() - c0
    with _lock:
        _totals[f"garbage collection (generation {info['generation']})"][0] += w
        _totals[f"garbage collection (generation {info['generation']})"][1] += c
    stack = getattr(_local, "stack", None)
    if stack:
        stack[-1][0] += w
        stack[-1][1] += c


def install() -> None:
    import gc

    import rig.media.video as video

    gc.callbacks.append(_gc_timer)

    real_open = video.open_video
    video.open_video = lambda path: _TimedCapture(  # type: ignore[assignment,return-value]
        real_open(path), f"decode {Path(path).stem} (decode thread)")
    for module, attr, label in [
        ("rig.groundtruth.track", "BoardTracker.measure", "ceiling: tracking (detect, edges, pose)"),
        ("rig.groundtruth.track", "write_outputs", "ceiling: track CSV and HDF5"),
        ("rig.groundtruth.plot", "plot_track", "ceiling: track plot (and importing matplotlib)"),
        ("rig.pipeline.stages", "run_track", "ceiling pass: rest"),
        ("rig.sync.signals", "SignalReducer.add", "pulse signals: per-frame crops (both passes)"),
        ("rig.pipeline.stages", "wall_transform", "wall: crop and area average (setup)"),
        ("rig.pipeline.stages", "reduce_video", "wall pass: rest (frames file write and hash, queue)"),
        ("rig.pipeline.stages", "stream_data", "sync: pulse-region signals"),
        ("rig.pipeline.stages", "sync_signals", "sync: pulses and clock fit"),
        ("rig.sync.plot", "plot_sync", "sync: plot"),
        ("rig.pipeline.stages", "write_sync_outputs", "sync: JSON"),
        ("rig.pipeline.staging", "package_take", "package: clean and route"),
        ("rig.pipeline.staging", "_label_budgets", "package: error budgets"),
        ("rig.package.take", "TakeResult.clip", "package: clip frames read and rounded"),
        ("rig.package.take", "write_clip", "package: clip files (npy, mat) written and checksummed"),
        ("rig.pipeline.process", "write_manifest", "package: manifest writes"),
        ("rig.pipeline.staging", "write_manifest", "package: manifest writes"),
        ("rig.pipeline.stages", "write_record", "provenance records (output digests)"),
        ("rig.pipeline.stages", "why_stale", "provenance checks of cached stages"),
        ("rig.pipeline.stages", "source_digest", "code digests"),
        ("rig.pipeline.staging", "source_digest", "code digests"),
        ("rig.pipeline.process", "session_takes", "sessions and takes loaded"),
        ("rig.pipeline.process", "write_card", "dataset card"),
        ("rig.pipeline.process", "small_dataset_warnings", "dataset warnings"),
        ("rig.pipeline.process", "kept_prefix", "kept takes checked"),
        ("nlos_core.provenance", "file_digest", "digest cache (SQLite)"),
        ("nlos_core.digest", "hash_bytes_of", "hashing files (sha256)"),
        ("rig.package.dataset", "hash_bytes_of", "hashing files (sha256)"),
    ]:
        _patch(module, attr, label)
    import rig.pipeline.stages as stages

    frames_transform = stages.wall_transform

    def wall_transform(*args: Any, **kwargs: Any) -> Any:  # time each frame's transform, not only its setup
        return _timed("wall: crop and area average (per frame)", frames_transform(*args, **kwargs))

    stages.wall_transform = wall_transform


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clip-frames", type=int, default=100)
    ap.add_argument("--packaging", action="store_true",
                    help="time packaging instead: the take's tracking and sync cached, its wall pass not")
    args = ap.parse_args()
    install()
    from rig.pipeline import process

    config = PackageConfig(clip_frames=args.clip_frames, stride=args.clip_frames)
    sess = load_session(args.session)
    take = sess.takes[0]
    runs: list[dict[str, list[float]]] = []
    walls, decodes, cpus, decode_cpus = [], [], [], []
    cache = tempfile.mkdtemp(prefix="profile-digests-")
    if args.packaging:  # every stage computed once, the videos' digests remembered
        os.environ["NLOS_RIG_CACHE"] = cache
        with tempfile.TemporaryDirectory() as out:
            process([args.session], Path(out) / "ds", config=config, report=False)
    videos = [sess.path(take.wall)] if args.packaging else [sess.path(take.wall), sess.path(take.ceiling)]
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for v in videos:
            decode_all(v)
        decodes.append(time.perf_counter() - t0)
        decode_cpus.append(time.process_time() - c0)
        if args.packaging:
            for name in ("wall_frames.npy", "wall_signal.npy", "wall.provenance.json"):
                (args.session / "processed" / take.name / name).unlink(missing_ok=True)
        else:
            shutil.rmtree(args.session / "processed", ignore_errors=True)
            shutil.rmtree(cache, ignore_errors=True)  # a first run: no digest remembered
        _totals.clear()
        with tempfile.TemporaryDirectory() as out:
            os.environ["NLOS_RIG_CACHE"] = cache
            c0, t0 = time.process_time(), time.perf_counter()
            process([args.session], Path(out) / "ds", config=config, report=False)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        runs.append({k: list(v) for k, v in _totals.items()})
    shutil.rmtree(cache, ignore_errors=True)
    labels = sorted({k for r in runs for k in r}, key=lambda k: -statistics.median(r.get(k, [0, 0])[1] for r in runs))
    cpu = statistics.median(cpus)
    print("| part | CPU s | share of CPU | wall s in it (threads overlap) |\n|---|---|---|---|")
    named = 0.0
    for k in labels:
        c = statistics.median(r.get(k, [0, 0])[1] for r in runs)
        w = statistics.median(r.get(k, [0, 0])[0] for r in runs)
        named += c
        print(f"| {k} | {c:.2f} | {100 * c / cpu:.1f} % | {w:.2f} |")
    print(f"| not in a timed part: FFmpeg's own decoder threads (most of decoding), imports, session loading | "
          f"{cpu - named:.2f} | {100 * (cpu - named) / cpu:.1f} % | |")
    what, baseline = ("packaging", "the wall") if args.packaging else ("from scratch", "both videos")
    print(f"\nrig process {what}: {statistics.median(walls):.2f} s wall, {cpu:.2f} s CPU (median of "
          f"{args.repeats}); decoding {baseline} alone: {statistics.median(decodes):.2f} s wall, "
          f"{statistics.median(decode_cpus):.2f} s CPU; load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
