"""Throughput of the raw ``.rawv`` container at 1920x1080: writing (with and without the periodic fsync) and reading.

Run: ``python benchmarks/raw_write.py [--frames 100] [--repeats 5] [--size 1920x1080] [--dir DIR]``.

Each repeat writes ``--frames`` noisy BGR frames with :class:`rig.media.rawvideo.RawVideoWriter` as fast as it
goes, once with the default ``fsync_every_s=1.0`` and once with the periodic fsync off (one fsync at
close), then reads them back with :class:`rig.media.rawvideo.RawVideoReader` (``read()``, a copy per frame).
The three are alternated within each repeat so they share the machine's state; medians are reported with
the ratio to the real-time rate of the wall camera (``--fps``, default 25). Last, a paced run writes at
that rate for ``--paced-s`` seconds and reports how long single ``write()`` calls took (median, 99th
percentile, worst): the worst one includes an fsync, and the recorder's queue must absorb it.
The files are deleted afterwards.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from rig.media.rawvideo import RawVideoReader, RawVideoWriter


def write_fps(path: Path, frames: list[np.ndarray], fps: float, fsync_every_s: float) -> float:
    """Write every frame of ``frames`` (cycling) as fast as possible -> frames per second, close included."""
    t0 = time.perf_counter()
    with RawVideoWriter(path, fps, (frames[0].shape[1], frames[0].shape[0]), fsync_every_s=fsync_every_s) as w:
        for f in frames:
            w.write(f)
    return len(frames) / (time.perf_counter() - t0)


def read_fps(path: Path) -> float:
    t0 = time.perf_counter()
    reader = RawVideoReader(path)
    n = 0
    while reader.read()[0]:
        n += 1
    reader.release()
    return n / (time.perf_counter() - t0)


def paced_latencies_ms(path: Path, pool: list[np.ndarray], fps: float, seconds: float) -> np.ndarray:
    """Write at ``fps`` for ``seconds`` -> (N,) ms each write() call took."""
    n = round(seconds * fps)
    out = np.empty(n)
    with RawVideoWriter(path, fps, (pool[0].shape[1], pool[0].shape[0])) as w:
        t0 = time.perf_counter()
        for i in range(n):
            time.sleep(max(0.0, t0 + i / fps - time.perf_counter()))
            t = time.perf_counter()
            w.write(pool[i % len(pool)])
            out[i] = (time.perf_counter() - t) * 1000.0
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="frames per write run (default 100)")
    parser.add_argument("--repeats", type=int, default=5, help="runs of each kind (default 5)")
    parser.add_argument("--size", default="1920x1080", help="WIDTHxHEIGHT (default 1920x1080)")
    parser.add_argument("--fps", type=float, default=25.0, help="real-time rate to compare with (default 25)")
    parser.add_argument("--paced-s", type=float, default=4.0, help="seconds of paced writing (default 4)")
    parser.add_argument("--dir", type=Path, help="folder to write in (default: a temporary folder)")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    rng = np.random.default_rng(0)
    pool = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(4)]
    frames = [pool[i % len(pool)] for i in range(args.frames)]
    mb_per_s = width * height * 3 * args.fps / 1e6
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        path = Path(tmp) / "bench.rawv"
        results: dict[str, list[float]] = {"write, fsync every 1 s": [], "write, fsync at close only": [],
                                           "read (a copy per frame)": []}
        for r in range(args.repeats):
            results["write, fsync every 1 s"].append(write_fps(path, frames, args.fps, 1.0))
            results["write, fsync at close only"].append(write_fps(path, frames, args.fps, float("inf")))
            results["read (a copy per frame)"].append(read_fps(path))
            path.unlink()
            print(f"repeat {r + 1}/{args.repeats}: " + ", ".join(f"{k} {v[-1]:.0f} fps" for k, v in results.items()),
                  flush=True)
        lat = paced_latencies_ms(path, pool, args.fps, args.paced_s)
        path.unlink()
    print(f"\n{width}x{height} BGR, {args.frames} frames per run, {args.repeats} runs "
          f"(real time at {args.fps:g} fps = {mb_per_s:.0f} MB/s)\n")
    print("| | frames/s (median) | MB/s | ratio to real time |")
    print("|---|---|---|---|")
    for name, values in results.items():
        med = statistics.median(values)
        print(f"| {name} | {med:.0f} | {med * width * height * 3 / 1e6:.0f} | {med / args.fps:.1f} |")
    print(f"\npaced at {args.fps:g} fps for {args.paced_s:g} s: write() took {np.median(lat):.1f} ms median, "
          f"{np.percentile(lat, 99):.1f} ms 99th percentile, {lat.max():.1f} ms worst "
          f"(frame period {1000 / args.fps:.0f} ms)")


if __name__ == "__main__":
    main()
