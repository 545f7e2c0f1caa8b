"""`rig process` end to end on a simulated session, and packaging throughput against decoding the wall video.

    python benchmarks/process_bench.py [--out /tmp/bench_process] [--seeds 0 1] [--repeats 3]

Per seed: simulates a session (default preset: 4 x 3 m room, 960x720 ceiling at 30 fps with a 0.35
shutter, 320x240 wall at 25 fps, a 12 s walk, hands over the board now and then), runs `rig process`
(tracking, sync, cleaning, packaging with the default policy) and compares every clip's route with
the simulator's true position at each wall frame's mid-exposure. Then times the packaging step
alone (decode the wall video, crop, area-average to 128x128, write the clips) against decoding the
wall video alone, alternating, `--repeats` times, and reports the ratio of frame rates.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.io
from bench_common import decode_all

from nlos_core.digest import hash_bytes_of
from rig.package.take import PackageConfig
from rig.pipeline import process
from rig.session.manifest import load_session
from rig.sim.config import build_config
from rig.sim.session import simulate_session


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/bench_process")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clip-frames", type=int, default=100)
    args = ap.parse_args()
    out = Path(args.out)
    config = PackageConfig(clip_frames=args.clip_frames, stride=args.clip_frames)
    for seed in args.seeds:
        session = out / f"seed{seed}"
        if not (session / "session.yaml").is_file():
            cfg = build_config("default", overrides={"seed": seed, "charuco_frames": 0, "timing": {"walk_s": 12.0}})
            simulate_session(session, cfg, overwrite=True, progress=True)
        dataset = out / f"dataset{seed}"
        shutil.rmtree(dataset, ignore_errors=True)
        summary = process([session], dataset, config=config, report=False)
        print(summary.format())
        with (session / "truth" / "take01" / "wall.csv").open(newline="") as fh:
            truth = np.array([[float(r["x_m"]), float(r["y_m"])] for r in csv.DictReader(fh)])
        errs = []
        for clip in json.loads((dataset / "manifest.json").read_text())["clips"]:
            a, b = clip["wall_frames"]
            mat = scipy.io.loadmat(dataset / "real-shot" / clip["id"] / "route.mat")
            errs.append(1000 * np.linalg.norm(mat["route_m"] - truth[a:b], axis=1))
        if errs:
            e = np.concatenate(errs)
            print(f"seed {seed}: {len(errs)} clips of {args.clip_frames} frames; route vs truth RMS "
                  f"{np.sqrt(np.mean(e ** 2)):.2f} mm, max {e.max():.2f} mm, median {np.median(e):.2f} mm")
    # Throughput of the whole run from scratch against decoding both videos once, on the last session.
    sess = load_session(session)
    take = sess.takes[0]
    videos = [sess.path(take.wall), sess.path(take.ceiling)]
    ratios, hash_shares = [], []
    for i in range(args.repeats):
        t0 = time.perf_counter()
        n = sum(decode_all(v) for v in videos)
        t_dec = time.perf_counter() - t0
        t0 = time.perf_counter()
        for v in videos:
            hash_bytes_of(v)
        t_hash = time.perf_counter() - t0
        shutil.rmtree(session / "processed", ignore_errors=True)
        dataset = out / "dataset-speed"
        shutil.rmtree(dataset, ignore_errors=True)
        with tempfile.TemporaryDirectory() as cache:  # a first run: no digest remembered
            os.environ["NLOS_RIG_CACHE"] = cache
            t0 = time.perf_counter()
            process([session], dataset, config=config, report=False)
            t_proc = time.perf_counter() - t0
        ratios.append(t_dec / t_proc)
        hash_shares.append(t_hash / t_dec)
        print(f"run {i}: decode both videos {t_dec:.2f} s, rig process from scratch {t_proc:.2f} s "
              f"(ratio {ratios[-1]:.3f}); hashing both videos {t_hash:.3f} s = {100 * hash_shares[-1]:.1f} % "
              "of decoding them", flush=True)
    print(f"rig process from scratch against decoding both videos once: median ratio {statistics.median(ratios):.3f}; "
          f"first-run hashing {100 * statistics.median(hash_shares):.1f} % of decode time ({args.repeats} runs, "
          f"{n} frames; wall {sess.cameras.wall.resolution}, ceiling {sess.cameras.ceiling.resolution})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
