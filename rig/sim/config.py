"""Configuration of the simulator: one frozen dataclass per concern, presets, strict loading."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nlos_core.config import (
    apply_overrides,
    check,
    load_dataclass,
    merge,
    non_negative,
    positive,
    read_yaml_mapping,
)
from nlos_core.errors import ConfigError
from rig.sim.ceiling import CeilingConfig
from rig.sim.led import PulseLightConfig
from rig.sim.walker import WalkerConfig
from rig.sim.wall import WallConfig


@dataclass(frozen=True)
class TimingConfig:
    """When things happen in a take, and how the two recordings' clocks disagree."""

    lead_in_s: float = field(default=1.0, metadata=positive())
    walk_s: float = field(default=12.0, metadata=positive())
    tail_s: float = field(default=0.8, metadata=positive())
    pulse_s: float = field(default=0.2, metadata=positive())
    pulses_per_mark: int = field(default=1, metadata=check(lambda v: 1 <= v <= 10, "1..10"))
    # Pulse + gap = 0.413 s: a third of a frame's phase apart at 25 fps, 0.4 at 30, 0.67 at 50, 0.8 at
    # 60, so that the pulses of a train do not all land at the same phase of the frames.
    train_gap_s: float = field(default=0.213, metadata=positive())
    start_spread_s: float = field(default=1.5, metadata=non_negative())
    max_drift_ppm: float = field(default=200.0, metadata=non_negative())
    host_latency_s: float = field(default=0.012, metadata=non_negative())


@dataclass(frozen=True)
class BoardConfig:
    """The head board: four markers at the corners of a square."""

    dictionary: str = "DICT_4X4_50"
    marker_length_m: float = field(default=0.10, metadata=positive())
    spacing_m: float = field(default=0.20, metadata=positive())

    def __post_init__(self) -> None:
        if self.spacing_m <= self.marker_length_m:
            raise ValueError(f"spacing_m ({self.spacing_m}) must exceed marker_length_m ({self.marker_length_m})")


@dataclass(frozen=True)
class FloorPlacementConfig:
    """More floor-board images for the joint room calibration: the board moved over the floor, its pose measured.

    ``count`` placements spread over the walking area (a jittered grid, each board wholly in view), each written
    as ``calibration/floor_placements/placementNN.png`` with ``placementNN_pose.yaml``, whose pose is the true
    one plus tape-measure noise (``sigma_m`` on x and y, ``sigma_deg`` on the yaw; the floor is flat and level);
    the true poses go to ``truth/floor_placements.yaml``. 0 (the default; the example preset has 6): none, the
    single floor_board.png only.
    ``heights_m``: the board's height above the floor, cycled over the placements (a board on a table or stand of
    measured height, level: it tells the focal length from the camera's height, which floor boards cannot).
    ``flatness_sigma_m``, ``tilt_sigma_deg``: how far the floor is from flat and level where a board lies, drawn
    per placement into its true pose (a floor board's z off 0 by N(0, flatness_sigma_m); every board tilted
    about room x and y by N(0, tilt_sigma_deg) each, a stand's top as levelled by eye) while its pose file says
    level at the nominal height, as a tape measures it. 0 (the default): flat and level, as before; the joint
    solve's priors (calibration.room_joint.JointConfig floor_sigma_m 1 mm, floor_tilt_sigma_deg 0.1 deg) are
    what a lab's floor is assumed to be, and a benchmark of the budget sets these to match them.
    """

    count: int = field(default=0, metadata=check(lambda v: 0 <= v <= 50, "0..50"))
    heights_m: tuple[float, ...] = field(default=(0.0,), metadata=check(
        lambda v: len(v) >= 1 and all(0.0 <= h <= 2.0 for h in v), "one or more heights 0..2 m"))
    sigma_m: float = field(default=0.002, metadata=non_negative())
    sigma_deg: float = field(default=0.3, metadata=non_negative())
    flatness_sigma_m: float = field(default=0.0, metadata=non_negative())
    tilt_sigma_deg: float = field(default=0.0, metadata=non_negative())


@dataclass(frozen=True)
class SimConfig:
    """Everything ``rig simulate`` needs; saved beside its output as truth/sim_config.yaml."""

    seed: int = 0
    # The session's name in session.yaml; "" (the default): the output folder's name, as `rig init` names a
    # session, so that sessions simulated into different folders can be processed together.
    name: str = ""
    room_size_m: tuple[float, float] = field(default=(4.0, 3.0),
                                             metadata=check(lambda v: min(v) > 1.0, "[W, D] both > 1 m"))
    takes: int = field(default=1, metadata=check(lambda v: 1 <= v <= 100, "1..100 takes"))
    subject: str = "sim-subject"
    outfits: tuple[str, ...] = ("dark-jacket", "white-shirt", "red-sweater", "blue-coat")
    head_board: BoardConfig = field(default_factory=BoardConfig)
    walker: WalkerConfig = field(default_factory=WalkerConfig)
    ceiling: CeilingConfig = field(default_factory=CeilingConfig)
    wall: WallConfig = field(default_factory=WallConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    pulse_light: PulseLightConfig = field(default_factory=PulseLightConfig)
    charuco_frames: int = field(default=40, metadata=non_negative())
    floor_placements: FloorPlacementConfig = field(default_factory=FloorPlacementConfig)


#: Named starting points; each is a partial SimConfig mapping applied over the defaults.
PRESETS: dict[str, dict[str, Any]] = {
    # Realistic defaults: 960x720 ceiling at 30 fps, 320x240 wall at 25 fps, lossless.
    "default": {},
    # Seconds to write: for tests. Small room so 640x480 still resolves the markers.
    "tiny": {
        "room_size_m": [3.0, 2.5],
        "ceiling": {"width_px": 640, "height_px": 480},
        "wall": {"width_px": 128, "height_px": 96},
        "timing": {"walk_s": 3.0, "lead_in_s": 0.6, "tail_s": 0.5, "start_spread_s": 0.6},
        "charuco_frames": 0,
    },
    # The bundled example session: one take long enough for a 250-frame clip, small on disk.
    "example": {
        "name": "example",
        "room_size_m": [3.0, 2.5],
        # Trains of three pulses at each mark (the ceiling's 0.35 shutter leaves gaps between frames), a walk
        # long enough for a 250-frame clip between the marks, and hands over the board often enough to test
        # the marker policy.
        "ceiling": {"width_px": 800, "height_px": 600, "fps": 25.0, "codec": "MJPG", "occlusions_per_min": 12.0},
        "wall": {"width_px": 160, "height_px": 120},
        "timing": {"walk_s": 11.8, "lead_in_s": 0.8, "tail_s": 0.6, "start_spread_s": 0.8, "pulses_per_mark": 3},
        "charuco_frames": 30,
        # Six tape-measured floor-board placements for the joint room calibration (rig calibrate room --placement).
        "floor_placements": {"count": 6},
    },
}


def build_config(preset: str = "default", file: Path | None = None, overrides: dict[str, Any] | None = None, *,
                 assignments: Mapping[str, Any] | None = None, assignments_source: str = "--set") -> SimConfig:
    """Preset < a YAML file < ``overrides`` (a nested mapping, from code) < ``assignments`` (dotted keys, e.g.
    ``--set`` from the command line), validated strictly.

    A mistake in the file names the file; one in ``assignments`` names ``assignments_source`` and the key.
    """
    if preset not in PRESETS:
        raise ConfigError("--preset", "", f"unknown preset {preset!r} (expected one of {', '.join(PRESETS)})")
    data = merge({}, PRESETS[preset])
    source: str | Path = f"preset {preset}"
    if file is not None:
        data = merge(data, read_yaml_mapping(file))
        source = file
    if overrides:
        data = merge(data, overrides)
    if not assignments:
        return load_dataclass(SimConfig, data, source)
    load_dataclass(SimConfig, data, source)  # checked first on its own, so that its mistakes name the file
    return load_dataclass(SimConfig, apply_overrides(data, assignments, assignments_source), assignments_source)

