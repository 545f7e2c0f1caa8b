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

from bench_common import decode_all, ensure_1080p_session

from rig.pipeline import sync_session
from rig.session.manifest import load_session


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", default="/tmp/bench_track/seed0")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    session = ensure_1080p_session(Path(args.session))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "s"
        shutil.copytree(session, work, ignore=shutil.ignore_patterns("processed"))
        sess = load_session(work)
        take = sess.takes[0]
        videos = [sess.path(take.wall), sess.path(take.ceiling)]
        ratios, decode_s, sync_s = [], [], []
        for i in range(args.repeats):
            t0 = time.perf_counter()
            n = sum(decode_all(v) for v in videos)
            decode_s.append(time.perf_counter() - t0)
            shutil.rmtree(work / "processed", ignore_errors=True)  # every run from scratch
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
