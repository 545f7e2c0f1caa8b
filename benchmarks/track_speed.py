"""Speed of `rig track` against decoding alone (cv2.VideoCapture reading every frame), as a ratio.

    python benchmarks/track_speed.py [--session /tmp/bench_track/seed0] [--repeats 3]

Uses a session written by benchmarks/track_accuracy.py (simulated 1920x1080 FFV1 ceiling video), or
simulates one. Decoding alone and the whole `rig track` (decode, detect, refine, pose, write the CSV
and HDF5; no plot) alternate, `--repeats` times each; the ratio of their median frame rates is what
counts, since both run on the same noisy machine in the same minute.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench_common import decode_all, ensure_1080p_session

from rig.groundtruth.track import run_track


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", default="/tmp/bench_track/seed0")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    session = ensure_1080p_session(Path(args.session))
    video = next(p for p in (session / "raw" / "take01").iterdir() if p.stem == "ceiling" and p.suffix != ".csv")
    cal = session / "calibration"
    decode_fps, track_fps = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            t0 = time.perf_counter()
            n = decode_all(video)
            decode_fps.append(n / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            summary = run_track(video, cal / "ceiling_camera_info.yaml", cal / "room.yaml", cal / "head_board.yaml",
                                Path(tmp) / f"t{i}.csv", plot=False)
            track_fps.append(summary.frames / (time.perf_counter() - t0))
            print(f"run {i}: decode {decode_fps[-1]:.1f} frames/s, rig track {track_fps[-1]:.1f} frames/s, "
                  f"ratio {track_fps[-1] / decode_fps[-1]:.3f} "
                  f"({summary.roi_frames}/{summary.frames} frames found in the window; by rule {summary.by_rule})",
                  flush=True)
    d, t = statistics.median(decode_fps), statistics.median(track_fps)
    per_run = statistics.median(tf / df for tf, df in zip(track_fps, decode_fps, strict=True))
    print(f"{video.name} {n} frames: decode {d:.1f} frames/s, rig track {t:.1f} frames/s; ratio of medians "
          f"{t / d:.3f}, median of per-run ratios {per_run:.3f} ({args.repeats} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
