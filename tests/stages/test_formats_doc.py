"""docs/formats.md names every key, column and file the writers add to the fixed formats (and so stays current)."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

import scipy.io

DOC = Path(__file__).resolve().parents[2] / "docs" / "formats.md"


def documented_names() -> set[str]:
    """Every identifier written in backticks in docs/formats.md."""
    names: set[str] = set()
    for code in re.findall(r"`([^`]+)`", DOC.read_text(encoding="utf-8")):
        names.update(re.findall(r"[A-Za-z_][A-Za-z0-9_.]*", code))
    return names


def keys(data: Any, depth: int) -> set[str]:
    """The mapping keys of ``data`` down to ``depth`` levels (lists of mappings looked into)."""
    out: set[str] = set()
    if depth == 0:
        return out
    if isinstance(data, dict):
        for key, value in data.items():
            out.add(key)
            out |= keys(value, depth - 1)
    elif isinstance(data, list):
        for item in data[:1]:
            out |= keys(item, depth)
    return out


# The contract's own names (contracts.md), which docs/formats.md need not repeat.
CONTRACT = {"wall", "ceiling", "fps", "frames", "pulse_onsets", "ceiling_frame_of_wall_frame", "scale", "offset",
            "route", "map_size"}


def missing(found: set[str]) -> list[str]:
    names = documented_names() | CONTRACT
    return sorted(k for k in found if k not in names and not k.endswith((".npy", ".mat")))


def test_track_csv_columns_are_documented(processed_example: tuple[Path, Path]) -> None:
    session, _ = processed_example
    with (session / "processed" / "take01" / "track.csv").open(newline="") as f:
        header = next(csv.reader(f))
    assert header[:7] == ["frame", "x_m", "y_m", "z_m", "valid", "markers", "reproj_px"]
    assert missing(set(header[7:])) == []


def test_sync_json_keys_are_documented(processed_example: tuple[Path, Path]) -> None:
    session, _ = processed_example
    sync = json.loads((session / "processed" / "take01" / "sync.json").read_text())
    found = keys({k: v for k, v in sync.items() if k != "settings"}, 2)  # settings: the sync config's own names
    assert missing(found) == []


def test_manifest_and_route_keys_are_documented(processed_example: tuple[Path, Path]) -> None:
    _, dataset = processed_example
    manifest = json.loads((dataset / "manifest.json").read_text())
    found = set(manifest) | keys(manifest["clips"], 1) | keys(manifest["takes"], 1) | keys(manifest["run"], 1)
    found |= keys(manifest["clips"][0]["label_error_mm"], 2) | keys(manifest["takes"][0]["recording"], 1)
    assert missing(found) == []
    route = scipy.io.loadmat(str(dataset / "real-shot" / "0000" / "route.mat"))
    assert missing({k for k in route if not k.startswith("__")}) == []
