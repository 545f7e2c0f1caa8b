"""The simulator's uneven floor under the floor-board placements (floor_placements.flatness_sigma_m, tilt_sigma_deg)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

from calibration.room import RigidTransform, rotation_from_rpy
from rig.sim.config import build_config
from rig.sim.session import simulate_calibration, uneven_floor


def test_uneven_floor_draws_the_stated_spread() -> None:
    rng = np.random.default_rng(3)
    floor = RigidTransform(rotation_from_rpy(0.0, 0.0, 0.3), np.array([1.0, 2.0, 0.0]))
    stand = RigidTransform(rotation_from_rpy(0.0, 0.0, -0.2), np.array([1.5, 1.0, 1.7]))
    tilts, dz_floor, dz_stand = [], [], []
    for _ in range(2000):
        Tf, Ts = uneven_floor(floor, rng, 0.001, 0.1), uneven_floor(stand, rng, 0.001, 0.1)
        # The board's normal leans by the tilt; its yaw and x-y stay the tape's.
        tilts.append(math.degrees(math.acos(min(1.0, float(Tf.rotation[2, 2])))))
        dz_floor.append(Tf.translation_m[2])
        dz_stand.append(Ts.translation_m[2] - 1.7)
        assert np.allclose(Tf.translation_m[:2], [1.0, 2.0]) and np.allclose(Ts.translation_m[:2], [1.5, 1.0])
    # Two independent N(0, 0.1 deg) tilts: the normal's lean is Rayleigh, RMS 0.1 * sqrt(2) deg.
    assert abs(math.sqrt(np.mean(np.square(tilts))) - 0.1 * math.sqrt(2)) < 0.01
    assert abs(float(np.std(dz_floor)) - 0.001) < 1e-4
    assert np.allclose(dz_stand, 0.0)  # a stand's height error is the tape's, drawn with the pose file
    assert np.array_equal(uneven_floor(floor, rng, 0.0, 0.0).rotation, floor.rotation)


def test_uneven_floor_moves_the_truth_not_the_tape(tmp_path: Path) -> None:
    def sim(name: str, **flat: float) -> Path:
        cfg = build_config("tiny", overrides={"seed": 33, "floor_placements": {"count": 3, **flat}})
        return simulate_calibration(tmp_path / name, cfg)

    level, uneven = sim("level"), sim("uneven", flatness_sigma_m=0.001, tilt_sigma_deg=0.1)
    for k in (1, 2, 3):
        pose = f"calibration/floor_placements/placement{k:02d}_pose.yaml"
        assert (level / pose).read_bytes() == (uneven / pose).read_bytes()  # the tape's draws are the same
    truth = [yaml.safe_load((s / "truth" / "floor_placements.yaml").read_text()) for s in (level, uneven)]
    assert truth[1]["tilt_sigma_deg"] == 0.1 and truth[0]["tilt_sigma_deg"] == 0.0
    for a, b in zip(truth[0]["placements"], truth[1]["placements"], strict=True):
        Ra, Rb = np.array(a["board_to_room"]["rotation"]), np.array(b["board_to_room"]["rotation"])
        lean = math.degrees(math.acos(min(1.0, float(Rb[2, 2]))))
        assert Ra[2, 2] == 1.0 and 0.0 < lean < 0.6
