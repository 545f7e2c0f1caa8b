"""``rig calibrate room`` with several sources: a tiny simulated session's tape-measured floor-board placements."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration.camera import load_camera_info
from calibration.room import RigidTransform, load_room, load_transform, save_transform
from calibration.room_joint import head_height_error_mm
from rig.cli import main
from rig.sim.config import build_config
from rig.sim.session import simulate_calibration


@pytest.fixture(scope="module")
def sim_cal(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Calibration inputs of a tiny simulated session (seed 31) with 3 tape-measured placements (no takes)."""
    cfg = build_config("tiny", overrides={"seed": 31, "floor_placements": {"count": 3}})
    return simulate_calibration(tmp_path_factory.mktemp("joint") / "s", cfg)


def run(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    code = main(["calibrate", "room", *map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


def joint_args(cal: Path, poses: dict[int, Path] | None = None) -> list[str]:
    """The legacy floor_board.png with its pose file, and the 3 placements (pose files replaceable)."""
    args = [str(cal / "floor_board.png"), "--board-pose", str(cal / "floor_board_pose.yaml"),
            "--intrinsics", str(cal / "ceiling_camera_info.yaml"), "--board", str(cal / "floor_board.yaml"),
            "--room-size", "3", "2.5", "--no-plot"]
    for k in (1, 2, 3):
        pose = (poses or {}).get(k, cal / "floor_placements" / f"placement{k:02d}_pose.yaml")
        args += ["--placement", str(cal / "floor_placements" / f"placement{k:02d}.png"), str(pose)]
    return args


def head_error_mm(sim: Path, room_yaml: Path, intrinsics: Path | None = None) -> float:
    """Head-height RMS error (mm) of room_yaml's pose (with ``intrinsics``, default the true ones) against the truth."""
    cam = load_camera_info(sim / "truth" / "ceiling_camera_info.yaml")
    cam_est = load_camera_info(intrinsics) if intrinsics is not None else cam
    T_true = load_room(sim / "truth" / "room.yaml").T_room_from_cam
    heads = np.array([[x, y, 1.7] for x in np.linspace(0.4, 2.6, 5) for y in np.linspace(0.4, 2.1, 4)])
    return float(np.sqrt(np.mean(head_height_error_mm(cam, T_true, cam_est, load_room(room_yaml).T_room_from_cam,
                                                      heads) ** 2)))


def test_several_sources(sim_cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal, out = sim_cal / "calibration", tmp_path / "room.yaml"
    code, stdout, stderr = run(capsys, *joint_args(cal), "--out", out, "--head-board", cal / "head_board.yaml")
    assert code == 0, stderr
    assert "Traceback" not in stdout + stderr
    assert "joint: 4 placement(s)" in stdout and "expected head-height error" in stdout and "next" in stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["room.yaml"]
    room = load_room(out)  # every reader's loader takes the extra keys
    assert room.room_size_m == (3.0, 2.5)
    assert head_error_mm(sim_cal, out) < 5.0
    data = yaml.safe_load(out.read_text())
    assert {"room_size_m", "camera_to_room"} <= set(data) and set(data["camera_to_room"]) == {"rotation",
                                                                                                "translation_m"}
    C = np.array(data["camera_to_room_covariance"])
    assert C.shape == (6, 6) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    src = data["sources"]
    assert len(src["placements"]) == 4 and src["placements_rejected"] == []
    assert all(p["image_digest"].startswith("sha256:") and p["pose_digest"].startswith("sha256:")
               for p in src["placements"])
    per = data["residuals"]["per_source"]
    assert [r["name"] for r in per] == [p["image"] for p in src["placements"]]
    assert all(r["rms_px"] < 0.5 and "deviation_from_measured_mm" in r for r in per)
    assert data["method"] == "joint" and data["expected_head_error_mm"]["rms"] > 0
    assert {"x_m", "y_m", "expected_rms_mm"} <= set(data["next_placement"])
    check = data["setup_check"]  # the set-up check the head board asked for, as printed
    assert check["heights"][0]["fraction_in_view"] > 0 and check["warnings"] == [
        line.split("warning: ", 1)[1] for line in stdout.splitlines() if "warning: " in line and "walking" in line]


def test_wrong_placement_is_rejected_and_named(sim_cal: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    cal, out = sim_cal / "calibration", tmp_path / "out" / "room.yaml"
    T = load_transform(cal / "floor_placements" / "placement02_pose.yaml", "board_to_room")
    bad = tmp_path / "placement02_pose.yaml"
    save_transform(bad, "board_to_room", RigidTransform(T.rotation, T.translation_m + np.array([0.05, 0.0, 0.0])))
    code, stdout, stderr = run(capsys, *joint_args(cal, {2: bad}), "--out", out)
    assert code == 0, stderr
    image = str(cal / "floor_placements" / "placement02.png")
    assert f"REJECTED     {image}" in stdout and "disagrees" in stdout
    data = yaml.safe_load(out.read_text())
    assert data["sources"]["placements_rejected"] == [image]
    assert image not in data["sources"]["placements_used"] and len(data["sources"]["placements_used"]) == 3
    row = next(r for r in data["residuals"]["per_source"] if r["name"] == image)
    assert row["used"] is False and "disagrees" in row["rejected_because"]
    assert head_error_mm(sim_cal, out) < 10.0  # three sources left, two of them tape-measured


def test_bad_pose_file_is_one_clear_line(sim_cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal, out = sim_cal / "calibration", tmp_path / "room.yaml"
    bad = tmp_path / "pose.yaml"
    bad.write_text("board_to_room:\n  rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n  translation_m: [1.0, abc, 0]\n")
    code, stdout, stderr = run(capsys, *joint_args(cal, {3: bad}), "--out", out)
    assert code != 0
    assert "Traceback" not in stdout + stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and str(bad) in lines[0] and "board_to_room.translation_m" in lines[0], stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["pose.yaml"]


def test_refine_intrinsics_writes_them_apart(sim_cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal, out, cam_out = sim_cal / "calibration", tmp_path / "room.yaml", tmp_path / "refined.yaml"
    code, _, stderr = run(capsys, *joint_args(cal), "--out", out, "--refine-intrinsics")
    assert code == 2 and "--intrinsics-out" in stderr and not out.exists()
    code, stdout, stderr = run(capsys, *joint_args(cal), "--out", out, "--refine-intrinsics", "--intrinsics-out",
                               cam_out)
    assert code == 0, stderr
    assert f"refined, written to {cam_out}" in stdout
    assert "every source lies at one height" in stdout  # floor boards alone cannot fix the focal length
    refined, given = load_camera_info(cam_out), load_camera_info(cal / "ceiling_camera_info.yaml")
    assert np.allclose(refined.K, given.K, rtol=0.01) and refined.size == given.size
    cov = refined.extra["intrinsics_covariance"]
    assert cov["names"][:4] == ["fx", "fy", "cx", "cy"] and np.array(cov["matrix"]).shape == (9, 9)
    assert yaml.safe_load(out.read_text())["intrinsics"] == str(cam_out)
    assert head_error_mm(sim_cal, out, cam_out) < 10.0
