"""Accuracy of `rig track` against the simulator's ground truth (RMS / max x-y error, share measured).

    python benchmarks/track_accuracy.py [--out /tmp/bench_track] [--width 1920 --height 1080] [--walk-s 12]
        [--seeds 0 1 2] [--lossy] [--reuse]
    python benchmarks/track_accuracy.py --grid [--seeds 0] [--walk-s 4] [--cases 1 4] [--free-walker] ...

``--grid``: the hard cases of issue 19 (subject speed and defocus; 0.08 m markers, a quarter-frame
shutter, noise 2 grey levels, motion blur integrated over the shutter), each tracked with detection
alone (``--no-model-tracking``: before) and with model-based tracking (after); prints a table with the
share of frames per method. Every row's walker is bounded to a person's acceleration
(``PHYSICAL_ACCEL_M_S2``; the brisk and running rows first, all rows since 2026-12-22 07:00); ``--free-walker``
runs them with the supplement's walker (the earlier rows).

Simulates one session per seed (ceiling camera at the given size, motion blur and noise on, the
default 4 x 3 m room), tracks its ceiling video with the default policy (all four markers) and
compares each measured frame's board origin with the simulator's true position at mid-exposure.
"Non-occluded" frames are those where the whole board is in view and no marker is covered.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from bench_common import take_truth, track_take

from rig.groundtruth.io import load_track_csv
from rig.groundtruth.track import TrackConfig
from rig.sim.config import SimConfig, build_config
from rig.sim.session import simulate_session

#: The brisk and running walkers' acceleration bound (``walker.max_accel_m_s2``, m/s^2: a firm jogger's turn,
#: see WalkerConfig). The supplement's walker at 1.6x and 2.3x turns and reverses within a frame (heading rates
#: to 2600 deg/s, accelerations over 100 m/s^2), which no runner does; ``--free-walker`` gives those rows again.
PHYSICAL_ACCEL_M_S2 = 4.0

#: (name, subject speed factor, defocus sigma px, the walker's acceleration bound m/s^2 or None) of the grid.
GRID: tuple[tuple[str, float, float, float | None], ...] = (("normal walk, sharp", 1.0, 0.0, PHYSICAL_ACCEL_M_S2),
        ("brisk walk 1.6x", 1.6, 0.0, PHYSICAL_ACCEL_M_S2),
        ("defocus sigma 0.8 px", 1.0, 0.8, PHYSICAL_ACCEL_M_S2),
        ("defocus sigma 1.5 px", 1.0, 1.5, PHYSICAL_ACCEL_M_S2),
        ("running 2.3x + defocus 1.5 px", 2.3, 1.5, PHYSICAL_ACCEL_M_S2))


def evaluate(session: Path, take: str, config: TrackConfig, out: Path, tag: str = "") -> dict[str, float]:
    summary = track_take(session, take, config, out / f"{session.name}_{take}{tag}.csv")
    track = load_track_csv(summary.csv_path)
    _, xy_true, clear = take_truth(session, take)
    err_mm = 1000.0 * np.linalg.norm(track.position_room_m[:, :2] - xy_true, axis=1)
    measured = track.valid
    rule = np.asarray(track.rule)
    e = err_mm[measured]
    return {"frames": len(track.valid), "non_occluded": int(clear.sum()), "measured": int(measured.sum()),
            "measured_of_non_occluded": float(np.mean(measured[clear])),
            "measured_while_occluded": int(np.sum(measured & ~clear)),
            "rms_mm": float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan"),
            "max_mm": float(e.max()) if len(e) else float("nan"),
            "median_mm": float(np.median(e)) if len(e) else float("nan"),
            "track_fps": summary.frames / summary.seconds,
            **{f"{k}_rms_mm": (float(np.sqrt(np.mean(err_mm[measured & (rule == k)] ** 2)))
                              if np.any(measured & (rule == k)) else float("nan")) for k in ("all", "model")},
            **{f"{k}_max_mm": (float(err_mm[measured & (rule == k)].max())
                              if np.any(measured & (rule == k)) else float("nan")) for k in ("all", "model")},
            **{f"rule_{k}": int(v) for k, v in summary.by_rule.items()}}


def grid_config(seed: int, speed: float, defocus_px: float, accel_m_s2: float | None, args: argparse.Namespace
                ) -> SimConfig:
    """One grid case's simulator settings (``accel_m_s2``: the walker's bound, None: the supplement's walker)."""
    ceiling = {"width_px": args.width, "height_px": args.height, "shutter": 0.25, "noise_sigma": 2.0,
               "defocus_sigma_px": defocus_px, "blur_instants": args.blur_instants}
    walker: dict[str, float] = {"speed_factor": speed}
    if accel_m_s2 is not None:  # unset otherwise, so that the free rows' sessions are the earlier ones
        walker["max_accel_m_s2"] = accel_m_s2
    return build_config("default", overrides={
        "seed": seed, "charuco_frames": 0, "ceiling": ceiling, "timing": {"walk_s": args.walk_s},
        "walker": walker, "head_board": {"marker_length_m": 0.08, "spacing_m": 0.2}})


def grid_session(out: Path, name: str, seed: int, speed: float, defocus_px: float, accel_m_s2: float | None,
                 args: argparse.Namespace) -> Path:
    """Simulate (or reuse) one grid case's session (a bounded walker's in ``{name}_a{bound}_seed{seed}``)."""
    bound = "" if accel_m_s2 is None else f"_a{accel_m_s2:g}"
    session = out / f"{name}{bound}_seed{seed}"
    if args.reuse and (session / "session.yaml").is_file():
        return session
    simulate_session(session, grid_config(seed, speed, defocus_px, accel_m_s2, args), overwrite=True, progress=True)
    return session


def run_grid(args: argparse.Namespace) -> int:
    out = Path(args.out)
    lines = ["| condition | frames (non-occluded) | before: measured | after: measured | after: detected / model "
             "| after: x-y RMS / max | detected rows: RMS / max | model rows: RMS / max | occluded measured "
             "| fps before / after |", "|---|---|---|---|---|---|---|---|---|---|"]
    for i, (label, speed, defocus, accel) in enumerate(GRID):
        if args.cases and i not in args.cases:
            continue
        if args.free_walker:
            accel = None
        if accel is not None:
            label = f"{label}, walker <= {accel:g} m/s^2"
        for seed in args.seeds:
            session = grid_session(out, f"grid{i}", seed, speed, defocus, accel, args)
            before = evaluate(session, "take01", TrackConfig(model_tracking=False), out, "_before")
            after = evaluate(session, "take01", TrackConfig(), out, "_after")
            print(json.dumps({"case": label, "seed": seed, "before": before, "after": after}), flush=True)
            n = after["non_occluded"]
            lines.append(
                f"| {label} (seed {seed}) | {after['frames']} ({n}) | {100 * before['measured_of_non_occluded']:.1f} % "
                f"| {100 * after['measured_of_non_occluded']:.1f} % "
                f"| {after.get('rule_all', 0)} / {after.get('rule_model', 0)} "
                f"| {after['rms_mm']:.2f} / {after['max_mm']:.2f} mm "
                f"| {after['all_rms_mm']:.2f} / {after['all_max_mm']:.2f} mm "
                f"| {after['model_rms_mm']:.2f} / {after['model_max_mm']:.2f} mm "
                f"| {before['measured_while_occluded']} / {after['measured_while_occluded']} "
                f"| {before['track_fps']:.1f} / {after['track_fps']:.1f} |")
    print("\n".join(lines))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/bench_track")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--walk-s", type=float, default=12.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--lossy", action="store_true", help="MJPG ceiling video instead of FFV1")
    ap.add_argument("--reuse", action="store_true", help="reuse sessions already simulated in --out")
    ap.add_argument("--grid", action="store_true", help="issue 19's speed and defocus grid, before and after")
    ap.add_argument("--blur-instants", type=int, default=6, help="--grid: instants the simulator's blur integrates")
    ap.add_argument("--cases", type=int, nargs="*", help="--grid: only these cases (0-based indices)")
    ap.add_argument("--free-walker", action="store_true",
                    help="--grid: the supplement's walker in every row (no acceleration bound: the earlier rows)")
    args = ap.parse_args()
    if args.grid:
        return run_grid(args)
    out = Path(args.out)
    rows = []
    for seed in args.seeds:
        session = out / f"seed{seed}"
        if not (args.reuse and (session / "session.yaml").is_file()):
            ceiling = {"width_px": args.width, "height_px": args.height}
            if args.lossy:
                ceiling["codec"] = "MJPG"
            cfg = build_config("default", overrides={"seed": seed, "charuco_frames": 0, "ceiling": ceiling,
                                                     "timing": {"walk_s": args.walk_s}})
            simulate_session(session, cfg, overwrite=True, progress=True)
        result = evaluate(session, "take01", TrackConfig(), out)
        result["seed"] = seed
        rows.append(result)
        print(json.dumps(result), flush=True)
    allerr = {k: float(np.median([r[k] for r in rows])) for k in ("rms_mm", "max_mm", "measured_of_non_occluded")}
    print(f"median over seeds: RMS {allerr['rms_mm']:.2f} mm, max {allerr['max_mm']:.2f} mm, "
          f"{100 * allerr['measured_of_non_occluded']:.1f} % of non-occluded frames measured; "
          f"worst max {max(r['max_mm'] for r in rows):.2f} mm, "
          f"occluded frames measured: {sum(r['measured_while_occluded'] for r in rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
