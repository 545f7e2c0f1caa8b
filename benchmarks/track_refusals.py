"""Why `rig track` leaves frames of a simulated take unmeasured: each refused model fit's gates, against the truth.

    python benchmarks/track_refusals.py SESSION [--take take01] [--out /tmp/track_refusals]

Tracks the take as benchmarks/track_accuracy.py does (the default policy, the shutter from session.yaml) and
records every model fit the tracker judges: its residuals, x-y standard error, jump and turn from the
prediction, defocus, the frames since the last pose, and which of TrackConfig's gates it failed (the gates'
arithmetic repeated here, to name them; the tracker's own verdict is recorded too and must agree). Each
refused fit's x-y error against the simulator's truth says whether the gate refused a right fit or caught a
wrong one. Frames without a judged fit (no pose for more than ``model_max_gap`` frames, a cascade after
refusals; or a fit that made no pose: screened, the board not wholly inside) are counted apart. The truth's
heading change at each frame (deg/frame) shows the walker's turn there.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from bench_common import take_truth, track_take

from calibration.board_model import ModelFit
from calibration.room import RigidTransform
from rig.groundtruth import track as track_mod
from rig.groundtruth.io import load_track_csv
from rig.groundtruth.track import TrackConfig


def gates(tracker: track_mod.BoardTracker, fit: ModelFit, T_pred: RigidTransform, gap: int, looser: float
          ) -> dict[str, Any]:
    """The values BoardTracker judges a fit by (``judge_fit``), the names of the gates it fails, and where it put the
    board."""
    assert fit.T_cam_from_board is not None
    judged = asdict(tracker.judge_fit(fit, T_pred, gap, looser))
    T_room = tracker.room.T_room_from_cam.compose(fit.T_cam_from_board)
    return {**judged, "failed": list(judged["failed"]), "gap": gap, "looser": looser,
            "xy_m": T_room.translation_m[:2].tolist()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path)
    ap.add_argument("--take", default="take01")
    ap.add_argument("--out", type=Path, default=Path("/tmp/track_refusals"))
    ap.add_argument("--accepted", action="store_true", help="also print the accepted fits (after the refused ones)")
    args = ap.parse_args()
    session, out = args.session, args.out
    out.mkdir(parents=True, exist_ok=True)
    judged: dict[int, dict[str, Any]] = {}
    original = track_mod.BoardTracker._fit_ok

    def recording(self: track_mod.BoardTracker, fit: ModelFit, T_pred: RigidTransform, gap: int, looser: float
                  ) -> bool:
        info = gates(self, fit, T_pred, gap, looser)
        ok = original(self, fit, T_pred, gap, looser)
        info["ok"] = bool(ok)
        judged[self._frame] = info  # the last judgement of the frame (a refinement's comes first)
        return ok

    track_mod.BoardTracker._fit_ok = recording  # type: ignore[method-assign]
    try:
        summary = track_take(session, args.take, TrackConfig(), out / f"{session.name}_{args.take}.csv")
    finally:
        track_mod.BoardTracker._fit_ok = original  # type: ignore[method-assign]
    track = load_track_csv(summary.csv_path)
    truth, xy_true, clear = take_truth(session, args.take)
    turn_true = np.r_[0.0, np.abs(np.degrees(np.diff(np.unwrap([float(r["yaw_rad"]) for r in truth]))))]
    rows: list[dict[str, Any]] = []
    causes: Counter[str] = Counter()
    right_refused = wrong_caught = 0
    unfitted = 0
    for i in np.flatnonzero(clear & ~track.valid):
        info = judged.get(int(i))
        if info is None or info["ok"]:
            unfitted += 1  # no fit judged (a cascade: no pose for too long), or judged fine and then not taken
            causes["no fit judged (gap, or the fit made no pose)" if info is None else "other"] += 1
            rows.append({"frame": int(i), "fit": None, "turn_true_deg": float(turn_true[i])})
            continue
        err_mm = 1000.0 * float(np.linalg.norm(np.array(info["xy_m"]) - xy_true[i]))
        causes[",".join(info["failed"]) or "?"] += 1
        right_refused += err_mm <= 3.0
        wrong_caught += err_mm > 3.0
        rows.append({"frame": int(i), "err_mm": err_mm, "turn_true_deg": float(turn_true[i]), **info})
    agree = all(bool(v["failed"]) != v["ok"] for v in judged.values())
    print(json.dumps({"session": str(session), "non_occluded": int(clear.sum()),
                      "measured": int(np.sum(track.valid & clear)), "refused_or_unfitted": len(rows),
                      "causes": dict(causes), "refused_fits_within_3mm": right_refused,
                      "refused_fits_over_3mm": wrong_caught, "unfitted": unfitted,
                      "gate_names_agree_with_tracker": agree}))
    for r in rows:
        print(json.dumps(r))
    if args.accepted:
        for k, info in sorted(judged.items()):
            if info["ok"]:
                err_mm = 1000.0 * float(np.linalg.norm(np.array(info["xy_m"]) - xy_true[k]))
                print(json.dumps({"frame": k, "accepted": True, "err_mm": err_mm, **info}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
