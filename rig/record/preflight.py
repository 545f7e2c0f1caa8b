"""Checks before a take: cameras at the asked mode and rate, writers fast enough, disk room, head board, pulse light.

Each check gives a :class:`Check` (ok, or an error with what to do); :func:`run_preflight` runs them
all (skipping the ones named in ``skip``) so that one run shows every problem. Checks by name:

- ``settings``: each camera opens and accepts the manifest's settings (rig.capture.check_settings:
  the wall camera's auto exposure is an error unless allowed); always run, it cannot be skipped.
- ``rate``: each camera delivers frames of the asked size at the asked rate (measured for ``preflight_s``).
- ``write``: each stream's codec writes frames here at ``write_headroom`` x the camera's rate.
- ``disk``: free space for the planned take, times ``disk_margin``, plus the reserve.
- ``board``: the ceiling camera sees every marker of the head board in one of the frames.
- ``pulse``: the pulse light answers PING and VERSION.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.errors import MediaError, UserError
from rig.record.config import RecordConfig
from rig.record.stream import open_sink, video_name
from rig.session.manifest import CameraSpec, Session

log = logging.getLogger(__name__)

CHECKS = ("rate", "write", "disk", "board", "pulse")
CAMERAS = ("wall", "ceiling")
_NO_DURATION_S = 600.0
"""Take length the disk check plans for when no ``--duration`` is given (ten minutes)."""


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    message: str

    def format(self) -> str:
        return f"  {'ok   ' if self.ok else 'FAIL '} {self.name:<16} {self.message}"


@dataclass
class Preflight:
    """Everything the preflight found; ``bytes_per_s`` per camera feeds the disk check and the status line."""

    checks: list[Check] = field(default_factory=list)
    settings: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    measured_fps: dict[str, float] = field(default_factory=dict)
    write_fps: dict[str, float] = field(default_factory=dict)
    bytes_per_s: dict[str, float] = field(default_factory=dict)
    skipped: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def add(self, name: str, ok: bool, message: str) -> None:
        self.checks.append(Check(name, ok, message))
        # Failures are not logged as errors: the caller shows the whole report (rig record prints it).
        log.info("preflight %s %s: %s", name, "ok" if ok else "FAILED", message)

    def format(self) -> str:
        lines = ["Preflight:", *(c.format() for c in self.checks)]
        if self.skipped:
            lines.append(f"  skipped: {', '.join(self.skipped)}")
        lines.extend(f"  warning: {w}" for w in self.warnings)
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "checks": [{"name": c.name, "ok": c.ok, "message": c.message} for c in self.checks],
                "skipped": list(self.skipped), "warnings": self.warnings, "measured_fps": self.measured_fps,
                "write_fps": self.write_fps, "bytes_per_s": self.bytes_per_s}


def raw_bytes_per_s(spec: CameraSpec) -> float:
    """-> bytes per second of uncompressed BGR frames at the spec's resolution and rate."""
    return float(spec.resolution[0] * spec.resolution[1] * 3 * spec.fps)


def run_preflight(sess: Session, cfg: RecordConfig, *, scratch: Path, duration_s: float | None,
                  pulses: bool, skip: frozenset[str] = frozenset()) -> Preflight:
    """Run every check not in ``skip`` (names in :data:`CHECKS`); ``scratch`` is a folder on the take's disk."""
    from rig.capture import CameraError, check_settings, open_camera, source_kind

    unknown = sorted(skip - set(CHECKS))
    if unknown:
        raise UserError(f"--skip-check {unknown[0]}: unknown check (known: {', '.join(CHECKS)})")
    pre = Preflight(skipped=tuple(sorted(skip)))
    samples: dict[str, list[np.ndarray]] = {}
    for cam in CAMERAS:
        spec: CameraSpec = getattr(sess.cameras, cam)
        pre.bytes_per_s[cam] = raw_bytes_per_s(spec)
        try:
            camera = open_camera(spec, name=cam, folder=sess.folder, replay=cfg.replay)
            camera.open()
        except (CameraError, MediaError) as exc:
            pre.add(f"{cam} camera", False, f"cannot be opened: {exc}")
            continue
        try:
            report = camera.apply(spec)
            pre.settings[cam] = report.format()
            try:
                pre.warnings.extend(check_settings(report, spec, name=cam))
                pre.add(f"{cam} settings", True, f"{len(report.failures())} setting(s) not accepted"
                        if report.failures() else "all settings accepted")
            except CameraError as exc:
                pre.add(f"{cam} settings", False, str(exc))
            fast_file = cfg.replay == "fast" and source_kind(spec.source) == "file"
            if fast_file and "rate" not in skip:
                pre.add(f"{cam} rate", True, "video file replayed as fast as it decodes: rate not measured")
            if "rate" not in skip or {"board", "write"} - skip:
                samples[cam] = _check_rate(pre, cam, spec, camera, cfg, measure="rate" not in skip and not fast_file)
        except CameraError as exc:
            pre.add(f"{cam} camera", False, str(exc))
        finally:
            camera.close()
    if "write" not in skip:
        for cam in CAMERAS:
            if samples.get(cam):
                _check_write(pre, cam, getattr(sess.cameras, cam), samples[cam], cfg, scratch)
    if "disk" not in skip:
        _check_disk(pre, sess, cfg, scratch, duration_s)
    if "board" not in skip:
        check_board(pre, sess, samples.get("ceiling", []))
    if "pulse" not in skip and pulses:
        _check_pulse(pre, sess)
    return pre


def _check_rate(pre: Preflight, cam: str, spec: CameraSpec, camera: Any, cfg: RecordConfig, *,
                measure: bool) -> list[np.ndarray]:
    """Read frames for ``cfg.preflight_s``; -> a few of them (for the write and board checks)."""
    from rig.capture import CameraStalled

    frames: list[Any] = []
    t_end = time.monotonic() + cfg.preflight_s
    try:
        while time.monotonic() < t_end or len(frames) < 3:
            frame = camera.read(timeout_s=cfg.stall_timeout_s)
            if frame is None:
                break
            frames.append(frame)
            if len(frames) > 4 * cfg.preflight_s * spec.fps + 10:
                break
    except CameraStalled as exc:
        pre.add(f"{cam} rate", False, f"no frame within {cfg.stall_timeout_s:g} s ({exc})")
        return []
    if not frames:
        pre.add(f"{cam} rate", False, "delivered no frames")
        return []
    W, H = spec.resolution
    shape = frames[0].image.shape
    if measure:
        if shape != (H, W, 3):
            pre.add(f"{cam} rate", False, f"delivers {shape[1]}x{shape[0]} frames, expected cameras.{cam}."
                                          f"resolution {W}x{H}")
        else:
            fps = _measured_fps(frames)
            if fps is None:
                pre.add(f"{cam} rate", False, f"only {len(frames)} frames in {cfg.preflight_s:g} s")
            else:
                pre.measured_fps[cam] = round(fps, 3)
                ok = abs(fps - spec.fps) <= cfg.fps_tolerance * spec.fps
                pre.add(f"{cam} rate", ok, f"{W}x{H} at {fps:.2f} fps measured over {len(frames)} frames "
                        f"(asked {spec.fps:g} fps{'' if ok else f', more than {cfg.fps_tolerance:.0%} off'})")
    keep = np.linspace(0, len(frames) - 1, min(len(frames), 10)).round().astype(int)
    return [frames[i].image for i in sorted(set(keep.tolist()))]


def _measured_fps(frames: list[Any]) -> float | None:
    if len(frames) < 3:
        return None
    dev = [f.t_device_ns for f in frames]
    t = np.array(dev if all(d is not None for d in dev) else [f.t_host_after_ns for f in frames], dtype=np.float64)
    sensor = np.array([f.sensor_frame for f in frames], dtype=np.float64)
    if t[-1] <= t[0] or sensor[-1] <= sensor[0]:
        return None
    return float((sensor[-1] - sensor[0]) * 1e9 / (t[-1] - t[0]))


def _check_write(pre: Preflight, cam: str, spec: CameraSpec, images: list[np.ndarray], cfg: RecordConfig,
                 scratch: Path) -> None:
    path = scratch / f".preflight-{video_name(cam, spec.codec)}"
    scratch.mkdir(parents=True, exist_ok=True)
    n = max(len(images), 8)
    try:
        sink = open_sink(path, spec.codec, spec.fps, spec.resolution, fsync_every_s=1e9)
        t0 = time.perf_counter()
        try:
            for i in range(n):
                sink.write(images[i % len(images)])
            sink.flush()
        finally:
            elapsed = time.perf_counter() - t0
            sink.close()
        size = sink.bytes_written
    except (MediaError, OSError, ValueError) as exc:
        pre.add(f"{cam} write", False, f"cannot write {spec.codec} here: {exc}")
        return
    finally:
        path.unlink(missing_ok=True)
    fps = n / elapsed if elapsed > 0 else float("inf")
    pre.write_fps[cam] = round(fps, 1)
    pre.bytes_per_s[cam] = size / n * spec.fps
    need = spec.fps * cfg.write_headroom
    ok = fps >= need
    hint = "" if ok else (f": {spec.codec} cannot keep up on this machine; use codec RAW (lossless, "
                          f"{raw_bytes_per_s(spec) / 1e6:.0f} MB/s) or a smaller resolution")
    pre.add(f"{cam} write", ok, f"{spec.codec} writes {fps:.0f} fps here, needs {need:.0f} "
                                f"({cfg.write_headroom:g} x {spec.fps:g} fps){hint}")


def _check_disk(pre: Preflight, sess: Session, cfg: RecordConfig, scratch: Path, duration_s: float | None) -> None:
    where = scratch if scratch.exists() else sess.folder
    free = shutil.disk_usage(where).free
    rate = sum(pre.bytes_per_s.values())
    planned_s = duration_s if duration_s is not None else _NO_DURATION_S
    need = planned_s * rate * cfg.disk_margin + cfg.disk_reserve_bytes
    lasts_s = max(free - cfg.disk_reserve_bytes, 0) / rate if rate > 0 else float("inf")
    what = f"{planned_s:g} s take" if duration_s is not None else f"{planned_s / 60:g} min (no --duration given)"
    msg = (f"{free / 1e9:.1f} GB free, {rate / 1e6:.1f} MB/s to write: room for {lasts_s / 60:.1f} min "
           f"before the {cfg.disk_reserve_mb:g} MB reserve; a {what} needs {need / 1e9:.1f} GB")
    pre.add("disk", free >= need, msg)


def check_board(pre: Preflight, sess: Session, images: list[np.ndarray]) -> None:
    """Add to ``pre`` whether the head board's markers are found in ``images`` (ceiling frames) and large enough:
    the check `rig record`'s preflight and `rig preview`'s checks panel share."""
    from calibration.boards import load_board
    from calibration.detect import DetectorConfig, MarkerDetector

    if not images:
        pre.add("head board", False, "no ceiling frames to look at (see the ceiling camera's checks)")
        return
    board = load_board(sess.path(sess.boards.head))
    detector = MarkerDetector(board, DetectorConfig(edge_refine=False))
    best = max((detector.detect(img) for img in images), key=len)
    need = len(board.ids)
    ok = len(best) == need
    seen = ", ".join(str(i) for i in best.ids.tolist()) or "none"
    msg = (f"ceiling camera sees {len(best)} of {need} markers of {sess.boards.head} (ids {seen}; best of "
           f"{len(images)} frames)")
    if not ok:
        msg += ": put the head board in the ceiling camera's view (or --skip-check board)"
    pre.add("head board", ok, msg)


def _check_pulse(pre: Preflight, sess: Session) -> None:
    from rig.pulselight.client import PulseLightClient, PulseLightError

    light = sess.pulse_light
    try:
        with PulseLightClient(light.port, light.baud) as client:
            rtt_s = client.ping()
            firmware = client.version()
    except PulseLightError as exc:
        pre.add("pulse light", False, f"{exc} (or record with --no-pulses and mark the takes by hand)")
        return
    pre.add("pulse light", True, f"{light.port} answers in {rtt_s * 1000:.1f} ms, firmware {firmware}")


__all__ = ["CHECKS", "Check", "Preflight", "raw_bytes_per_s", "run_preflight"]
