"""The set-up check end to end: a simulated 5 x 3.5 m room whose ceiling camera cannot measure the head board
(``rig process`` would end with no clip), and ``rig check`` warning about it (the example session passes: test_cli)."""

from __future__ import annotations

from pathlib import Path

from tests.conftest import ManifestEditor
from tests.e2e.test_cli import rig


def test_check_warns_about_a_room_too_large_for_the_ceiling_camera(tmp_path: Path,
                                                                   edit_manifest: ManifestEditor) -> None:
    session = tmp_path / "big"
    made = rig("simulate", str(session), "--preset", "tiny", "--walk-s", "1", "-q", "--set", "room_size_m=[5, 3.5]",
               "--set", "ceiling.width_px=320", "--set", "ceiling.height_px=240",
               "--set", "wall.width_px=64", "--set", "wall.height_px=48")
    assert made.returncode == 0, made.stderr
    out = rig("check", str(session), "-q")
    assert out.returncode == 0 and "Traceback" not in out.stdout + out.stderr  # warnings only
    lines = [line for line in out.stdout.splitlines() if line.lstrip().startswith("warning")]
    markers = [line for line in lines if "session.yaml: boards.head:" in line]
    assert len(markers) == 1, out.stdout
    assert "the head board's markers (100 mm) are" in markers[0] and "smaller than the 15.0 px" in markers[0]
    assert "calibration/room.yaml" in markers[0] and "320x240" in markers[0]

    # The walking area out to the walls and a tall subject: the area's edges leave the camera's view.
    edit_manifest(session, lambda d: d.update(walking_area_m=[0.0, 0.0, 5.0, 3.5],
                                              subjects={"sim-subject": {"head_height_m": 2.2}}))
    out = rig("check", str(session), "-q")
    view = [line for line in out.stdout.splitlines() if "session.yaml: walking_area_m:" in line]
    assert out.returncode == 0 and len(view) == 1, out.stdout
    assert "of the walking area [0.00, 0.00, 5.00, 3.50] m at head height 2.2 m is outside the ceiling camera's view" \
           in view[0]
    for side in ("x0 side (x = 0 m)", "y0 side (y = 0 m)", "x1 side (x = 5 m)", "y1 side (y = 3.5 m)"):
        assert side in view[0]
    assert "calibration/room.yaml" in view[0] and "head height 2.2 m: sim-subject" in view[0]
    assert "make walking_area_m smaller (e.g. [" in view[0]

