"""`rig process` end to end on a simulated session, and its throughput against decoding the videos alone.

    python benchmarks/process_bench.py [--out /tmp/bench_process] [--seeds 0 1] [--repeats 5] [--speed-only]
    python benchmarks/process_bench.py --seeds 1 --speed-only --walk-s 48     # a longer take (folder seed1-walk48)

Per seed: simulates a session (default preset: 4 x 3 m room, 960x720 ceiling at 30 fps with a 0.35
shutter, 320x240 wall at 25 fps, a 12 s walk or ``--walk-s``, hands over the board now and then), runs `rig process`
(tracking, sync, cleaning, packaging with the default policy) and compares every clip's route with
the simulator's true position at each wall frame's mid-exposure (`--speed-only` skips this).

Then, on the last session, `--repeats` times, each pair measured side by side:

- **packaging**: decoding the wall video alone (cv2.VideoCapture, every frame; the mean of a decode just before
  and one just after, as the machine's speed drifts) against `rig process` of
  the take with its tracking and sync cached and the wall pass not (the wall decoded once for its pulse
  signal and the clip frames, the sync found current, the clips cut, written and checksummed, the
  manifest written): the ratio of the two times (target 0.9). As in a run of many takes (or a Dask worker's),
  the process has packaged a take of the session before; the same is also timed with what the process remembers
  from one take to the next forgotten (parsed YAML, the calibration map, video headers: a session's first take);
- **whole run**: decoding both videos one after the other against `rig process` from scratch (nothing
  cached, no digest remembered): the ratio (target 0.8), and hashing both videos against decoding them.

Ratios are medians of the per-run ratios.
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
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy.io
from bench_common import decode_all, forget_process_memory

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
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--clip-frames", type=int, default=100)
    ap.add_argument("--speed-only", action="store_true", help="skip the route accuracy (sessions still simulated)")
    ap.add_argument("--walk-s", type=float, default=12.0, help="the walk's length (default 12 s)")
    args = ap.parse_args()
    out = Path(args.out)
    config = PackageConfig(clip_frames=args.clip_frames, stride=args.clip_frames)
    for seed in args.seeds:
        session = out / (f"seed{seed}" if args.walk_s == 12.0 else f"seed{seed}-walk{args.walk_s:g}")
        if not (session / "session.yaml").is_file():
            cfg = build_config("default", overrides={"seed": seed, "charuco_frames": 0,
                                                     "timing": {"walk_s": args.walk_s}})
            simulate_session(session, cfg, overwrite=True, progress=True)
        if args.speed_only:
            continue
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
    sess = load_session(session)
    take = sess.takes[0]
    wall, ceiling = sess.path(take.wall), sess.path(take.ceiling)
    speed_dataset = out / "dataset-speed"
    cache = Path(tempfile.mkdtemp(prefix="bench-digests-"))
    os.environ["NLOS_RIG_CACHE"] = str(cache)
    shutil.rmtree(speed_dataset, ignore_errors=True)
    process([session], speed_dataset, config=config, report=False)  # every stage cached, the videos' digests known
    pack_ratios, cold_ratios, ratios, hash_shares = [], [], [], []
    for i in range(args.repeats):
        t_wall = _timed(lambda: decode_all(wall))
        os.environ["NLOS_RIG_CACHE"] = str(cache)
        _forget_wall_pass(session, take.name, speed_dataset)  # not timed: removing files is not packaging
        t_pack = _timed(lambda: _package_again(session, speed_dataset, config))
        t_wall_between = _timed(lambda: decode_all(wall))
        # Each packaging run against the decodes just before and after it: this machine's speed drifts by up to
        # 20 % from minute to minute, and the mean of the two brackets the run in time.
        pack_ratios.append((t_wall + t_wall_between) / 2 / t_pack)
        _forget_wall_pass(session, take.name, speed_dataset)
        forget_process_memory()  # not timed: a session's first take in a process, all parsed and found afresh
        t_cold = _timed(lambda: _package_again(session, speed_dataset, config))
        t_wall_after = _timed(lambda: decode_all(wall))
        cold_ratios.append((t_wall_between + t_wall_after) / 2 / t_cold)
        t_dec = _timed(lambda: decode_all(wall) + decode_all(ceiling))
        t_hash = _timed(lambda: [hash_bytes_of(v) for v in (wall, ceiling)])
        shutil.rmtree(session / "processed", ignore_errors=True)
        shutil.rmtree(speed_dataset, ignore_errors=True)
        with tempfile.TemporaryDirectory() as fresh:  # a first run: no digest remembered
            os.environ["NLOS_RIG_CACHE"] = fresh
            t_proc = _timed(lambda: process([session], speed_dataset, config=config, report=False))
        ratios.append(t_dec / t_proc)
        hash_shares.append(t_hash / t_dec)
        cpu_wall, cpu_pack, _, _, _, cpu_dec, _, cpu_proc = _CPU_S[-8:]
        print(f"run {i}: decode the wall {t_wall:.2f} / {t_wall_between:.2f} / {t_wall_after:.2f} s, packaging "
              f"{t_pack:.2f} s between the first two (ratio {pack_ratios[-1]:.3f}), a session's first take in the "
              f"process {t_cold:.2f} s between the last two ({cold_ratios[-1]:.3f}); "
              f"decode both videos {t_dec:.2f} s, rig process from scratch {t_proc:.2f} s (ratio {ratios[-1]:.3f}); "
              f"hashing both videos {t_hash:.3f} s = {100 * hash_shares[-1]:.1f} % of decoding them; CPU s: "
              f"decode wall {cpu_wall:.2f}, packaging {cpu_pack:.2f}, decode both {cpu_dec:.2f}, process "
              f"{cpu_proc:.2f}; load average {os.getloadavg()[0]:.1f}", flush=True)
    shutil.rmtree(cache, ignore_errors=True)
    runs = ", ".join(f"{r:.3f}" for r in pack_ratios)
    print(f"packaging (wall pass and packaging, tracking and sync cached) against decoding the wall alone: median "
          f"ratio {statistics.median(pack_ratios):.3f} (runs {runs}; target 0.9)")
    runs = ", ".join(f"{r:.3f}" for r in cold_ratios)
    print(f"the same for a session's first take in a process (what it parsed and found before forgotten): median "
          f"ratio {statistics.median(cold_ratios):.3f} (runs {runs})")
    runs = ", ".join(f"{r:.3f}" for r in ratios)
    print(f"rig process from scratch against decoding both videos one after the other: median ratio "
          f"{statistics.median(ratios):.3f} (runs {runs}; target 0.8)")
    print(f"first-run hashing {100 * statistics.median(hash_shares):.1f} % of decode time ({args.repeats} runs; "
          f"wall {sess.cameras.wall.resolution}, ceiling {sess.cameras.ceiling.resolution}; load average "
          f"{os.getloadavg()[0]:.1f} at the end)")
    return 0


_CPU_S: list[float] = []  # the CPU seconds (all threads) of each _timed call: load inflates wall time, not these


def _timed(work: Callable[[], object]) -> float:
    t0, c0 = time.perf_counter(), time.process_time()
    work()
    _CPU_S.append(time.process_time() - c0)
    return time.perf_counter() - t0


def _forget_wall_pass(session: Path, take: str, dataset: Path) -> None:
    """Remove a take's wall pass results and the dataset, so that the next run packages from the wall pass on."""
    folder = session / "processed" / take
    for name in ("wall_frames.npy", "wall_signal.npy", "wall.provenance.json"):
        (folder / name).unlink(missing_ok=True)
    shutil.rmtree(dataset, ignore_errors=True)


def _package_again(session: Path, dataset: Path, config: PackageConfig) -> None:
    """`rig process` of a take whose tracking and sync are cached but not its wall pass, into a new dataset."""
    summary = process([session], dataset, config=config, report=False)
    notes = "; ".join(n for o in summary.outcomes for n in o.notes)
    if "ceiling" in notes or "sync" in notes:  # the packaging time must not include tracking or sync
        raise SystemExit(f"packaging run recomputed more than the wall pass: {notes}")


if __name__ == "__main__":
    sys.exit(main())
