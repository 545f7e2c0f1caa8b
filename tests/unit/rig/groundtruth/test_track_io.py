"""The track CSV reader on files that are not track CSVs: a ConfigError naming the file, not a UnicodeDecodeError."""

from __future__ import annotations

from pathlib import Path

import pytest

from nlos_core.errors import ConfigError
from rig.groundtruth.io import load_track_csv


def test_binary_and_nul_track_csvs_name_the_file(tmp_path: Path) -> None:
    binary = tmp_path / "track.csv"
    binary.write_bytes(b"\x89HDF\r\n\x1a\n\x00\x00\xff\xfe" * 100)
    with pytest.raises(ConfigError, match=r"track\.csv: is not a track CSV: not UTF-8 text \(byte 0"):
        load_track_csv(binary)
    nul = tmp_path / "nul.csv"
    nul.write_text("frame,x_m,y_m,z_m,valid,markers,reproj_px\n0,\0,1,1,1,4,0.1\n")
    with pytest.raises(ConfigError, match=r"nul\.csv: row 2: expected numbers"):
        load_track_csv(nul)
    good = tmp_path / "good.csv"
    good.write_text("frame,x_m,y_m,z_m,valid,markers,reproj_px,extra\n0,1.0,2.0,1.7,1,4,0.1,x\n1,,,,0,0,,\n")
    track = load_track_csv(good)
    assert track.valid.tolist() == [True, False]
