"""A session's calibration map is made once per process for the same calibration, and again for any other."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from rig.package.budget import session_calibration_map
from rig.session.manifest import load_session


def test_the_takes_of_a_session_share_one_map_until_its_calibration_changes(example_session: Path,
                                                                           tmp_path: Path) -> None:
    session = tmp_path / "session"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("raw", "processed"))
    (session / "raw").symlink_to(example_session / "raw")
    sess = load_session(session)
    first = session_calibration_map(sess, 1.70)
    assert first is not None
    assert session_calibration_map(load_session(session), 1.70) is first  # another take: the same map
    with pytest.raises(ValueError, match="read-only"):
        first.var_m2["tracker"][0, 0] = 0.0  # shared: changing it would change every take's budget
    assert session_calibration_map(sess, 1.60) is not first  # another subject's head height
    # The camera's focal length edited (the file rewritten): the map is made again, and differs.
    info = session / "calibration" / "ceiling_camera_info.yaml"
    text = info.read_text()
    fx = text.split("data: [")[1].split(",")[0]
    info.write_text(text.replace(f"data: [{fx},", f"data: [{float(fx) * 1.1!r},", 1))
    again = session_calibration_map(load_session(session), 1.70)
    assert again is not None and again is not first
    assert not np.allclose(again.var_m2["tracker"], first.var_m2["tracker"])
