"""Accuracy of `rig sync` against the simulator's truth over a grid of rates, drifts, pulse lengths, shutters.

    python benchmarks/sync_accuracy.py [--out /tmp/bench_sync] [--quick]

Each grid point simulates one short take (default 4 x 3 m room; small images, 480x360 ceiling and
160x120 wall, so the grid runs in minutes), syncs it the way
`rig sync SESSION` does (the session's regions, shutters, pulse length and timestamps) and compares:
- onset error: |measured - true| pulse onset, video frames, per stream;
- mapping error: |mapped - true| ceiling frame of every wall frame's mid-exposure, over the whole take;
- for short shutters, whether the truth lies within the onset uncertainty the sync states;
- for pulses of unknown length (synced like `rig sync WALL CEILING --out S.json` with the session's
  shutters but no pulse length, with the session's regions or none): the measured length's error.
Drift is drawn up to 500 ppm per clock, start offsets up to 1.5 s.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rig.pipeline import sync_session
from rig.session.manifest import load_session
from rig.sim.config import build_config
from rig.sim.session import simulate_session
from rig.sync.fit import SyncError, sync_streams
from rig.sync.io import load_sync
from rig.sync.run import camera_source, write_sync_outputs


def sync_unknown_length(session: Path, roi: bool) -> None:
    """Sync take01 without a pulse length (and without regions unless ``roi``), into processed/take01/sync.json."""
    sess = load_session(session)
    take = sess.takes[0]
    srcs = []
    for spec, video, ts in ((sess.cameras.wall, take.wall, take.wall_timestamps),
                            (sess.cameras.ceiling, take.ceiling, take.ceiling_timestamps)):
        src = camera_source(spec, sess.path(video), sess.path(ts) if ts else None)
        srcs.append(src if roi else replace(src, roi_px=None))
    result = sync_streams(srcs[0], srcs[1], pulse_s=None)
    out = session / "processed" / "take01" / "sync.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_sync_outputs(result, out, plot=False)


def one(out: Path, seed: int, wall_fps: float, ceiling_fps: float, pulse_frames: float | None, shutter: float,
        lossy: bool, noise: float, train: int = 1, unknown: str = "", pulse_s: float | None = None
        ) -> dict[str, float | str]:
    """One take; ``unknown``: "" (the session's length), "roi" or "auto" (no length; regions or none)."""
    if pulse_s is None:
        pulse_s = 0.2 if pulse_frames is None else pulse_frames / max(wall_fps, ceiling_fps)
    codec = "MJPG" if lossy else "FFV1"
    cfg = build_config("default", overrides={
        "seed": seed, "charuco_frames": 0,
        "ceiling": {"fps": ceiling_fps, "shutter": shutter, "codec": codec, "noise_sigma": noise, "width_px": 480,
                    "height_px": 360, "drop_prob": 0.0, "occlusions_per_min": 0},
        "wall": {"fps": wall_fps, "codec": codec, "noise_sigma": noise * 4 / 3, "width_px": 160, "height_px": 120},
        "timing": {"pulse_s": pulse_s, "max_drift_ppm": 500.0, "start_spread_s": 1.5, "walk_s": 3.0,
                   "pulses_per_mark": train}})
    session = out / f"s{seed}"
    simulate_session(session, cfg, overwrite=True)
    if unknown:
        sync_unknown_length(session, roi=unknown == "roi")
    else:
        sync_session(session, plot=False)
    truth = json.loads((session / "truth" / "take01" / "truth.json").read_text())
    data = json.loads((session / "processed" / "take01" / "sync.json").read_text())
    onset_err = {s: float(np.max(np.abs(np.array(data[s]["pulse_onsets"]) - truth[s]["pulse_onsets_video"])))
                 for s in ("wall", "ceiling")}
    beyond = float(np.max(np.abs(np.array(data["ceiling"]["pulse_onsets"]) - truth["ceiling"]["pulse_onsets_video"])
                          - np.array(data["ceiling"]["onset_uncertainty"])))
    sync = load_sync(session / "processed" / "take01" / "sync.json")
    f = np.arange(truth["wall"]["frames"]) + 0.5
    t = truth["ceiling_frame_of_wall_frame"]
    map_err = float(np.max(np.abs(sync.ceiling_sensor_of_wall_video(f) - (t["scale"] * sync.wall.to_sensor(f)
                                                                           + t["offset"]))))
    return {"wall_fps": wall_fps, "ceiling_fps": ceiling_fps, "pulse_frames": round(pulse_s * ceiling_fps, 2),
            "pulses_per_mark": train,
            "shutter": shutter, "codec": codec, "noise": noise, "wall_onset_err": onset_err["wall"],
            "ceiling_onset_err": onset_err["ceiling"], "ceiling_beyond_stated": beyond, "map_err": map_err,
            "ceiling_unc": float(max(data["ceiling"]["onset_uncertainty"])),
            "drift_ppm_true": (t["scale"] * wall_fps / ceiling_fps - 1) * 1e6, "unknown": unknown,
            "pulse_s": pulse_s, "length_err_pct": (100.0 * (data["pulse_s_measured"] - pulse_s) / pulse_s
                                                  if data.get("pulse_s_measured") is not None else float("nan"))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/bench_sync")
    ap.add_argument("--quick", action="store_true", help="a quarter of the grid (the unknown lengths all)")
    ap.add_argument("--unknown-only", action="store_true", help="only the takes of unknown pulse length")
    args = ap.parse_args()
    out = Path(args.out)
    rates = [(25.0, 30.0), (30.0, 25.0), (25.0, 50.0), (60.0, 30.0), (50.0, 60.0)]
    grid: list[tuple[Any, ...]] = list(itertools.product(rates, [None, 1.5], [1.0, 0.35], [False, True], [1.5]))
    # Noisier cameras (grey levels of sensor noise, 1.5 by default).
    grid += [((25.0, 30.0), None, 1.0, False, 4.0), ((25.0, 30.0), None, 0.35, False, 4.0)]
    grid = [(*g, 1) for g in grid]
    # A short train of three pulses at each mark: the short shutter's gaps cut each other down.
    grid += [(r, None, 0.35, lossy, 1.5, 3) for r in rates for lossy in (False, True)]
    known: list[tuple[Any, ...]] = [(*g, "", None) for g in grid]
    # Pulses of unknown length: 1.5 frames of the slower camera, 0.12, 0.2 and 1 s; regions or none.
    unknown: list[tuple[Any, ...]] = []
    lengths: list[str | float] = ["slow1.5", 0.12, 0.2, 1.0]
    for k, length in enumerate(lengths):
        for j, (mode, sh, lossy, train) in enumerate((("auto", 1.0, False, 1), ("roi", 1.0, True, 1),
                                                       ("auto", 0.35, True, 3), ("roi", 0.35, False, 1))):
            wf, cf = rates[(k + j) % len(rates)]
            pulse_s = 1.5 / min(wf, cf) if length == "slow1.5" else float(length)
            unknown.append(((wf, cf), None, sh, lossy, 1.5, train, mode, pulse_s))
    if args.quick:
        known = known[::4]
    if args.unknown_only:
        known = []
    grid_all = known + unknown
    rows = []
    refusals: list[str] = []
    for seed, ((wf, cf), pf, sh, lossy, noise, train, mode, pulse_s) in enumerate(grid_all):
        try:
            row = one(out, seed, wf, cf, pf, sh, lossy, noise, train, mode, pulse_s)
        except SyncError as exc:  # a refusal is a result too: it must say why
            print(json.dumps({"wall_fps": wf, "ceiling_fps": cf, "shutter": sh, "lossy": lossy, "train": train,
                              "unknown": mode, "pulse_s": pulse_s, "refused": str(exc)}), flush=True)
            refusals.append(str(exc))
            continue
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    for codec in ("FFV1", "MJPG"):
        for full, train in ((True, 1), (False, 1), (False, 3)):
            sel = [r for r in rows if r["codec"] == codec and (r["shutter"] == 1.0) == full
                   and r["pulses_per_mark"] == train and not r["unknown"]]
            if not sel:
                continue
            key = ("full exposure" if full else "shutter 0.35") + (f", trains of {train}" if train > 1 else "")
            print(f"{codec}, {key}: {len(sel)} takes; worst wall onset {max(r['wall_onset_err'] for r in sel):.4f}, "
                  f"worst ceiling onset {max(r['ceiling_onset_err'] for r in sel):.4f}, worst mapping "
                  f"{max(r['map_err'] for r in sel):.4f} frames; truth beyond the stated uncertainty by at most "
                  f"{max(r['ceiling_beyond_stated'] for r in sel):+.4f}")
    for mode in ("auto", "roi"):
        for full_exp in (True, False):
            sel = [r for r in rows if r["unknown"] == mode and (r["shutter"] == 1.0) == full_exp]
            if not sel:
                continue
            print(f"unknown length, {'no region' if mode == 'auto' else 'the session regions'}, "
                  f"{'full exposure' if full_exp else 'shutter 0.35'}: {len(sel)} takes (lengths "
                  f"{sorted({round(float(r['pulse_s']), 3) for r in sel})} s); worst length error "
                  f"{max(abs(float(r['length_err_pct'])) for r in sel):.2f} %, worst wall onset "
                  f"{max(r['wall_onset_err'] for r in sel):.4f}, worst ceiling beyond stated "
                  f"{max(r['ceiling_beyond_stated'] for r in sel):+.4f}, worst mapping "
                  f"{max(r['map_err'] for r in sel):.4f}")
    covered = sum("not a flat pulse" in r or "different numbers" in r for r in refusals)
    print(f"refused {len(refusals)} of {len(grid_all)} takes ({covered} with a pulse not seen or not pulse-shaped in "
          "one stream: the simulated person passes between the ceiling camera and the light)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
