"""Speed of `rig sync` against decoding both videos alone (one after the other), as a ratio in one run.

    python benchmarks/sync_speed.py [--session /tmp/bench_track/seed0] [--repeats 3]

Uses a session written by benchmarks/track_accuracy.py (1920x1080 FFV1 ceiling, 320x240 wall), or
simulates one. Alternates: decoding both videos with cv2.VideoCapture, and `rig sync SESSION` (both
decoded in parallel threads, the pulse regions reduced per frame, pulses fitted, JSON written; no plot).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2

from rig.session import load_session
from rig.sim.config import build_config
from rig.sim.session import simulate_session
from rig.sync_run import sync_session


def decode(path: Path) -> int:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", default="/tmp/bench_track/seed0")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    session = Path(args.session)
    if not (session / "session.yaml").is_file():
        cfg = build_config("default", overrides={"seed": 0, "charuco_frames": 0, "timing": {"walk_s": 12.0},
                                                 "ceiling": {"width_px": 1920, "height_px": 1080}})
        simulate_session(session, cfg, overwrite=True, progress=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "s"
        shutil.copytree(session, work, ignore=shutil.ignore_patterns("processed"))
        sess = load_session(work)
        take = sess.takes[0]
        videos = [sess.path(take.wall), sess.path(take.ceiling)]
        ratios, decode_s, sync_s = [], [], []
        for i in range(args.repeats):
            t0 = time.perf_counter()
            n = sum(decode(v) for v in videos)
            decode_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            sync_session(work, plot=False)
            sync_s.append(time.perf_counter() - t0)
            ratios.append(decode_s[-1] / sync_s[-1])
            print(f"run {i}: decode both {decode_s[-1]:.2f} s, rig sync {sync_s[-1]:.2f} s, ratio {ratios[-1]:.3f}",
                  flush=True)
    print(f"{n} frames in two videos: decode {statistics.median(decode_s):.2f} s, rig sync "
          f"{statistics.median(sync_s):.2f} s; speed ratio (decode time / sync time) median "
          f"{statistics.median(ratios):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
