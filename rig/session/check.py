"""Checking a session thoroughly (``rig check``).

:func:`check_session` goes beyond :func:`rig.session.manifest.load_session`: it opens every
referenced file and compares what the files say with what the manifest says, collecting every
problem instead of stopping at the first.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from calibration.boards import (
    CharucoSpec,
    MarkerBoard,
    load_board,
    load_charuco,
)
from calibration.camera import load_camera_info
from calibration.coverage import walking_area_coverage
from calibration.room import load_room
from nlos_core.config import read_yaml_mapping
from nlos_core.errors import FormatError, UserError
from rig.groundtruth.track import TrackConfig
from rig.media.rawvideo import RawVideoReader, is_raw_video
from rig.media.timestamps import FrameTimestamps, load_timestamps
from rig.media.video import container_size_problem, missing_frames_problem, probe_video
from rig.session.manifest import (
    FPS_TOLERANCE,
    MANIFEST_NAME,
    WALKING_MARGIN_M,
    CameraSpec,
    Session,
    Take,
    fps_agrees,
    load_session,
    referenced_files,
)

log = logging.getLogger(__name__)

Severity = Literal["error", "warning"]

MEASURED_FPS_TOLERANCE = 0.02
"""Largest relative difference between the frame rate the timestamps show and the manifest's ``fps``."""

_MAX_GAPS_LISTED = 5

# FourCCs OpenCV reports for the files each manifest codec writes (mp4v reads back as FMP4).
_FOURCCS = {"FFV1": {"FFV1"}, "MJPG": {"MJPG"}, "mp4v": {"MP4V", "FMP4"}, "RAW": {"RAWV"}}
_CODEC_KIND = {"FFV1": "lossless", "MJPG": "lossy", "mp4v": "lossy", "RAW": "lossless, raw frames"}


# -------------------------------------------------------------------------------------------- report


@dataclass(frozen=True)
class Problem:
    """One finding of :func:`check_session`: severity, where (file and dotted key in it), message.

    ``ref`` is the manifest key that names ``file`` where the problem lies inside another file.
    """

    severity: Severity
    file: Path
    key: str
    message: str
    ref: str = ""

    @property
    def where(self) -> str:
        """``file: key`` (or just the file where the key is empty)."""
        return f"{self.file}: {self.key}" if self.key else str(self.file)

    def format(self, folder: Path | None = None) -> str:
        """-> one line: severity, place (paths relative to ``folder`` where inside it), message."""
        file = _short(self.file, folder)
        where = f"{file}: {self.key}" if self.key else str(file)
        ref = f" [{self.ref}]" if self.ref else ""
        return f"{self.severity:<8}{where}: {self.message}{ref}"


@dataclass(frozen=True)
class StreamReport:
    """What one take's wall or ceiling video and its timestamps turned out to hold (None: not read)."""

    camera: str
    video: Path
    frames: int | None = None
    fps: float | None = None
    size: tuple[int, int] | None = None
    timestamps: Path | None = None
    timestamp_rows: int | None = None
    dropped: int | None = None
    measured_fps: float | None = None
    video_found: bool = True
    timestamps_found: bool = True

    @property
    def duration_s(self) -> float | None:
        """Frames / fps of the video, seconds; None where it was not read."""
        if self.frames is None or not self.fps:
            return None
        return self.frames / self.fps

    def format(self) -> str:
        """-> e.g. ``wall 250 frames (10.00 s, 64x48 @ 25.00 fps), timestamps 250 rows, 0 dropped``."""
        if self.frames is None:
            video = f"{self.camera} {'unreadable' if self.video_found else 'MISSING'}"
        else:
            size = f"{self.size[0]}x{self.size[1]}" if self.size else "?"
            video = (f"{self.camera} {self.frames} frames "
                     f"({self.duration_s or 0:.2f} s, {size} @ {self.fps or 0:.2f} fps)")
        if self.timestamps is None:
            return f"{video}, no timestamps"
        if self.timestamp_rows is None:
            return f"{video}, timestamps {'unreadable' if self.timestamps_found else 'MISSING'}"
        measured = f", measured {self.measured_fps:.2f} fps" if self.measured_fps else ""
        return f"{video}, timestamps {self.timestamp_rows} rows, {self.dropped} dropped{measured}"


@dataclass(frozen=True)
class TakeReport:
    """Both streams of one take."""

    name: str
    wall: StreamReport
    ceiling: StreamReport


@dataclass(frozen=True)
class SessionReport:
    """The outcome of :func:`check_session`: the loaded session (None if it did not load) and all problems."""

    folder: Path
    problems: tuple[Problem, ...]
    session: Session | None = None
    takes: tuple[TakeReport, ...] = ()
    calibration: tuple[tuple[str, str], ...] = ()
    todo: tuple[str, ...] = ()
    setup: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True where no problem is an error (warnings allowed)."""
        return not self.errors

    @property
    def errors(self) -> tuple[Problem, ...]:
        """The problems of severity ``error``, in the order found."""
        return tuple(p for p in self.problems if p.severity == "error")

    @property
    def warnings(self) -> tuple[Problem, ...]:
        """The problems of severity ``warning``, in the order found."""
        return tuple(p for p in self.problems if p.severity == "warning")

    def format(self) -> str:
        """-> a one-screen summary of the session, its calibration and takes, then every problem."""
        if self.session is None:
            lines = [f"Session {self.folder}: cannot be loaded", "", *_problem_lines(self, None)]
        else:
            lines = [*_summary_lines(self), "", *_todo_lines(self), *_problem_lines(self, self.folder)]
        return "\n".join(lines)


def _short(path: Path, folder: Path | None) -> Path:
    if folder is None:
        return path
    try:
        return path.relative_to(folder)
    except ValueError:
        return path


def _summary_lines(report: SessionReport) -> list[str]:
    sess = report.session
    assert sess is not None
    lines = [f"Session {sess.name or '(unnamed)'!r} in {report.folder}",
             f"  room         {sess.room_size_m[0]:g} m x {sess.room_size_m[1]:g} m"]
    for cam in ("wall", "ceiling"):
        lines.append(f"  {cam:<12} {_camera_line(getattr(sess.cameras, cam))}")
    boards = ", ".join(f"{f.name} {getattr(sess.boards, f.name)}" for f in dataclasses.fields(sess.boards)
                       if getattr(sess.boards, f.name) is not None)
    lines.append(f"  boards       {boards}")
    lines.append("  calibration")
    lines.extend(f"    {key:<20} {state}" for key, state in report.calibration)
    lines.extend(f"  {text}" for text in report.setup)
    lines.append(f"  takes        {len(sess.takes) or 'none yet'}")
    for take in report.takes:
        lines.append(f"    {take.name}")
        lines.append(f"      {take.wall.format()}")
        lines.append(f"      {take.ceiling.format()}")
    return lines


def _camera_line(spec: CameraSpec) -> str:
    w, h = spec.resolution
    exposure = f"exposure {spec.settings.exposure_ms:g} ms" if spec.settings.exposure_ms else "exposure not fixed"
    auto = "auto exposure ON" if spec.settings.auto_exposure else "auto exposure off"
    return (f"source {spec.source}, {w}x{h} @ {spec.fps:g} fps, {spec.codec} ({_CODEC_KIND[spec.codec]}), "
            f"{exposure}, {auto}")


def _todo_lines(report: SessionReport) -> list[str]:
    if not report.todo:
        return []
    return [f"Still to do before a dataset can be made ({len(report.todo)}):", *(f"  - {t}" for t in report.todo), ""]


def todo_list(sess: Session) -> tuple[str, ...]:
    """What a session still lacks before ``rig process`` can make clips of it (not errors: a fresh template)."""
    todo = []
    cal = sess.calibration
    if cal.ceiling_intrinsics is None:
        todo.append("calibration.ceiling_intrinsics: film the ChArUco board with the ceiling camera and run "
                    "`rig calibrate intrinsics VIDEO --board calibration/charuco_board.yaml --out ...`")
    if cal.room is None:
        todo.append("calibration.room: photograph the floor board and run `rig calibrate room IMAGE --intrinsics ... "
                    "--board calibration/floor_board.yaml ... --out calibration/room.yaml`")
    for cam in ("wall", "ceiling"):
        if getattr(sess.cameras, cam).pulse_roi_px is None:
            todo.append(f"cameras.{cam}.pulse_roi_px: flash the light (`rig pulse SESSION --fire`) and put the box "
                        f"round the LED in the {cam} image (else it is searched for in every take)")
    if sess.cameras.wall.crop is None:
        todo.append("cameras.wall.crop: the square (or quadrilateral) of blank wall to package (else the centred "
                    "square of the frame)")
    if not sess.takes:
        todo.append("takes: record one with `rig record SESSION --take NAME`, or bring one in with `rig import`")
    return tuple(todo)


def _problem_lines(report: SessionReport, folder: Path | None) -> list[str]:
    n_err, n_warn = len(report.errors), len(report.warnings)
    if not report.problems:
        left = f" {len(report.todo)} thing(s) still to do (listed above)." if report.todo else ""
        return ["No problems found." + left]
    head = f"{n_err} error{'s' * (n_err != 1)}, {n_warn} warning{'s' * (n_warn != 1)}:"
    return [head, *(f"  {p.format(folder)}" for p in report.problems)]


# --------------------------------------------------------------------------------------------- check


class _Findings:
    """Collects problems for one check run; the check functions add to it and carry on."""

    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def error(self, file: Path, key: str, message: str, ref: str = "") -> None:
        self.problems.append(Problem("error", Path(file), key, message, ref))

    def warning(self, file: Path, key: str, message: str, ref: str = "") -> None:
        self.problems.append(Problem("warning", Path(file), key, message, ref))

    def from_exception(self, exc: Exception, file: Path, ref: str = "") -> None:
        """Record a FormatError (its file and key) or a MediaError (its message, path prefix dropped)."""
        if isinstance(exc, FormatError):
            self.error(Path(exc.source), exc.key, exc.problem, ref)
            return
        text = str(exc)
        prefix = f"{file}: "
        self.error(file, "", text[len(prefix):] if text.startswith(prefix) else text, ref)


# Errors a check turns into a problem; anything else is a bug and keeps its traceback.
_CHECK_ERRORS = (FormatError, UserError, OSError)


def check_session(folder: Path, *, progress: bool = False) -> SessionReport:
    """Session folder (or its session.yaml) -> a report of every problem found in it and its files.

    A manifest that does not load is one error and ends the check; past that, every check runs and
    all problems are collected. ``progress`` shows a bar on stderr while each video is decoded.
    """
    folder = Path(folder)
    findings = _Findings()
    try:
        sess = load_session(folder, require_files=False)
    except FormatError as exc:
        findings.from_exception(exc, folder)
        base = folder.parent if folder.suffix in (".yaml", ".yml") else folder
        return SessionReport(base, tuple(findings.problems))
    missing = _check_files_exist(sess, findings)
    _check_cameras(sess, findings)
    _check_boards(sess, missing, findings)
    calibration = _check_calibration(sess, missing, findings)
    setup = _check_walking_area(sess, findings)
    setup += _check_label_budget(sess, findings)
    takes = tuple(_check_take(sess, i, take, missing, findings, progress) for i, take in enumerate(sess.takes))
    _check_unfinished_recordings(sess, findings)
    report = SessionReport(sess.folder, tuple(findings.problems), sess, takes, calibration, todo_list(sess), setup)
    log.debug("checked %s: %d errors, %d warnings", sess.manifest, len(report.errors), len(report.warnings))
    return report


def _check_unfinished_recordings(sess: Session, findings: _Findings) -> None:
    from rig.session.take import TAKE_MANIFEST, unfinished_takes

    for u in unfinished_takes(sess.folder):
        findings.warning(u.folder / TAKE_MANIFEST, "state", u.message)


def _check_files_exist(sess: Session, findings: _Findings) -> set[str]:
    """-> the manifest keys whose file is missing (each reported as an error)."""
    missing = set()
    for key, rel in referenced_files(sess):
        path = sess.path(rel)
        if not path.is_file():
            what = "is a folder, not a file" if path.is_dir() else "does not exist"
            findings.error(sess.manifest, key, f"file {_short(path, sess.folder)} {what}")
            missing.add(key)
    return missing


def _check_cameras(sess: Session, findings: _Findings) -> None:
    for cam in ("wall", "ceiling"):
        spec: CameraSpec = getattr(sess.cameras, cam)
        _check_exposure(sess, cam, spec, findings)
        _check_regions(sess, cam, spec, findings)


def _check_exposure(sess: Session, cam: str, spec: CameraSpec, findings: _Findings) -> None:
    key = f"cameras.{cam}"
    if spec.settings.auto_exposure and not spec.allow_auto_exposure:
        why = "it changes the wall's brightness mid-take and hides the signal" if cam == "wall" else \
            "it changes the brightness the pulse detection sees"
        report = findings.error if cam == "wall" else findings.warning
        report(sess.manifest, f"{key}.settings.auto_exposure",
               f"expected false ({why}); set {key}.allow_auto_exposure: true to record with it on purpose")
    exposure = spec.settings.exposure_ms
    if exposure is not None and exposure > 1000.0 / spec.fps:
        findings.warning(sess.manifest, f"{key}.settings.exposure_ms",
                         f"{exposure:g} ms is longer than the frame period {1000.0 / spec.fps:.1f} ms at "
                         f"{spec.fps:g} fps: the camera will lower its frame rate")


def _check_regions(sess: Session, cam: str, spec: CameraSpec, findings: _Findings) -> None:
    W, H = spec.resolution
    key = f"cameras.{cam}"
    inside = f"inside the {W}x{H} image of {key}.resolution"
    roi = spec.pulse_roi_px
    if roi is not None and (roi[0] + roi[2] > W or roi[1] + roi[3] > H):
        findings.error(sess.manifest, f"{key}.pulse_roi_px",
                       f"expected a box {inside} (x + w <= {W}, y + h <= {H}), got {list(roi)}")
    if spec.crop is None:
        return
    square, quad = spec.crop.square_px, spec.crop.quad_px
    if square is not None and (square[0] + square[2] > W or square[1] + square[2] > H):
        findings.error(sess.manifest, f"{key}.crop.square_px",
                       f"expected a square {inside} (x + size <= {W}, y + size <= {H}), got {list(square)}")
    if quad is not None and not all(0 <= x <= W and 0 <= y <= H for x, y in quad):
        findings.error(sess.manifest, f"{key}.crop.quad_px",
                       f"expected corners {inside} (0 <= x <= {W}, 0 <= y <= {H}), got {[list(p) for p in quad]}")


def _check_boards(sess: Session, missing: set[str], findings: _Findings) -> None:
    loaded: dict[str, Any] = {}
    loaders: dict[str, Callable[[Path], Any]] = {"head": load_board, "floor": load_board, "charuco": load_charuco}
    for name, loader in loaders.items():
        rel = getattr(sess.boards, name)
        key = f"boards.{name}"
        if rel is None or key in missing:
            continue
        try:
            loaded[name] = loader(sess.path(rel))
        except _CHECK_ERRORS as exc:
            findings.from_exception(exc, sess.path(rel), key)
    head = loaded.get("head")
    if head is not None:
        for other in ("floor", "charuco"):
            if other in loaded:
                _check_id_clash(sess, head, other, loaded[other], findings)


def _check_id_clash(sess: Session, head: MarkerBoard, other: str, board: MarkerBoard | CharucoSpec,
                    findings: _Findings) -> None:
    if board.dictionary != head.dictionary:
        return
    ids = board.ids if isinstance(board, MarkerBoard) else np.asarray(board.cv_board().getIds()).reshape(-1)
    shared = sorted(set(head.ids.tolist()) & set(np.asarray(ids).tolist()))
    if shared:
        findings.warning(sess.manifest, f"boards.{other}",
                         f"shares marker ids {shared} of {head.dictionary} with the head board: the tracker can "
                         f"mistake one board for the other (use other ids or another dictionary)")


def _check_calibration(sess: Session, missing: set[str], findings: _Findings) -> tuple[tuple[str, str], ...]:
    """Check each calibration file; -> ``(key, state)`` for the summary."""
    checks: dict[str, Callable[[Session, Path, str, _Findings], str]] = {
        "ceiling_intrinsics": _check_intrinsics, "room": _check_room, "charuco_video": _check_charuco_video,
        "floor_image": _check_floor_image, "floor_board_pose": _check_yaml_file,
    }
    states = []
    for name, run_check in checks.items():
        rel = getattr(sess.calibration, name)
        key = f"calibration.{name}"
        if rel is None:
            states.append((name, "not set"))
        elif key in missing:
            states.append((name, f"{rel} MISSING"))
        else:
            before = len(findings.problems)
            try:
                detail = run_check(sess, sess.path(rel), key, findings)
            except _CHECK_ERRORS as exc:
                findings.from_exception(exc, sess.path(rel), key)
                detail = ""
            bad = any(p.severity == "error" for p in findings.problems[before:])
            states.append((name, f"{rel} {'INVALID' if bad else 'ok'}{f' ({detail})' if detail else ''}"))
    if sess.takes:
        for name in ("ceiling_intrinsics", "room"):
            if getattr(sess.calibration, name) is None:
                findings.warning(sess.manifest, f"calibration.{name}",
                                 "not set: the takes cannot be tracked in the room frame until it is calibrated")
    return tuple(states)


def _check_walking_area(sess: Session, findings: _Findings) -> tuple[str, ...]:
    """Warn where the ceiling camera cannot measure the head board over the walking area; -> summary lines.

    Needs the ceiling intrinsics (at cameras.ceiling.resolution), room.yaml and the head board; a missing or
    broken one is already reported, and this check is then skipped. Whether the area is in view is decided
    at the highest head (the smallest view), the markers' size at the lowest (the smallest markers).
    """
    cal = sess.calibration
    if cal.ceiling_intrinsics is None or cal.room is None:
        return ()
    try:
        cam = load_camera_info(sess.path(cal.ceiling_intrinsics))
        room = load_room(sess.path(cal.room))
        board = load_board(sess.path(sess.boards.head))
    except _CHECK_ERRORS:
        return ()
    if cam.size != sess.cameras.ceiling.resolution:
        return ()
    area = sess.walking_area()
    heights = sess.head_heights_m()
    detector = TrackConfig().detector()
    high, low = max(heights.values()), min(heights.values())
    top = walking_area_coverage(cam, room, area, high, board, detector)
    bottom = top if low == high else walking_area_coverage(cam, room, area, low, board, detector)
    x, y, z = (float(v) for v in room.T_room_from_cam.translation_m)
    camera = (f"the ceiling camera of {_short(sess.path(cal.room), sess.folder)} at x {x:.2f}, y {y:.2f} m, "
              f"{z:.2f} m high, {cam.width_px}x{cam.height_px} px")

    def who(h: float) -> str:
        names = [n or "(no subject)" for n, v in heights.items() if v == h]
        return f"head height {h:g} m: {', '.join(names)}"

    default = "" if sess.walking_area_m is not None else f"; walking_area_m unset: the room less {WALKING_MARGIN_M:g} m"
    if not top.fully_in_view:
        findings.warning(sess.manifest, "walking_area_m", f"{top.problems()[0]} [{camera}; {who(high)}{default}]",
                         "calibration.room")
    if bottom.marker_side_px is not None and not bottom.markers_large_enough:
        findings.warning(sess.manifest, "boards.head", f"{bottom.problems()[-1]} [{camera}; {who(low)}]",
                         "calibration.room")
    marker = "none in view" if bottom.marker_side_px is None else f"{bottom.marker_side_px:.1f} px"
    return (f"walking area {[round(v, 3) for v in area]} m{'' if sess.walking_area_m else ' (default)'}, "
            f"{top.fraction_in_view:.0%} in the ceiling view at {high:g} m; smallest marker {marker} at "
            f"{low:g} m (the detector needs {bottom.limit.side_px:.1f} px)",)


LABEL_MAP = "label_error_map.png"
"""The map of the expected label error over the walking area, in the session's processed/ folder."""


def _check_label_budget(sess: Session, findings: _Findings) -> tuple[str, ...]:
    """The error budget of the labels (rig.package.budget): of the calibration over the walking area, and of
    every take already tracked and synced (processed/<take>/); a take over ``quality.max_route_error_mm`` is a
    warning. Writes the map (PNG) into processed/ where the session has that folder. -> summary lines."""
    from rig.package.budget import processed_take_budget, session_calibration_map, write_budget_map
    from rig.session.layout import PROCESSED

    try:
        cmap = session_calibration_map(sess)
    except FormatError as exc:
        if exc.key in ("intrinsics_covariance", "camera_to_room_covariance"):  # no other check reads these keys
            findings.warning(Path(exc.source), exc.key,
                             f"{exc.problem}: no error budget for the labels until it is fixed")
        return ()  # a broken calibration file is otherwise reported by its own check
    except (*_CHECK_ERRORS, ValueError, np.linalg.LinAlgError):
        return ()
    if cmap is None:
        return ()
    limit = sess.quality.max_route_error_mm
    lines = []
    routes, sigmas = [], []
    processed = sess.folder / PROCESSED
    for take in sess.takes:
        folder = processed / take.name
        if not ((folder / "track.csv").is_file() and (folder / "sync.json").is_file()):
            continue
        try:
            b = processed_take_budget(sess, take.name, folder / "track.csv", folder / "sync.json", cmap)
        except (*_CHECK_ERRORS, ValueError, KeyError, np.linalg.LinAlgError) as exc:
            lines.append(f"label error   {take.name}: no budget ({exc})")
            continue
        routes.append(b.pop("route_xy_m"))
        sigmas.append(b["sigma_px"])
        srcs = ", ".join(f"{k} {v:.1f}" for k, v in b["sources"].items())
        lines.append(f"label error   {take.name}: expected route error {b['rms']:.1f} mm RMS, {b['p95']:.1f} mm "
                     f"p95 ({srcs} mm)")
        if b["rms"] > limit:
            worst = max(b["sources"], key=lambda k: b["sources"][k])
            findings.warning(sess.manifest, "quality.max_route_error_mm",
                             f"take {take.name}: expected route error {b['rms']:.1f} mm RMS exceeds {limit:g} mm; the "
                             f"largest source is {worst} ({b['sources'][worst]:.1f} mm): {_BUDGET_ADVICE[worst]}",
                             f"takes[{take.name}]")
    sigma = float(np.median(sigmas)) if sigmas else 0.05
    cal = {k: 1000 * float(np.sqrt(np.mean(v * (sigma ** 2 if k == "tracker" else 1.0))))
           for k, v in cmap.var_m2.items()}
    total = np.sqrt(sum(v * (sigma ** 2 if k == "tracker" else 1.0) for k, v in cmap.var_m2.items()))
    iy, ix = np.unravel_index(int(np.argmax(total)), total.shape)
    text = ", ".join(f"{k} {v:.1f}" for k, v in cal.items())
    rms_mm = 1000 * float(np.sqrt(np.mean(total ** 2)))
    head = (f"label error   calibration at head height {cmap.head_height_m:g} m: {rms_mm:.1f} mm RMS "
            f"over the walking area ({text} mm), weakest at x {cmap.xs_m[ix]:.2f}, y {cmap.ys_m[iy]:.2f} m "
            f"({1000 * float(total[iy, ix]):.1f} mm)")
    notes = [f"              {k}: {v}" for k, v in cmap.notes.items() if "not counted" in v or "estimated" in v]
    if not sigmas:
        notes.append(f"              tracker: {sigma:g} px corner noise assumed until a take is tracked")
    if not processed.is_dir():  # a check writes nothing into a session that has no outputs yet
        notes.append(f"              map: after `rig process`, in {_short(processed, sess.folder)}/{LABEL_MAP}")
    else:
        try:
            path = write_budget_map(processed / LABEL_MAP, cmap, sigma, routes_xy_m=routes)
            notes.append(f"              map: {_short(path, sess.folder)}")
        except OSError as exc:
            notes.append(f"              no map ({processed}: {exc.strerror or exc})")
    return (head, *notes, *lines)


_BUDGET_ADVICE = {
    "intrinsics": "film the ChArUco board closer and into every corner of the image (`rig calibrate intrinsics`)",
    "room_pose": "calibrate the room from more floor-board placements spread over the floor, or measured floor "
                 "points (`rig calibrate room`)",
    "tracker": "a larger head board or a sharper ceiling image (shorter exposure, focus)",
    "sync": "use trains of pulses (pulse_light.pulses: 3) so the marks pin the clocks down",
    "sampling": "a faster ceiling camera (cameras.ceiling.fps)",
    "gap_fill": "keep the head board in view (hands off it); fewer gaps to fill",
}


def _check_intrinsics(sess: Session, path: Path, key: str, findings: _Findings) -> str:
    cam = load_camera_info(path)
    expected = sess.cameras.ceiling.resolution
    if cam.size != expected:
        findings.error(path, "image_width, image_height",
                       f"calibrated for {cam.width_px}x{cam.height_px}, but cameras.ceiling.resolution is "
                       f"{expected[0]}x{expected[1]} (calibrate at the resolution you record)", key)
    reproj = cam.extra.get("reprojection_error_px")
    reproj_text = f", reprojection {reproj:.2f} px" if isinstance(reproj, (int, float)) else ""
    return f"{cam.width_px}x{cam.height_px}{reproj_text}"


def _check_room(sess: Session, path: Path, key: str, findings: _Findings) -> str:
    room = load_room(path)
    if not np.allclose(room.room_size_m, sess.room_size_m, rtol=0.0, atol=1e-6):
        findings.error(path, "room_size_m", f"is {list(room.room_size_m)}, but {MANIFEST_NAME} room_size_m is "
                                            f"{list(sess.room_size_m)}", key)
    return f"{room.room_size_m[0]:g} m x {room.room_size_m[1]:g} m"


def _check_charuco_video(sess: Session, path: Path, key: str, findings: _Findings) -> str:
    info = probe_video(path)
    expected = sess.cameras.ceiling.resolution
    if (info.width, info.height) != expected:
        findings.warning(path, "", f"is {info.width}x{info.height}, but cameras.ceiling.resolution is "
                                   f"{expected[0]}x{expected[1]}", key)
    return f"{info.width}x{info.height}, about {info.frames} frames"


def _check_floor_image(sess: Session, path: Path, key: str, findings: _Findings) -> str:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        findings.error(path, "", "cannot be read as an image (expected a PNG or JPEG from the ceiling camera)", key)
        return ""
    h, w = image.shape[:2]
    expected = sess.cameras.ceiling.resolution
    if (w, h) != expected:
        findings.warning(path, "", f"is {w}x{h}, but cameras.ceiling.resolution is {expected[0]}x{expected[1]}", key)
    return f"{w}x{h}"


def _check_yaml_file(sess: Session, path: Path, key: str, findings: _Findings) -> str:
    read_yaml_mapping(path)
    return ""


def _check_take(sess: Session, index: int, take: Take, missing: set[str], findings: _Findings,
                progress: bool = False) -> TakeReport:
    wall = _check_stream(sess, index, take, "wall", missing, findings, progress)
    ceiling = _check_stream(sess, index, take, "ceiling", missing, findings, progress)
    _check_recorded_timing(sess, index, take, findings)
    return TakeReport(take.name, wall, ceiling)


def _check_recorded_timing(sess: Session, index: int, take: Take, findings: _Findings) -> None:
    """Errors for a stream whose host times show it ran below 0.98 x its fps (rig.session.timing), and for a take
    recorded by ``rig record`` whose two streams' frames cover times more than 0.5 s apart.

    The duration check needs both streams started and stopped together, as ``rig record`` does (its take.json
    beside the videos); streams of separate devices (imported, simulated) may start seconds apart. A file
    replayed as fast as it decodes has no rate. A take recovered after a crash may lose different tails.
    """
    from rig.session.take import TAKE_MANIFEST, read_manifest
    from rig.session.timing import DURATION_TOLERANCE_S, StreamTiming, duration_error, fit_timestamps, rate_error

    folder = sess.path(take.wall).parent
    recorded: dict[str, Any] = {}
    if (folder / TAKE_MANIFEST).is_file():
        try:
            data = read_manifest(folder)
        except _CHECK_ERRORS:  # reported by the unfinished-recordings check
            data = {}
        if not data.get("imported") and isinstance(data.get("streams"), dict):
            recorded = data
    timings: dict[str, tuple[StreamTiming, int]] = {}
    for cam in ("wall", "ceiling"):
        ts_rel: Path | None = getattr(take, f"{cam}_timestamps")
        paced = (recorded.get("streams", {}).get(cam) or {}).get("paced", True)
        if ts_rel is None or not paced:
            continue
        path = sess.path(ts_rel)
        try:
            ts = load_timestamps(path)
        except _CHECK_ERRORS:  # reported by _check_timestamps
            continue
        asked = float(getattr(sess.cameras, cam).fps)
        fit = fit_timestamps(ts.sensor_frame, ts.t_host_after_ns)
        timing = StreamTiming(cam, asked, fit.fps(), fit.covered_s(asked), fit.span_s)
        timings[cam] = (timing, fit.last_t_ns or 0)
        problem = rate_error(timing)
        if problem:
            findings.error(path, "", f"take {take.name}: {problem} (host times; cameras.{cam}.fps {asked:g})",
                           f"takes[{index}].{cam}_timestamps")
    if not recorded or len(timings) < 2:
        return
    (wall, wall_end), (ceiling, ceiling_end) = timings["wall"], timings["ceiling"]
    tolerance = DURATION_TOLERANCE_S
    if recorded.get("recovered"):  # a crash cuts each stream where its last write reached the disk
        fsync_s = float((recorded.get("config") or {}).get("fsync_every_s") or 1.0)
        tolerance += min(abs(wall_end - ceiling_end) / 1e9, fsync_s)
    problem = duration_error(wall, ceiling, tolerance)
    if problem:
        findings.error(sess.manifest, f"takes[{index}]", f"take {take.name}: {problem} (timestamps of both "
                                                         f"cameras, recorded together by rig record)")


def _check_stream(sess: Session, index: int, take: Take, cam: str, missing: set[str],
                  findings: _Findings, progress: bool = False) -> StreamReport:
    """Check one take's video of ``cam`` and its timestamps against each other and the manifest."""
    spec: CameraSpec = getattr(sess.cameras, cam)
    key = f"takes[{index}].{cam}"
    video = sess.path(getattr(take, cam))
    ts_rel: Path | None = getattr(take, f"{cam}_timestamps")
    ts_path = None if ts_rel is None else sess.path(ts_rel)
    ts_key = f"{key}_timestamps"
    report = StreamReport(cam, video, timestamps=ts_path, video_found=key not in missing,
                          timestamps_found=ts_path is not None and ts_key not in missing)
    if report.video_found:
        report = _probe_stream(sess, key, spec, report, findings, progress)
    if ts_path is not None and report.timestamps_found:
        report = _check_timestamps(sess, ts_key, spec, ts_path, report.frames, report, findings)
    return report


def _probe_stream(sess: Session, key: str, spec: CameraSpec, report: StreamReport,
                  findings: _Findings, progress: bool = False) -> StreamReport:
    path = report.video
    shown = _short(path, sess.folder)
    try:
        info = probe_video(path, count_frames=True, progress=progress, desc=f"checking {shown}")
        # Without a timestamps CSV to count against, a cut file shows only here: fewer frames than its container
        # lists, or fewer bytes than its header declares (a cut in the index at the end, or in the last frame).
        short = None if is_raw_video(path) else (missing_frames_problem(info.frames, info.listed_frames)
                                                  or container_size_problem(path))
    except _CHECK_ERRORS as exc:
        findings.from_exception(exc, path, key)
        return report
    if short is not None:
        findings.error(path, "", short, key)
    cam = key.rsplit(".", 1)[1]
    W, H = spec.resolution
    if (info.width, info.height) != (W, H):
        findings.error(sess.manifest, key, f"{shown} is {info.width}x{info.height}, expected "
                                           f"cameras.{cam}.resolution {W}x{H}")
    if not fps_agrees(spec.fps, info.fps):
        findings.error(sess.manifest, key, f"{shown} plays at {info.fps:g} fps, expected cameras.{cam}.fps "
                                           f"{spec.fps:g} (within {FPS_TOLERANCE:.0%})")
    if info.fourcc.upper() not in _FOURCCS.get(spec.codec, set()):
        findings.warning(sess.manifest, key, f"{shown} is encoded as {info.fourcc!r}, expected "
                                             f"cameras.{cam}.codec {spec.codec}")
    if is_raw_video(path):
        with RawVideoReader(path) as raw:
            cut = raw.truncated_bytes
        if cut:
            findings.warning(sess.manifest, key, f"{shown} ends in a cut-off frame ({cut} bytes, a recording "
                                                 f"stopped mid-frame): its {info.frames} complete frames are used")
    return dataclasses.replace(report, frames=info.frames, fps=info.fps, size=(info.width, info.height))


def _check_timestamps(sess: Session, key: str, spec: CameraSpec, path: Path, frames: int | None,
                      report: StreamReport, findings: _Findings) -> StreamReport:
    try:
        ts = load_timestamps(path)
    except _CHECK_ERRORS as exc:
        findings.from_exception(exc, path, key)
        return report
    if frames is not None and len(ts) != frames:
        findings.error(path, "", f"holds {len(ts)} rows, expected one per video frame: "
                                 f"{_short(report.video, sess.folder)} holds {frames} frames", key)
    dropped = ts.dropped_sensor_frames()
    if len(dropped):
        findings.warning(path, "sensor_frame", f"{len(dropped)} dropped frame{'s' * (len(dropped) != 1)}: "
                                               f"{_describe_gaps(ts)}", key)
    measured = _measured_fps(ts)
    if measured is not None and abs(measured - spec.fps) > MEASURED_FPS_TOLERANCE * spec.fps:
        findings.warning(path, "", f"frames arrived at {measured:.2f} fps (median interval), expected "
                                   f"{spec.fps:g} fps: the camera may not run at the set rate", key)
    return dataclasses.replace(report, timestamp_rows=len(ts), dropped=len(dropped), measured_fps=measured)


def _describe_gaps(ts: FrameTimestamps) -> str:
    """-> where sensor frames are missing, e.g. ``2 after video frame 4 (sensor frames 105-106)``."""
    steps = np.diff(ts.sensor_frame)
    gaps = np.flatnonzero(steps > 1)
    parts = []
    for k in gaps[:_MAX_GAPS_LISTED]:
        first, last = int(ts.sensor_frame[k]) + 1, int(ts.sensor_frame[k + 1]) - 1
        span = f"sensor frame {first}" if first == last else f"sensor frames {first}-{last}"
        parts.append(f"{last - first + 1} after video frame {int(ts.frame[k])} ({span})")
    if len(gaps) > _MAX_GAPS_LISTED:
        parts.append(f"and {len(gaps) - _MAX_GAPS_LISTED} more gaps")
    return ", ".join(parts)


def _measured_fps(ts: FrameTimestamps) -> float | None:
    """-> the frame rate from the median interval between frames (device clock where recorded), or None."""
    if len(ts) < 3:
        return None
    device = ts.t_device_ns
    use_device = device is not None and not np.any(device == np.iinfo(np.int64).min)
    clock = device if use_device and device is not None else ts.t_host_after_ns
    # Per sensor frame, so dropped frames do not halve the rate.
    intervals = np.diff(clock.astype(np.float64)) / np.diff(ts.sensor_frame.astype(np.float64))
    median = float(np.median(intervals))
    return 1e9 / median if median > 0 else None


__all__ = ["Problem", "SessionReport", "StreamReport", "TakeReport", "check_session", "todo_list"]
