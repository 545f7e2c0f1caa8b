"""Labels end to end, as a lab makes them: packaged routes against the simulator's truth, with the simulator's
true calibration files and with calibrations computed from the raw calibration inputs; and the error budget's
prediction against the measured error.

    python benchmarks/label_accuracy.py [--out /tmp/bench_labels] [--presets example default] [--seeds 11 12 13]
        [--clip-frames 100] [--walk-s S] [--placements 12] [--heights 0 1.7] [--flatness-mm 1] [--tilt-deg 0.1]
        [--kinds true computed] [--reuse]

Per preset and seed: `rig simulate DIR --preset P --seed S` (the default preset with trains of 3 pulses per mark,
`--set timing.pulses_per_mark=3`; ``default-single``: the default preset as it is, one pulse per mark and the
ceiling's short shutter); then twice `rig process DIR --out DS --clip-frames N`:

- "true": with the simulator's calibration files as written (calibration/ = truth/);
- "computed": on a copy of the session whose calibration is the lab's own: `rig calibrate intrinsics` on its
  ChArUco video, then `rig calibrate room` jointly over every placement the simulator lays out
  (``--placements N --heights H...``: `--set floor_placements.count=N --set floor_placements.heights_m=[...]`),
  ``--placement IMAGE POSE.yaml`` each: ``calibration/floor_board.png`` with ``floor_board_pose.yaml`` and
  ``calibration/floor_placements/placementNN.png`` with ``placementNN_pose.yaml`` (tape-measured). When some
  stand above the floor the intrinsics are refined (``--refine-intrinsics --intrinsics-out``) and the session
  tracks with the refined camera_info (see :func:`room_command`). The floor under the placements is as uneven
  as the joint solve's priors assume (``--flatness-mm``, ``--tilt-deg``: floor_placements.flatness_sigma_m,
  tilt_sigma_deg), so that the budget's room-pose term is a statement about the floor it was measured on.

Each clip's route.mat (``route_m``, ``interpolated``) is compared with truth/<take>/wall.csv at every wall
frame: measured frames (the route rests on two measured ceiling frames) and gap-filled frames apart; the
budget's prediction is the manifest's ``label_error_mm.measured_frames_rms`` of the same clips.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

PRESET_ARGS = {"example": [], "default": ["--set", "timing.pulses_per_mark=3", "--set", "charuco_frames=40"],
               # The default preset as it is: one pulse per mark, the ceiling's short shutter (0.35): the sync's
               # intervals are wide, and the budget must say so.
               "default-single": ["--set", "charuco_frames=40"]}
SIM_PRESET = {"default-single": "default"}


def rig(*args: str) -> subprocess.CompletedProcess[str]:
    """Run ``rig ARGS`` as a lab would (the same interpreter and PYTHONPATH); raise with its output on failure."""
    cmd = [sys.executable, "-m", "rig.cli", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return proc


def placement_args(count: int, heights_m: list[float], flatness_m: float = 0.0, tilt_deg: float = 0.0) -> list[str]:
    """-> the `rig simulate` overrides laying out ``count`` tape-measured floor-board placements at the heights
    cycled (0: on the floor; e.g. 1.7: on a stand at head height), on a floor ``flatness_m`` from flat and
    ``tilt_deg`` from level (each placement's own draw)."""
    heights = "[" + ",".join(f"{h:g}" for h in heights_m) + "]"
    out = ["--set", f"floor_placements.count={count}", "--set", f"floor_placements.heights_m={heights}"]
    if flatness_m or tilt_deg:
        out += ["--set", f"floor_placements.flatness_sigma_m={flatness_m:g}",
                "--set", f"floor_placements.tilt_sigma_deg={tilt_deg:g}"]
    return out


def simulate(session: Path, preset: str, seed: int, walk_s: float | None, reuse: bool,
             placements: list[str] | None = None) -> Path:
    if reuse and (session / "session.yaml").is_file():
        return session
    extra = ["--walk-s", str(walk_s)] if walk_s else []
    extra += placements or []
    rig("simulate", str(session), "--preset", SIM_PRESET.get(preset, preset), "--seed", str(seed), "--overwrite",
        *PRESET_ARGS[preset], *extra)
    return session


def room_sources(session: Path) -> list[tuple[Path, Path]]:
    """The floor-board placements the simulator wrote, (image, board pose) pairs:
    ``calibration/floor_placements/placementNN.png`` with ``placementNN_pose.yaml`` (tape-measured poses); with
    none, the session's own ``calibration/floor_board.png`` (whose pose file the simulator writes exact: used
    with placements it would be a tape measure with no error, so it is left out then)."""
    cal = session / "calibration"
    pairs = [(img, img.with_name(f"{img.stem}_pose.yaml")) for img in sorted((cal / "floor_placements").glob(
        "placement*.png"))]
    pairs = [(i, p) for i, p in pairs if i.is_file() and p.is_file()]
    return pairs or [(cal / "floor_board.png", cal / "floor_board_pose.yaml")]


def stand_heights(sources: list[tuple[Path, Path]]) -> bool:
    """Whether some placement stands above the floor (its pose file's z > 5 cm): then the focal length can be
    told from the camera's height and the intrinsics are refined."""
    from calibration.room import load_transform

    return any(abs(float(load_transform(p, "board_to_room").translation_m[2])) > 0.05 for _, p in sources)


def room_command(sources: list[tuple[Path, Path]], intrinsics: Path, board: Path, room_size: list[float],
                 out: Path, intrinsics_out: Path | None = None) -> list[str]:
    """`rig calibrate room` over every placement: ``--placement IMAGE POSE.yaml`` repeated (the joint solve; one
    source is the joint solve of one), with ``--refine-intrinsics --intrinsics-out F`` given ``intrinsics_out``."""
    args = ["calibrate", "room"]
    for img, pose in sources:
        args += ["--placement", str(img), str(pose)]
    if intrinsics_out is not None:
        args += ["--refine-intrinsics", "--intrinsics-out", str(intrinsics_out)]
    return [*args, "--intrinsics", str(intrinsics), "--board", str(board), "--room-size",
            *(str(v) for v in room_size), "--out", str(out), "--no-plot"]


def computed_copy(session: Path, dest: Path) -> tuple[Path, dict[str, Any]]:
    """A copy of ``session`` whose intrinsics and room.yaml are computed from its raw calibration inputs (videos
    linked, not copied) -> (the copy, the calibration's errors against the truth)."""
    from calibration.camera import load_camera_info
    from calibration.room import load_room, rotation_angle_deg

    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    shutil.copy2(session / "session.yaml", dest / "session.yaml")
    shutil.copytree(session / "calibration", dest / "calibration")
    for name in ("raw", "truth"):
        (dest / name).symlink_to((session / name).resolve())
    cal = dest / "calibration"
    charuco = next(p for p in cal.iterdir() if p.stem == "charuco" and p.suffix != ".yaml")
    rig("calibrate", "intrinsics", str(charuco), "--board", str(cal / "charuco_board.yaml"),
        "--out", str(cal / "ceiling_camera_info.yaml"))
    room_size = json.loads(json.dumps(load_room(session / "truth" / "room.yaml").room_size_m))
    sources = room_sources(dest)
    refine = stand_heights(sources)
    refined = cal / "ceiling_camera_info_refined.yaml"
    proc = rig(*room_command(sources, cal / "ceiling_camera_info.yaml", cal / "floor_board.yaml", list(room_size),
                             cal / "room.yaml", refined if refine else None))
    if proc.returncode:
        raise RuntimeError(f"rig calibrate room failed: {proc.stderr[-1000:]}")
    if refine:  # the session tracks with the refined intrinsics (their covariance in that camera_info)
        shutil.copy2(cal / "ceiling_camera_info.yaml", cal / "ceiling_camera_info_charuco.yaml")
        refined.replace(cal / "ceiling_camera_info.yaml")
    true_cam = load_camera_info(session / "truth" / "ceiling_camera_info.yaml")
    cam = load_camera_info(cal / "ceiling_camera_info.yaml")
    T_true = load_room(session / "truth" / "room.yaml").T_room_from_cam
    T = load_room(cal / "room.yaml").T_room_from_cam
    return dest, {"fx_pct": 100 * (cam.K[0, 0] / true_cam.K[0, 0] - 1),
                  "fy_pct": 100 * (cam.K[1, 1] / true_cam.K[1, 1] - 1),
                  "camera_mm": 1000 * float(np.linalg.norm(T.translation_m - T_true.translation_m)),
                  "rotation_deg": rotation_angle_deg(T.rotation, T_true.rotation), "placements": len(sources),
                  "refined": refine}


def compare(session: Path, dataset: Path) -> dict[str, Any]:
    """Every clip's route against the truth -> errors (mm) on measured and gap-filled frames, and the budget."""
    manifest = json.loads((dataset / "manifest.json").read_text())
    truth: dict[str, np.ndarray] = {}
    meas, gap, pred, pred_all = [], [], [], []
    for clip in manifest["clips"]:
        take = clip["take"]
        if take not in truth:
            with (session / "truth" / take / "wall.csv").open(newline="") as fh:
                truth[take] = np.array([[float(r["x_m"]), float(r["y_m"])] for r in csv.DictReader(fh)])
        a, b = clip["wall_frames"]
        mat = scipy.io.loadmat(dataset / "real-shot" / clip["id"] / "route.mat")
        err = 1000 * np.linalg.norm(mat["route_m"] - truth[take][a:b], axis=1)
        filled = np.asarray(mat["interpolated"]).ravel().astype(bool)
        meas.append(err[~filled])
        gap.append(err[filled])
        budget = clip.get("label_error_mm") or {}
        if budget.get("measured_frames_rms") is not None:
            pred.append((budget["measured_frames_rms"], int((~filled).sum())))
        if budget.get("rms") is not None:
            pred_all.append(budget)
    m = np.concatenate(meas) if meas else np.zeros(0)
    g = np.concatenate(gap) if gap else np.zeros(0)

    def rms(x: np.ndarray) -> float | None:
        return float(np.sqrt(np.mean(x ** 2))) if len(x) else None

    budget_rms = (float(np.sqrt(sum(r ** 2 * n for r, n in pred) / sum(n for _, n in pred))) if pred else None)
    sources: dict[str, float] = {}
    for b in pred_all:
        for k, v in b["sources"].items():
            sources[k] = sources.get(k, 0.0) + v ** 2 / len(pred_all)
    return {"clips": len(manifest["clips"]), "measured_frames": len(m), "gap_frames": len(g),
            "measured_rms_mm": rms(m), "measured_p99_mm": float(np.percentile(m, 99)) if len(m) else None,
            "measured_max_mm": float(m.max()) if len(m) else None, "gap_rms_mm": rms(g),
            "budget_rms_mm": budget_rms,
            "budget_sources_mm": {k: round(float(np.sqrt(v)), 2) for k, v in sources.items()}}


def fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/bench_labels")
    ap.add_argument("--presets", nargs="+", default=["example", "default"], choices=sorted(PRESET_ARGS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    ap.add_argument("--clip-frames", type=int, default=100)
    ap.add_argument("--walk-s", type=float, default=None, help="seconds between the marks (default: the preset's)")
    ap.add_argument("--placements", type=int, default=12,
                    help="floor-board placements the simulator lays out (floor_placements.count; default 12)")
    ap.add_argument("--heights", type=float, nargs="+", default=[0.0, 1.7],
                    help="their heights, cycled (floor_placements.heights_m; default 0 1.7: every other one on a "
                         "stand at head height, so the intrinsics are refined)")
    # The joint solve's floor priors (calibration.room_joint.JointConfig): the simulated floor is as uneven as
    # the solve assumes, so that the budget's room-pose term is a statement about the floor it measured.
    from calibration.room_joint import JointConfig

    prior = JointConfig()
    ap.add_argument("--flatness-mm", type=float, default=1000 * prior.floor_sigma_m,
                    help="the floor's unevenness under each placement, mm (floor_placements.flatness_sigma_m; "
                         "default the joint solve's prior, 1 mm; 0: a perfectly flat floor)")
    ap.add_argument("--tilt-deg", type=float, default=prior.floor_tilt_sigma_deg,
                    help="each placement's tilt from level about room x and y, deg (floor_placements.tilt_sigma_deg; "
                         "default the joint solve's prior, 0.1 deg)")
    ap.add_argument("--kinds", nargs="+", default=["true", "computed"], choices=["true", "computed"],
                    help="which calibrations to process and compare (default both)")
    ap.add_argument("--reuse", action="store_true", help="reuse sessions already simulated in --out")
    args = ap.parse_args()
    out = Path(args.out)
    rows = []
    for preset in args.presets:
        for seed in args.seeds:
            session = simulate(out / f"{preset}-{seed}", preset, seed, args.walk_s, args.reuse,
                               placement_args(args.placements, args.heights, args.flatness_mm / 1000,
                                              args.tilt_deg))
            computed, calib = (computed_copy(session, out / f"{preset}-{seed}-computed") if "computed" in args.kinds
                               else (session, {}))
            for kind, folder in (("true", session), ("computed", computed)):
                if kind not in args.kinds:
                    continue
                dataset = out / f"{preset}-{seed}-{kind}-ds"
                shutil.rmtree(dataset, ignore_errors=True)
                rig("process", str(folder), "--out", str(dataset), "--clip-frames", str(args.clip_frames), "-q",
                    "--no-report")
                row = {"preset": preset, "seed": seed, "calibration": kind, **compare(session, dataset)}
                if kind == "computed":
                    row["calibration_error"] = {k: round(v, 3) for k, v in calib.items()}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| preset | seed | calibration | clips | measured frames: RMS | 99th pct | gap-filled: RMS (n) "
          "| budget RMS (measured frames) | budget / measured |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = (r["budget_rms_mm"] / r["measured_rms_mm"] if r["budget_rms_mm"] and r["measured_rms_mm"] else None)
        print(f"| {r['preset']} | {r['seed']} | {r['calibration']} | {r['clips']} | {fmt(r['measured_rms_mm'])} mm | "
              f"{fmt(r['measured_p99_mm'])} mm | {fmt(r['gap_rms_mm'])} mm ({r['gap_frames']}) | "
              f"{fmt(r['budget_rms_mm'])} mm | {fmt(ratio)} |")
    for kind in ("true", "computed"):
        sel = [r for r in rows if r["calibration"] == kind and r["measured_rms_mm"] is not None]
        if sel:
            m = np.sqrt(np.mean([r["measured_rms_mm"] ** 2 for r in sel]))
            b = [r["budget_rms_mm"] for r in sel if r["budget_rms_mm"]]
            print(f"{kind}: RMS over {len(sel)} sessions {m:.2f} mm measured"
                  + (f", budget {np.sqrt(np.mean(np.square(b))):.2f} mm" if b else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
