"""`rig process` on a Dask LocalCluster against `--jobs`, and what one take costs a worker, stage by stage.

    python benchmarks/cluster_bench.py [--out /tmp/bench_cluster] [--sessions 4] [--walk-s 4] [--repeats 1]
    python benchmarks/cluster_bench.py --full-size [--walk-s 12] --no-throughput    # the sizing from a 1080p take

Simulates ``--sessions`` one-take sessions (default preset: 960x720 ceiling at 30 fps, 320x240 wall at 25 fps;
a walk of ``--walk-s`` seconds), then, in one run and in turns (``--repeats`` rounds, medians), processes all of
them from nothing (no cached stage results, a new dataset) with ``--jobs 1``, ``--jobs 2``, ``--local-workers 1``
and ``--local-workers 2``, and reports takes per minute (the cluster's start and stop included: what a user waits).

Then, in a fresh process per take (its peak memory is one worker's), times each stage of one take alone: the
ceiling pass (decode + tracking), the wall pass (decode + area average), sync, packaging (clean, cut and write the
clips, checksums), and the bytes each stage reads and writes.

``--full-size`` times a take of the size a lab records instead (a 1920x1080 FFV1 ceiling at 30 fps and a
1920x1080 RAW ``.rawv`` wall at 25 fps, simulated once into ``OUT/full-size``: about 2.8 GB for a 12 s walk), and
`rig process` of it from scratch (both passes side by side, as a worker runs a take), and scales both by duration
to 1,000 two-minute takes on 1, 4 and 16 workers: the sizing table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from nlos_core.config import to_plain
from rig.package.take import PackageConfig
from rig.pipeline import process
from rig.sim.config import build_config
from rig.sim.session import simulate_session

CONFIGS = (("--jobs 1", {"jobs": 1}), ("--jobs 2", {"jobs": 2}), ("--local-workers 1", {"local_workers": 1}),
           ("--local-workers 2", {"local_workers": 2}))
REAL_TAKE_S = 120.0


def _fresh_copy(session: Path, dst: Path) -> Path:
    """A copy of ``session`` without its results; its files are hard links (the writers replace, never edit)."""
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(session, dst, ignore=shutil.ignore_patterns("processed"), copy_function=os.link)
    return dst


def throughput(sessions: list[Path], out: Path, repeats: int) -> dict[str, list[float]]:
    """Takes per minute of each configuration, ``repeats`` rounds taken in turns."""
    config = PackageConfig(clip_frames=50)
    rates: dict[str, list[float]] = {name: [] for name, _ in CONFIGS}
    for _ in range(repeats):
        for name, kwargs in CONFIGS:
            copies = [_fresh_copy(s, out / "run" / s.name) for s in sessions]
            dataset = out / "run" / "dataset"
            shutil.rmtree(dataset, ignore_errors=True)
            start = time.perf_counter()
            summary = process(copies, dataset, config=config, report=False, **kwargs)  # type: ignore[arg-type]
            took_s = time.perf_counter() - start
            assert not summary.failed, summary.format()
            rates[name].append(60.0 * len(sessions) / took_s)
            print(f"{name:18s} {took_s:6.1f} s  {rates[name][-1]:5.2f} takes/min", flush=True)
    return rates


def _stages_of_one_take(session: Path) -> dict[str, Any]:
    """In this (fresh) process: each stage of the session's first take alone -> seconds, bytes, peak RSS."""
    from rig.groundtruth.track import TrackConfig
    from rig.pipeline.staging import stage_package
    from rig.pipeline.takes import prepare_take, session_takes

    ref = session_takes(session)[0]
    config = PackageConfig(clip_frames=50)
    out: dict[str, Any] = {}
    for stage in ("ceiling", "wall", "sync"):
        start, cpu = time.perf_counter(), time.process_time()
        o = prepare_take(ref, track_config=TrackConfig(), size_px=config.size_px, stages=(stage,), plot=False)
        out[f"{stage}_s"] = time.perf_counter() - start
        out[f"{stage}_cpu_s"] = time.process_time() - cpu  # all threads: what the stage costs a loaded core
        assert o.status == "ok", o.reason
    staging = session.parent / f"{session.name}-staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    start, cpu = time.perf_counter(), time.process_time()
    staged = stage_package(ref, staging, config, report=False)
    out["package_s"] = time.perf_counter() - start
    out["package_cpu_s"] = time.process_time() - cpu
    take = ref.session.takes[0]
    out["read_ceiling_bytes"] = ref.session.path(take.ceiling).stat().st_size
    out["read_wall_bytes"] = ref.session.path(take.wall).stat().st_size
    out["results_bytes"] = sum(p.stat().st_size for p in ref.paths.folder.rglob("*") if p.is_file())
    out["clips_bytes"] = sum(sum(e["bytes"].values()) for e in staged.entries)
    out["wall_frames"] = int(staged.summary["wall_frames"])
    shutil.rmtree(staging, ignore_errors=True)
    out["peak_rss_mb"] = _peak_rss_mb()
    return out


def _peak_rss_mb() -> float:
    """This process's peak resident size, MB: Linux's VmHWM of its own memory (``ru_maxrss`` carries over the peak
    of the process it was started from: Python starts children with vfork, and exec keeps that peak, so a child
    of a run that had just simulated the 1080p take read 888 MB where it used 672-710), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("VmHWM:")) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _whole_take(session: Path) -> dict[str, Any]:
    """In this (fresh) process: `rig process` of the session from scratch -> seconds, CPU seconds, peak RSS."""
    dataset = session.parent / f"{session.name}-dataset"
    shutil.rmtree(dataset, ignore_errors=True)
    start, cpu = time.perf_counter(), time.process_time()
    summary = process([session], dataset, config=PackageConfig(clip_frames=50), report=False)
    out = {"whole_s": time.perf_counter() - start, "whole_cpu_s": time.process_time() - cpu,
           "whole_peak_rss_mb": _peak_rss_mb()}
    assert not summary.failed, summary.format()
    shutil.rmtree(dataset, ignore_errors=True)
    return out


def stage_costs(session: Path, out: Path, repeats: int, whole: bool = False) -> list[dict[str, Any]]:
    runs = []
    for _ in range(repeats):
        run: dict[str, Any] = {}
        for mode in ("--stages-of", "--whole-of") if whole else ("--stages-of",):
            copy = _fresh_copy(session, out / "stages" / session.name)
            done = subprocess.run([sys.executable, __file__, mode, str(copy)], capture_output=True, text=True,
                                  check=True)
            run.update(json.loads(done.stdout.strip().splitlines()[-1]))
        runs.append(run)
    return runs


def sizing(costs: dict[str, float], sim: dict[str, Any]) -> list[str]:
    """Markdown rows: the measured take's cost by stage, and a 2-minute take's (scaled by duration, and by pixels
    and frame rate where the measured take's cameras are not 1080p30 / 1080p25)."""
    wall_fps, ceil_fps = sim["wall"]["fps"], sim["ceiling"]["fps"]
    wall_px = sim["wall"]["width_px"] * sim["wall"]["height_px"]
    ceil_px = sim["ceiling"]["width_px"] * sim["ceiling"]["height_px"]
    frames = costs["wall_frames"]
    t = REAL_TAKE_S / (frames / wall_fps)  # duration
    scale = {"ceiling_s": t * 1920 * 1080 / ceil_px * 30 / ceil_fps,
             "wall_s": t * 1920 * 1080 / wall_px * 25 / wall_fps, "sync_s": t, "package_s": t}
    real = {k: costs[k[:-2] + "_cpu_s"] * f for k, f in scale.items()}  # CPU seconds
    total = sum(real.values())
    size = f"{sim['wall']['width_px']}x{sim['wall']['height_px']} {sim['wall']['codec']} wall"
    rows = [f"| stage | measured take ({frames:.0f} wall frames, {size}): wall-clock / CPU | a 2-minute 1080p take, "
            "CPU |", "|---|---|---|"]
    rows += [f"| {k[:-2]} | {costs[k]:.2f} s / {costs[k[:-2] + '_cpu_s']:.2f} s | {real[k]:.0f} s |" for k in scale]
    measured = sum(costs[k] for k in scale), sum(costs[k[:-2] + "_cpu_s"] for k in scale)
    rows += [f"| **stages one by one** | {measured[0]:.2f} s / {measured[1]:.2f} s | **{total:.0f} s "
             f"({total / 60:.1f} min)** |", ""]
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/bench_cluster")
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--walk-s", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-throughput", action="store_true", help="only the per-stage costs and the sizing table")
    ap.add_argument("--full-size", action="store_true",
                    help="time the stages of a 1080p30 FFV1 ceiling and 1080p25 RAW wall take (simulated once)")
    ap.add_argument("--stages-of", help=argparse.SUPPRESS)  # the per-stage timing, in its own process
    ap.add_argument("--whole-of", help=argparse.SUPPRESS)  # `rig process` from scratch, in its own process
    args = ap.parse_args()
    if args.stages_of:
        print(json.dumps(_stages_of_one_take(Path(args.stages_of))))
        return 0
    if args.whole_of:
        print(json.dumps(_whole_take(Path(args.whole_of))))
        return 0
    out = Path(args.out)
    if args.full_size:
        return full_size(out, args.walk_s, max(args.repeats, 1))
    sessions = []
    for k in range(args.sessions):
        session = out / "sessions" / f"s{k}"
        if not (session / "session.yaml").is_file():
            cfg = build_config("default", overrides={"seed": k, "charuco_frames": 0, "name": f"s{k}",
                                                     "timing": {"walk_s": args.walk_s}})
            simulate_session(session, cfg, overwrite=True, progress=False)
        sessions.append(session)
    print(f"load average before: {os.getloadavg()}", flush=True)
    rates = {} if args.no_throughput else throughput(sessions, out, args.repeats)
    runs = stage_costs(sessions[0], out, max(args.repeats, 1))
    costs = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(f"load average after: {os.getloadavg()}")
    print("\n| configuration | takes/min (median) | runs |\n|---|---|---|")
    for name, values in rates.items():
        print(f"| `{name}` | {statistics.median(values):.2f} | {', '.join(f'{v:.2f}' for v in values)} |")
    print(f"\nper stage (median of {len(runs)}): " + json.dumps({k: round(v, 3) for k, v in costs.items()}))
    print("\nThe sizing table comes from a take of the real size: python benchmarks/cluster_bench.py --full-size "
          "--no-throughput (scaling this small take by pixels overestimates a RAW wall; benchmarks/README.md)")
    return 0


def worker_sizing(costs: dict[str, float], sim: dict[str, Any]) -> list[str]:
    """Markdown rows from `rig process` of a full-size take: 1,000 two-minute takes on workers that each run one
    take at a time (its two passes side by side: about two cores), scaled from the measured take by duration."""
    take_s = costs["wall_frames"] / sim["wall"]["fps"]
    t = REAL_TAKE_S / take_s
    per_take_s, cores = costs["whole_s"] * t, costs["whole_cpu_s"] / costs["whole_s"]
    read_mb = (costs["read_ceiling_bytes"] + costs["read_wall_bytes"]) * t / 1e6
    mean_mb_s = read_mb / per_take_s
    peak_mb_s = costs["read_wall_bytes"] / 1e6 / costs["wall_s"]  # the wall pass alone, reading as fast as it goes
    rows = [f"`rig process` of the {take_s:.1f} s take from scratch: {costs['whole_s']:.1f} s, "
            f"{costs['whole_cpu_s']:.1f} CPU s ({cores:.2f} cores busy), peak RSS {costs['whole_peak_rss_mb']:.0f} MB; "
            f"a 2-minute take: {per_take_s / 60:.1f} min on one worker, {read_mb / 1000:.1f} GB read "
            f"(mean {mean_mb_s:.0f} MB/s, up to {peak_mb_s:.0f} MB/s while its wall pass runs)", "",
            f"| workers (one take at a time, ~{cores:.1f} cores each) | 1,000 two-minute takes | mean read, all "
            "workers |", "|---|---|---|"]
    for n in (1, 4, 16):
        hours = 1000 * per_take_s / n / 3600
        rows.append(f"| {n} | {hours:.0f} h ({hours / 24:.1f} days) | {mean_mb_s * n / 1000:.2f} GB/s |")
    return rows


FULL_SIZE = {"ceiling": {"width_px": 1920, "height_px": 1080},
             "wall": {"width_px": 1920, "height_px": 1080, "codec": "RAW"}}


def full_size(out: Path, walk_s: float, repeats: int) -> int:
    """The stages of one 1080p take (simulated once), `rig process` of it from scratch, and the sizing table."""
    session = out / "full-size"
    cfg = build_config("default", overrides={"seed": 0, "charuco_frames": 0, "name": "full-size",
                                             "timing": {"walk_s": walk_s}, **FULL_SIZE})
    if not (session / "session.yaml").is_file():
        print(f"simulating {session} (1080p ceiling and RAW wall, a {walk_s:g} s walk) ...", flush=True)
        simulate_session(session, cfg, overwrite=True, progress=True)
    print(f"load average before: {os.getloadavg()}", flush=True)
    runs = stage_costs(session, out, repeats, whole=True)
    costs = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(f"load average after: {os.getloadavg()}")
    print(f"\nper stage (median of {len(runs)}): " + json.dumps({k: round(v, 3) for k, v in costs.items()}))
    print("\n".join(sizing(costs, to_plain(cfg))))
    print("\n".join(worker_sizing(costs, to_plain(cfg))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
