"""How fast the simulated walker turns and accelerates, as the ceiling camera sees it (no rendering).

    python benchmarks/walker_motion.py [--seeds 0 1] [--walk-s 4] [--speeds 1 1.6 2.3] [--accel none 4]

For each pace, seed and acceleration bound (``walker.max_accel_m_s2``; ``none``: the supplement's walker),
the walk of benchmarks/track_accuracy.py's grid session (the same settings, take01's draws) is sampled at
the ceiling camera's 30 fps: the heading rate (the board's yaw follows the walk's heading) per frame,
deg/frame and deg/s, and the floor-plane acceleration of the head (the spline's second derivative, at the
frames and at the steps, where the spline's acceleration peaks), split into lateral (turning) and along
the path. Percentiles 50 / 95 / 99 / max. "From steering": the share of the fastest-turning frames (the
top 5 %, and the fastest one) within a step of a step whose direction the walls or a keep-clear strip set.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
from track_accuracy import grid_config

import rig.sim.walker as walker
from rig.sim.session import plan_take, scene_geometry, take_rngs

FPS = 30.0


def pct(x: np.ndarray) -> list[float]:
    """(N,) -> [50th, 95th, 99th percentile, max]."""
    return [float(v) for v in np.percentile(x, [50, 95, 99, 100])]


def _pair(x: list[float]) -> str:
    return " / ".join(f"{v:.1f}" for v in x) if x else "-"


def measure(seed: int, speed: float, accel: float | None, args: argparse.Namespace) -> dict[str, Any]:
    cfg = grid_config(seed, speed, 0.0, accel, args)
    traces: list[list[str]] = []
    original: Callable[..., np.ndarray] = walker.walk_2d

    def traced(*a: Any, **k: Any) -> np.ndarray:
        traces.append([])
        return original(*a, **k, trace=traces[-1])

    walker.walk_2d = traced  # note which rule set each step's direction
    try:
        plan = plan_take(cfg, scene_geometry(cfg), take_rngs(cfg)[2][0])
    finally:
        walker.walk_2d = original
    motion, words = plan.motion, np.array(traces[-1])
    t = np.arange(motion.t0_s, motion.t1_s - 0.5, 1.0 / FPS)
    rate_deg = np.abs(np.degrees(np.diff(np.unwrap(motion.yaw_rad(t)))))  # per frame
    t_steps = motion.spline_xy.x

    def accel_parts(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v, acc = np.asarray(motion.spline_xy(tt, 1)), np.asarray(motion.spline_xy(tt, 2))
        unit = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
        along = np.sum(acc * unit, axis=1)
        lateral = unit[:, 0] * acc[:, 1] - unit[:, 1] * acc[:, 0]
        return np.linalg.norm(acc, axis=1), np.abs(lateral), np.abs(along)

    acc_f, lat_f, along_f = accel_parts(t)
    acc_s, lat_s, along_s = accel_parts(t_steps[(t_steps >= t[0]) & (t_steps <= t[-1])])
    # A frame is "steered" when a step within one step of its interval had its direction set by the steering.
    steered_step = np.isin(words, ["wall", "clear", "stop"])
    i0 = np.floor(t[:-1] * cfg.walker.step_hz).astype(int) - 1
    i1 = np.ceil(t[1:] * cfg.walker.step_hz).astype(int) + 1
    steered = np.array([steered_step[max(a, 0):b + 1].any() for a, b in zip(i0, i1, strict=True)])
    top = rate_deg >= np.percentile(rate_deg, 95)
    pace = np.linalg.norm(np.asarray(motion.spline_xy(t, 1)), axis=1)
    return {"speed_factor": speed, "seed": seed, "accel_bound_m_s2": accel, "frames": len(rate_deg),
            "pace_m_s_median": float(np.median(pace)),
            "heading_deg_per_frame": pct(rate_deg), "heading_deg_per_s": [FPS * v for v in pct(rate_deg)],
            "accel_m_s2_frames": pct(acc_f), "lateral_m_s2_frames": pct(lat_f), "along_m_s2_frames": pct(along_f),
            "accel_m_s2_steps_max": float(acc_s.max()), "lateral_m_s2_steps_max": float(lat_s.max()),
            "along_m_s2_steps_max": float(along_s.max()),
            "steps": {w: int(np.sum(words == w)) for w in np.unique(words)},
            "steered_share_frames": float(steered.mean()), "steered_share_top5": float(steered[top].mean()),
            "fastest_frame_steered": bool(steered[int(np.argmax(rate_deg))]),
            "jitter_frames_deg_per_frame_99_max": pct(rate_deg[~steered])[2:] if np.any(~steered) else [],
            "steered_frames_deg_per_frame_99_max": pct(rate_deg[steered])[2:] if np.any(steered) else [],
            "jitter_frames_accel_m_s2_99_max": pct(acc_f[:-1][~steered])[2:] if np.any(~steered) else [],
            "steered_frames_accel_m_s2_99_max": pct(acc_f[:-1][steered])[2:] if np.any(steered) else []}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--walk-s", type=float, default=4.0)
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 1.6, 2.3])
    ap.add_argument("--accel", nargs="+", default=["none", "4"], help="bounds m/s^2 ('none': unbounded)")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    args = ap.parse_args()
    args.blur_instants = 6
    lines = ["| pace | bound m/s^2 | seed | median pace m/s | heading deg/frame 50/95/99/max | deg/s 95/99/max "
             "| accel m/s^2 50/95/99/max (frames) | lateral / along 99 / max | max at steps | top-5 % from steering "
             "| deg/frame 99 / max: jitter-only frames; steered | m/s^2 99 / max: jitter-only; steered |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for speed in args.speeds:
        for a in args.accel:
            accel = None if a == "none" else float(a)
            for seed in args.seeds:
                r = measure(seed, speed, accel, args)
                print(json.dumps(r), flush=True)
                h, hs, acc = r["heading_deg_per_frame"], r["heading_deg_per_s"], r["accel_m_s2_frames"]
                lines.append(
                    f"| {speed:g}x | {a} | {seed} | {r['pace_m_s_median']:.2f} | {' / '.join(f'{v:.1f}' for v in h)} "
                    f"| {' / '.join(f'{v:.0f}' for v in hs[1:])} | {' / '.join(f'{v:.1f}' for v in acc)} "
                    f"| {r['lateral_m_s2_frames'][2]:.1f} / {r['lateral_m_s2_frames'][3]:.1f}, "
                    f"{r['along_m_s2_frames'][2]:.1f} / {r['along_m_s2_frames'][3]:.1f} "
                    f"| {r['accel_m_s2_steps_max']:.1f} | {100 * r['steered_share_top5']:.0f} % "
                    f"(all frames {100 * r['steered_share_frames']:.0f} %) "
                    f"| {_pair(r['jitter_frames_deg_per_frame_99_max'])}; "
                    f"{_pair(r['steered_frames_deg_per_frame_99_max'])} "
                    f"| {_pair(r['jitter_frames_accel_m_s2_99_max'])}; "
                    f"{_pair(r['steered_frames_accel_m_s2_99_max'])} |")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
