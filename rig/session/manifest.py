"""The session manifest (``session.yaml``): what a capture session holds and where.

A session is a folder::

    SESSION/
      session.yaml              this manifest
      calibration/              board YAMLs, ceiling camera_info, room.yaml, ChArUco video, ...
      raw/<take>/               wall and ceiling videos and their per-frame timestamps

Every path in the manifest is relative to the session folder (absolute paths are allowed).
:func:`load_session` validates the structure and that every referenced file exists, and fails
with a :class:`~nlos_core.errors.ConfigError` naming the file, the key and what was expected.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from nlos_core.config import Check, check, load_dataclass, non_negative, positive, read_yaml_mapping
from nlos_core.errors import ConfigError

MANIFEST_NAME = "session.yaml"
FORMAT_VERSION = 1
CODECS = ("FFV1", "MJPG", "mp4v", "RAW")
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
NAME_RULE = "a name of letters, digits, '_', '-' or '.' that starts with a letter or digit (no spaces or slashes)"
"""What :data:`NAME_PATTERN` allows, for messages: take and session names become folder and file names."""

FPS_TOLERANCE = 0.01
"""Largest relative difference between a video's frame rate and the manifest's ``fps`` (rig check, rig process)."""

WALKING_MARGIN_M = 0.4
"""How far the default walking area keeps from the room's walls, m (the simulated walker keeps the same margin)."""

DEFAULT_HEAD_HEIGHT_M = 1.7
"""Head-board height above the floor of a subject with no ``subjects.<name>.head_height_m``, m."""


def default_walking_area_m(room_size_m: tuple[float, float]) -> tuple[float, float, float, float]:
    """``(W, D)`` m -> ``(x0, y0, x1, y1)`` m: the room less :data:`WALKING_MARGIN_M` on every side.

    A room too small for that margin (under 0.8 m a side) keeps its whole extent on that axis.
    """
    W, D = room_size_m
    mx = WALKING_MARGIN_M if W > 2 * WALKING_MARGIN_M else 0.0
    my = WALKING_MARGIN_M if D > 2 * WALKING_MARGIN_M else 0.0
    return (mx, my, W - mx, D - my)


def fps_agrees(manifest_fps: float, video_fps: float) -> bool:
    """Whether a video's frame rate is the manifest's, within :data:`FPS_TOLERANCE`."""
    return abs(video_fps - manifest_fps) <= FPS_TOLERANCE * manifest_fps


def _finite_positive(what: str) -> dict[str, Check]:
    # YAML reads `.inf` and `1.0e+400` as infinity, which is > 0 but no frame rate or length.
    return check(lambda v: math.isfinite(v) and v > 0, what)


def _roi_ok(v: tuple[int, int, int, int]) -> bool:
    return v[0] >= 0 and v[1] >= 0 and v[2] > 0 and v[3] > 0


@dataclass(frozen=True)
class CameraSettings:
    """Fixed exposure settings applied to the camera (None: leave the device's value)."""

    auto_exposure: bool = False
    exposure_ms: float | None = field(default=None, metadata=_finite_positive("an exposure > 0 ms (finite)"))
    gain: float | None = field(default=None, metadata=non_negative())
    white_balance_k: float | None = field(default=None, metadata=check(lambda v: 1000 <= v <= 15000,
                                                                         "a colour temperature 1000..15000 K"))
    autofocus: bool = False
    focus: float | None = field(default=None, metadata=non_negative())


@dataclass(frozen=True)
class WallCrop:
    """The wall region that packaging crops: a square ``[x, y, size]`` or a quadrilateral."""

    square_px: tuple[int, int, int] | None = field(
        default=None, metadata=check(lambda v: v[0] >= 0 and v[1] >= 0 and v[2] > 0, "[x >= 0, y >= 0, size > 0]"))
    quad_px: tuple[tuple[float, float], tuple[float, float], tuple[float, float], tuple[float, float]] | None = None

    def __post_init__(self) -> None:
        if self.square_px is not None and self.quad_px is not None:
            raise ValueError("give either square_px or quad_px, not both")


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig (``cameras.wall`` or ``cameras.ceiling``)."""

    source: int | str
    fps: float = field(metadata=_finite_positive("a frame rate > 0 (finite)"))
    resolution: tuple[int, int] = field(metadata=check(lambda v: v[0] > 0 and v[1] > 0, "[width > 0, height > 0]"))
    codec: Literal["FFV1", "MJPG", "mp4v", "RAW"] = "FFV1"
    pixel_format: str | None = None
    settings: CameraSettings = field(default_factory=CameraSettings)
    allow_auto_exposure: bool = False
    pulse_roi_px: tuple[int, int, int, int] | None = field(
        default=None, metadata=check(_roi_ok, "[x, y, w > 0, h > 0]"))
    rolling_shutter_readout: float = field(default=0.0, metadata=check(lambda v: 0 <= v < 1,
                                                                        "a fraction of the frame period in [0, 1)"))
    crop: WallCrop | None = None


@dataclass(frozen=True)
class Cameras:
    wall: CameraSpec
    ceiling: CameraSpec


@dataclass(frozen=True)
class Boards:
    head: Path
    floor: Path | None = None
    charuco: Path | None = None


@dataclass(frozen=True)
class CalibrationFiles:
    """Calibration results and their inputs; each is optional until the session is calibrated."""

    ceiling_intrinsics: Path | None = None
    room: Path | None = None
    charuco_video: Path | None = None
    floor_image: Path | None = None
    floor_board_pose: Path | None = None


@dataclass(frozen=True)
class PulseLight:
    port: str = "/dev/ttyACM0"
    baud: int = field(default=115200, metadata=positive())
    pulse_s: float = field(default=0.2, metadata=_finite_positive("a pulse length > 0 s (finite)"))
    gap_s: float = field(default=1.0, metadata=check(lambda v: 0 <= v < math.inf, "a gap >= 0 s (finite)"))
    pulses: int = field(default=1, metadata=check(lambda v: 1 <= v <= 10, "1..10 pulses at each start and stop mark"))


def _area_ok(v: tuple[float, float, float, float]) -> bool:
    return all(math.isfinite(x) for x in v) and v[0] < v[2] and v[1] < v[3]


@dataclass(frozen=True)
class Subject:
    """One person who carries the head board (``subjects.<name>`` in session.yaml)."""

    head_height_m: float = field(default=DEFAULT_HEAD_HEIGHT_M, metadata=check(
        lambda v: math.isfinite(v) and 0.3 <= v <= 2.5, "the head board's height above the floor, 0.3..2.5 m"))
    notes: str = ""


@dataclass(frozen=True)
class Quality:
    """What a take's labels must reach (``quality`` in session.yaml); a take whose error budget exceeds it is
    flagged by ``rig check`` and in the dataset's manifest."""

    max_route_error_mm: float = field(default=5.0, metadata=_finite_positive("a route error > 0 mm (finite)"))


@dataclass(frozen=True)
class Take:
    """One recorded take: its videos and (where recorded live) per-frame timestamps."""

    name: str = field(metadata=check(lambda v: bool(NAME_PATTERN.match(v)), NAME_RULE))
    wall: Path
    ceiling: Path
    wall_timestamps: Path | None = None
    ceiling_timestamps: Path | None = None
    subject: str | None = None
    outfit: str | None = None
    notes: str = ""
    exclude: str | None = field(default=None, metadata=check(lambda v: bool(v.strip()),
                                                             "the reason the take is left out of datasets"))


@dataclass(frozen=True)
class Session:
    """A loaded, validated ``session.yaml``; ``folder`` is where its relative paths start."""

    room_size_m: tuple[float, float] = field(metadata=check(lambda v: all(math.isfinite(x) and x > 0 for x in v),
                                                             "[W > 0, D > 0] metres (finite)"))
    cameras: Cameras
    boards: Boards
    format_version: int = FORMAT_VERSION
    # Clips, work folders and reports are filed under the name: it must be a plain folder name (or empty).
    name: str = field(default="", metadata=check(lambda v: not v or bool(NAME_PATTERN.match(v)),
                                                 f"{NAME_RULE}, or empty for the folder's name"))
    subject: str = ""
    outfit: str = ""
    notes: str = ""
    calibration: CalibrationFiles = field(default_factory=CalibrationFiles)
    pulse_light: PulseLight = field(default_factory=PulseLight)
    # Where people walk, [x0, y0, x1, y1] room metres (None: the room less WALKING_MARGIN_M); the set-up checks
    # and the simulator's pulse light placement use it.
    walking_area_m: tuple[float, float, float, float] | None = field(
        default=None, metadata=check(_area_ok, "[x0, y0, x1, y1] room metres with x0 < x1 and y0 < y1 (finite)"))
    subjects: dict[str, Subject] = field(default_factory=dict)
    quality: Quality = field(default_factory=Quality)
    takes: tuple[Take, ...] = ()
    folder: Path = field(default=Path("."), init=False, compare=False)

    def __post_init__(self) -> None:
        names = [t.name for t in self.takes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"takes: duplicate take name {dup[0]!r}")
        area, (W, D) = self.walking_area_m, self.room_size_m
        if area is not None and not (area[0] >= 0 and area[1] >= 0 and area[2] <= W and area[3] <= D):
            raise ValueError(f"walking_area_m: expected a rectangle inside the {W:g} x {D:g} m room of room_size_m "
                             f"(0 <= x0 < x1 <= {W:g}, 0 <= y0 < y1 <= {D:g}), got {list(area)}")

    def walking_area(self) -> tuple[float, float, float, float]:
        """-> ``(x0, y0, x1, y1)`` m: ``walking_area_m``, or by default the room less :data:`WALKING_MARGIN_M`."""
        return self.walking_area_m if self.walking_area_m is not None else default_walking_area_m(self.room_size_m)

    def head_height_m(self, subject: str | None) -> float:
        """Head-board height of ``subject`` (``subjects.<name>.head_height_m``), else :data:`DEFAULT_HEAD_HEIGHT_M`."""
        known = self.subjects.get(subject or "")
        return known.head_height_m if known is not None else DEFAULT_HEAD_HEIGHT_M

    def head_heights_m(self) -> dict[str, float]:
        """-> ``{subject: head height m}`` of every subject the takes name (the session's when none do).

        A take without a subject is the session's ``subject`` (``""`` where that is unset too).
        """
        names = [t.subject or self.subject for t in self.takes] or [self.subject]
        return {n: self.head_height_m(n) for n in dict.fromkeys(names)}

    def path(self, relative: Path) -> Path:
        """A manifest path resolved against the session folder."""
        return relative if relative.is_absolute() else self.folder / relative

    @property
    def manifest(self) -> Path:
        return self.folder / MANIFEST_NAME

    @property
    def label(self) -> str:
        """The name clips and work folders are filed under: ``name``, or the folder's name when it is empty."""
        return self.name or self.folder.resolve().name

    def take(self, name: str) -> Take:
        for t in self.takes:
            if t.name == name:
                return t
        known = ", ".join(t.name for t in self.takes) or "none"
        raise ConfigError(self.manifest, "takes", f"no take named {name!r} (takes: {known})")


def manifest_path(session: Path) -> Path:
    """The manifest of ``session``, given either the folder or the session.yaml itself."""
    session = Path(session)
    return session if session.suffix in (".yaml", ".yml") else session / MANIFEST_NAME


def load_session(session: Path, *, require_files: bool = True) -> Session:
    """Load and validate a session manifest (folder or session.yaml path).

    With ``require_files`` every file the manifest names must exist (paths relative to the folder).
    """
    path = manifest_path(session)
    if not path.exists():
        where = f"{path.parent} has no {MANIFEST_NAME}" if path.parent.is_dir() else "no such session folder"
        raise ConfigError(path, "", f"{where} (create one with `rig init {path.parent}`)")
    data = read_yaml_mapping(path)
    version = data.get("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise ConfigError(path, "format_version", f"expected {FORMAT_VERSION}, got {version!r}")
    _reject_retired_codecs(data, path)
    sess = load_dataclass(Session, data, path)
    object.__setattr__(sess, "folder", path.parent)
    if not NAME_PATTERN.match(sess.label):
        raise ConfigError(path, "name", f"not set, and the session folder's name {sess.label!r} cannot name the "
                                        f"session's clips and folders (expected {NAME_RULE}): "
                                        "set `name:` in session.yaml")
    if require_files:
        for key, rel in referenced_files(sess):
            if not sess.path(rel).is_file():
                raise ConfigError(path, key, f"file {sess.path(rel)} does not exist")
    return sess


def _reject_retired_codecs(data: dict[str, object], path: Path) -> None:
    """An old manifest's ``codec: HDF5`` (never read or written by the rig) -> a ConfigError pointing to RAW."""
    cameras = data.get("cameras")
    if not isinstance(cameras, dict):
        return
    for cam, spec in cameras.items():
        if isinstance(spec, dict) and spec.get("codec") == "HDF5":
            raise ConfigError(path, f"cameras.{cam}.codec",
                              "HDF5 is no longer a recording codec: use RAW (lossless raw frames in a .rawv file, "
                              "what real-time lossless 1080p needs on a small PC) or FFV1")


def referenced_files(sess: Session) -> list[tuple[str, Path]]:
    """Every ``(dotted key, path)`` the manifest names, in file order."""
    out: list[tuple[str, Path]] = []
    for group_name, group in (("boards", sess.boards), ("calibration", sess.calibration)):
        for name, value in vars(group).items():
            if isinstance(value, Path):
                out.append((f"{group_name}.{name}", value))
    for i, take in enumerate(sess.takes):
        for name in ("wall", "ceiling", "wall_timestamps", "ceiling_timestamps"):
            value = getattr(take, name)
            if value is not None:
                out.append((f"takes[{i}].{name}", value))
    for cam in ("wall", "ceiling"):
        src = getattr(sess.cameras, cam).source
        if isinstance(src, str) and _looks_like_file(src):
            out.append((f"cameras.{cam}.source", Path(src)))
    return out


def _looks_like_file(source: str) -> bool:
    return "://" not in source and not source.startswith("/dev/") and not source.isdigit()
