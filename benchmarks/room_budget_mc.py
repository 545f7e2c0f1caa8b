"""Is the joint room calibration's stated error honest? Monte Carlo of the calibration alone against its budget.

    python benchmarks/room_budget_mc.py SESSION [--draws 20] [--flatness-mm 1] [--tilt-deg 0.1] [--pixel-sigma 0.05]
        [--charuco-info FILE] [--seed 7]

SESSION: a simulated session with floor placements (`rig simulate ... --set floor_placements.count=N`). Each draw
is one lab's calibration of that rig: the intrinsics' prior drawn from the ChArUco solve's covariance
(``--charuco-info``, a camera_info with ``intrinsics_covariance``, e.g. the benchmark's
``calibration/ceiling_camera_info_charuco.yaml``; without it the true intrinsics are held and not refined),
every placement's pose file drawn as the simulator's tape draws it (rig.sim.session.tape_measured) on a floor as
uneven as ``--flatness-mm`` / ``--tilt-deg`` (rig.sim.session.uneven_floor), the board corners' pixels the true
projection plus N(0, ``--pixel-sigma``) px; then the joint solve (refining the intrinsics when their prior is
drawn) and the head board re-tracked with the solution at head height over the walking area (the tracker's
model: its full pose in the camera frame, mapped by the solved room pose). Measured: the RMS x-y error over the
grid; stated: the budget's intrinsics and room-pose terms at the same grid (calibration.budget), from that draw's
own solution. Without image rendering and detection: this checks the statement, not the detector.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from calibration import budget as cb
from calibration.boards import load_board
from calibration.camera import load_camera_info
from calibration.room import RigidTransform, load_room
from calibration.room_joint import BoardView, JointConfig, intrinsics_vector, solve_room_joint, with_intrinsics
from nlos_core.config import read_yaml_mapping
from rig.calibrate.room import head_points
from rig.calibrate.room_joint import intrinsics_covariance
from rig.sim.session import tape_measured, uneven_floor


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path)
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--flatness-mm", type=float, default=1.0)
    ap.add_argument("--tilt-deg", type=float, default=0.1)
    ap.add_argument("--pixel-sigma", type=float, default=0.05, help="corner noise, px (the benchmark's solves: 0.05)")
    ap.add_argument("--charuco-info", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    s = args.session
    cam_t = load_camera_info(s / "truth" / "ceiling_camera_info.yaml")
    room = load_room(s / "truth" / "room.yaml")
    T_t = room.T_room_from_cam
    obj = load_board(s / "calibration" / "floor_board.yaml").corners_board_m().reshape(-1, 3)
    head = load_board(s / "calibration" / "head_board.yaml")
    hb = head.corners_board_m().reshape(-1, 3)
    fp = read_yaml_mapping(s / "truth" / "floor_placements.yaml")
    # The level poses the simulator planned (a truth file of an uneven floor holds them tilted and raised: levelled
    # again; a stand's true height is its nominal one).
    levels = []
    for p in fp["placements"]:
        R, t = np.array(p["board_to_room"]["rotation"]), np.array(p["board_to_room"]["translation_m"])
        yaw = math.atan2(R[1, 0], R[0, 0])
        c, si = math.cos(yaw), math.sin(yaw)
        levels.append(RigidTransform(np.array([[c, -si, 0], [si, c, 0], [0, 0, 1.0]]),
                                     np.array([t[0], t[1], 0.0 if t[2] < 0.05 else t[2]])))
    refine = args.charuco_info is not None
    cov_c = intrinsics_covariance(load_camera_info(args.charuco_info), args.charuco_info) if refine else None
    pts, _ = head_points((float(room.room_size_m[0]), float(room.room_size_m[1])))
    cams = [cb._cam_from_level_board(T_t, p) for p in pts]
    px_head = [cb._project(cam_t, c, hb) for c in cams]
    rng = np.random.default_rng(args.seed)
    th_t = intrinsics_vector(cam_t)
    measured, stated_i, stated_r = [], [], []
    for _ in range(args.draws):
        cam0 = cam_t
        if cov_c is not None:
            cam0 = with_intrinsics(cam_t, rng.multivariate_normal(th_t, cov_c))
        views = []
        for k, T in enumerate(levels):
            T_true = uneven_floor(T, rng, args.flatness_mm / 1000, args.tilt_deg)
            px = cam_t.project(T_t.inverse().apply(T_true.apply(obj))) + rng.normal(0, args.pixel_sigma, (len(obj), 2))
            views.append(BoardView(f"placement{k + 1:02d}", obj, px, tape_measured(T, rng, float(fp["sigma_m"]),
                                                                                   float(fp["sigma_deg"]))))
        r = solve_room_joint(cam0, views, config=JointConfig(refine_intrinsics=refine), intrinsics_covariance=cov_c)
        xy = cb._tracked_xy(r.cam, r.T_room_from_cam, hb, px_head, cams)
        measured.append(float(np.mean(np.sum((xy - pts[:, :2]) ** 2, axis=1))))
        stated_r.append(float(np.mean(cb.radial_std_m(cb.room_pose_covariance_xy(r.covariance, r.T_room_from_cam,
                                                                               pts)) ** 2)))
        vi = 0.0
        if r.intrinsics_covariance is not None:
            vi = float(np.mean(cb.radial_std_m(cb.intrinsics_covariance_xy(
                r.cam, r.intrinsics_covariance, r.T_room_from_cam, head, pts,
                sensitivity=r.intrinsics_sensitivity)) ** 2))
        stated_i.append(vi)
        print(f"draw {len(measured)}: measured {1000 * math.sqrt(measured[-1]):.2f} mm, stated "
              f"{1000 * math.sqrt(stated_r[-1] + vi):.2f} mm", flush=True)
    m, st = np.array(measured), np.array(stated_r) + np.array(stated_i)
    per_draw = np.sqrt(st / m)
    print(json.dumps({
        "session": str(s), "draws": args.draws, "placements": len(levels), "refined": refine,
        "flatness_mm": args.flatness_mm, "tilt_deg": args.tilt_deg, "pixel_sigma_px": args.pixel_sigma,
        "measured_rms_mm": round(1000 * math.sqrt(m.mean()), 3), "stated_rms_mm": round(1000 * math.sqrt(st.mean()), 3),
        "stated_room_pose_mm": round(1000 * math.sqrt(np.mean(stated_r)), 3),
        "stated_intrinsics_mm": round(1000 * math.sqrt(np.mean(stated_i)), 3),
        "stated_over_measured": round(math.sqrt(st.mean() / m.mean()), 3),
        "per_draw_stated_over_measured_p5_p50_p95": np.round(np.quantile(per_draw, [0.05, 0.5, 0.95]), 2).tolist(),
        "per_draw_within_1.5": round(float(np.mean(np.abs(np.log(per_draw)) <= math.log(1.5))), 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
