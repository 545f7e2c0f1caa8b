"""Room calibration accuracy: one floor-board image against the joint solve over N tape-measured placements.

For each seed, simulates only the calibration inputs of a session (``rig.sim.session.simulate_calibration``:
the ChArUco video, the floor-board image with its exact pose file, and the placements with tape-measure
noise on their pose files), computes the intrinsics from the ChArUco video as a lab would
(``rig calibrate intrinsics``), and solves the room pose with the computed and with the true intrinsics:

- ``single (exact pose)``: today's ``rig calibrate room`` on floor_board.png, whose pose file is exact;
- ``single placement``: each tape-measured placement alone (median over them);
- ``joint N``: the first N placements jointly; ``joint N +refine``: also refining the intrinsics.

Reported per case: the camera centre and orientation error, and the head-height position error the pose (and
intrinsics) alone add, over the walking area at 1.7 m (RMS and max, mm), with the predicted RMS from the
covariance (``calibration.room_joint.predict_room_position_std_mm``).

    PYTHONPATH=. python benchmarks/room_calibration.py --seeds 201 202 203 --placements 9
    PYTHONPATH=. python benchmarks/room_calibration.py --seeds 201 202 203 --placements 9 --heights 0 1.0
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration.boards import load_board
from calibration.camera import CameraIntrinsics, load_camera_info
from calibration.detect import MarkerDetector, board_object_points
from calibration.room import RigidTransform, load_room, load_transform
from calibration.room_joint import (
    BoardView,
    JointConfig,
    head_height_error_mm,
    pose_error,
    predict_room_position_std_mm,
    solve_room_joint,
)
from calibration.room_pose import pose_from_board
from nlos_core.config import read_yaml_mapping
from rig.calibrate.intrinsics import calibrate_intrinsics
from rig.session.manifest import default_walking_area_m
from rig.sim.config import build_config
from rig.sim.session import simulate_calibration


def head_grid(room_size_m: tuple[float, float], height_m: float = 1.7, step_m: float = 0.1) -> np.ndarray:
    """(P, 3) points over the default walking area at ``height_m``."""
    x0, y0, x1, y1 = default_walking_area_m(room_size_m)
    xs, ys = np.arange(x0, x1 + 1e-9, step_m), np.arange(y0, y1 + 1e-9, step_m)
    return np.array([[x, y, height_m] for x in xs for y in ys])


def views_of(folder: Path, board_path: Path, cam: CameraIntrinsics, n: int) -> list[BoardView]:
    """The first ``n`` placements of a simulated folder, detected, with their tape-measured pose files."""
    board = load_board(board_path)
    det = MarkerDetector(board)
    out = []
    for k in range(1, n + 1):
        d = det.detect(np.asarray(cv2.imread(str(folder / f"placement{k:02d}.png"))))
        T = load_transform(folder / f"placement{k:02d}_pose.yaml", "board_to_room")
        out.append(BoardView(f"placement{k:02d}", board_object_points(board, d.ids).reshape(-1, 3),
                             d.corners_px.reshape(-1, 2), T))
    return out


def row(case: str, intr: str, cam_true: CameraIntrinsics, T_true: RigidTransform, cam: CameraIntrinsics,
        T: RigidTransform, heads: np.ndarray, cov: np.ndarray | None) -> dict[str, object]:
    mm, deg = pose_error(T, T_true)
    e = head_height_error_mm(cam_true, T_true, cam, T, heads)
    pred = (float(np.sqrt(np.nanmean(predict_room_position_std_mm(cov, cam, T, heads) ** 2)))
            if cov is not None else float("nan"))
    return {"case": case, "intrinsics": intr, "cam_mm": mm, "cam_deg": deg,
            "head_rms_mm": float(np.sqrt(np.mean(e**2))),
            "head_max_mm": float(e.max()), "pred_rms_mm": pred}


def run_seed(seed: int, n_max: int, work: Path, counts: list[int], heights_m: list[float]) -> list[dict[str, object]]:
    cfg = build_config("example", overrides={"seed": seed, "floor_placements": {"count": n_max,
                                                                               "heights_m": heights_m}})
    folder = simulate_calibration(work / f"seed{seed}", cfg)
    cal, truth = folder / "calibration", folder / "truth"
    cam_true = load_camera_info(truth / "ceiling_camera_info.yaml")
    T_true = load_room(truth / "room.yaml").T_room_from_cam
    t0 = time.perf_counter()
    calibrate_intrinsics(next(cal.glob("charuco.*")), cal / "charuco_board.yaml", folder / "computed_camera_info.yaml",
                         progress=False, plot=False)
    log.info("seed %d: intrinsics in %.1f s", seed, time.perf_counter() - t0)
    cam_comp = load_camera_info(folder / "computed_camera_info.yaml")
    heads = head_grid(cfg.room_size_m)
    rows: list[dict[str, object]] = []
    board = load_board(cal / "floor_board.yaml")
    for intr, cam in (("computed", cam_comp), ("true", cam_true)):
        det = MarkerDetector(board).detect(np.asarray(cv2.imread(str(cal / "floor_board.png"))))
        T_b = load_transform(cal / "floor_board_pose.yaml", "board_to_room")
        single = pose_from_board(cam, board, det, T_b)
        rows.append(row("single (exact pose)", intr, cam_true, T_true, cam, single.T_room_from_cam, heads, None))
        views = views_of(cal / "floor_placements", cal / "floor_board.yaml", cam, n_max)
        singles = [row("single placement", intr, cam_true, T_true, cam, r.T_room_from_cam, heads, r.covariance)
                   for r in (solve_room_joint(cam, [v]) for v in views)]
        rows.append({k: (float(np.median([float(s[k]) for s in singles]))  # type: ignore[arg-type]
                         if isinstance(singles[0][k], float) else singles[0][k]) for k in singles[0]})
        for n in counts:
            r = solve_room_joint(cam, views[:n])
            rows.append(row(f"joint {n}", intr, cam_true, T_true, r.cam, r.T_room_from_cam, heads, r.covariance))
            if intr == "computed":
                cov_block = read_yaml_mapping(folder / "computed_camera_info.yaml").get("intrinsics_covariance")
                r2 = solve_room_joint(cam, views[:n], config=JointConfig(refine_intrinsics=True),
                                      intrinsics_covariance=_cov9(cov_block))
                rows.append(row(f"joint {n} +refine", intr, cam_true, T_true, r2.cam, r2.T_room_from_cam, heads,
                                r2.covariance))
                if r.rejected or r2.rejected:
                    log.warning("seed %d joint %d rejected %s / %s", seed, n, r.rejected, r2.rejected)
    return rows


def _cov9(block: object) -> np.ndarray | None:
    """The camera_info's intrinsics_covariance (if rig calibrate intrinsics wrote one) over the 9 refined names."""
    if not isinstance(block, dict):
        return None
    from calibration.budget import intrinsics_covariance_of

    return intrinsics_covariance_of({"intrinsics_covariance": block}, "camera_info", missing_variance=1e-12)


log = logging.getLogger("room_calibration")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[201, 202, 203])
    ap.add_argument("--placements", type=int, default=9, help="placements simulated per seed")
    ap.add_argument("--counts", type=int, nargs="+", default=[3, 6, 9], help="N of the joint solves")
    ap.add_argument("--heights", type=float, nargs="+", default=[0.0],
                    help="board heights above the floor, cycled over the placements (default: all on the floor)")
    ap.add_argument("--keep", type=Path, help="keep the simulated folders here")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    work = args.keep or Path(tempfile.mkdtemp(prefix="room_bench_"))
    all_rows = []
    try:
        for seed in args.seeds:
            rows = run_seed(seed, args.placements, work, [c for c in args.counts if c <= args.placements],
                            args.heights)
            for r in rows:
                r["seed"] = seed
            all_rows += rows
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    keys = ["cam_mm", "cam_deg", "head_rms_mm", "head_max_mm", "pred_rms_mm"]
    print("| case | intrinsics | camera mm | camera deg | head-height RMS mm | head-height max mm | predicted RMS mm |")
    print("|---|---|---|---|---|---|---|")
    cases = list(dict.fromkeys((str(r["case"]), str(r["intrinsics"])) for r in all_rows))
    for case, intr in cases:
        sel = [r for r in all_rows if r["case"] == case and r["intrinsics"] == intr]
        med = [float(np.median([float(r[k]) for r in sel])) for k in keys]  # type: ignore[arg-type]
        print(f"| {case} | {intr} | {med[0]:.1f} | {med[1]:.3f} | {med[2]:.2f} | {med[3]:.2f} | {med[4]:.2f} |")
    print(f"\n(medians over seeds {args.seeds}; per seed:)")
    for r in all_rows:
        print(f"  seed {r['seed']} {r['case']:22s} {r['intrinsics']:9s} cam {r['cam_mm']:6.1f} mm "
              f"{r['cam_deg']:.3f} deg"
              f"  head {r['head_rms_mm']:6.2f} RMS {r['head_max_mm']:6.2f} max  predicted {r['pred_rms_mm']:.2f}")


if __name__ == "__main__":
    main()
