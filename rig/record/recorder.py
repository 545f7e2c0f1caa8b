"""``rig record``: record one take from both cameras, with pulses, into ``SESSION/raw/<take>/``.

Order of a take: checks (:mod:`rig.record.preflight`), both cameras opened and their settings
applied, one grab thread + bounded queue + writer thread per camera (:mod:`rig.record.stream`),
``lead_s`` after both deliver the start mark, the stop mark so that ``trail_s`` of recording follows
it, then the streams are drained and closed, the take summary written and the take appended to
session.yaml. ``take.json`` (:mod:`rig.session.take`) says at every moment what is on disk.

Stops: ``--duration`` reached; Ctrl-C (the stop mark is fired and the take finalized; a second
Ctrl-C skips the mark); free disk space below ``disk_reserve_mb`` (a clean stop, the take is kept);
a camera that stalls or a write that fails (the take is kept but marked failed, see
:func:`rig.record.recover.recover_take` to register it anyway); every file source at its end (a
warning: no stop mark was fired).

After the take, each stream's delivered rate and the time its frames cover are checked
(:mod:`rig.session.timing`): a stream below 0.98 x its asked rate, or covering more than 0.5 s more or
less than the other, fails the take (kept on disk, not registered; ``--recover`` registers it anyway).
"""

from __future__ import annotations

import concurrent.futures
import logging
import shutil
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from nlos_core.atomic import atomic_write
from nlos_core.config import to_plain
from nlos_core.errors import ConfigError, MediaError, UserError
from rig.record.config import LIVE_CODECS, RecordConfig
from rig.record.memory import frame_bytes, queue_sizes, total_ram_bytes
from rig.record.preflight import CAMERAS, Preflight, run_preflight
from rig.record.status import StatusDisplay, disk_free, format_summary, status_line
from rig.record.stream import CameraStream, FrameTapHook, TimestampLog, WriteHook, open_sink, video_name
from rig.session.edit import append_take, take_entry
from rig.session.manifest import CameraSpec, PulseLight, Session, load_session
from rig.session.take import (
    PULSE_LOG,
    SUMMARY_NAME,
    new_manifest,
    refuse_existing,
    take_folder,
    unfinished_takes,
    write_manifest,
)

log = logging.getLogger(__name__)

CameraFactory = Callable[[str, CameraSpec], Any]
"""``(camera name, spec) -> an unopened rig.capture.Camera``."""

_MANIFEST_EVERY_S = 1.0
_TICK_S = 0.05


@dataclass(frozen=True)
class TakeResult:
    """The outcome of a take: its folder, final state, take.json contents and the printed summary."""

    folder: Path
    state: str
    manifest: dict[str, Any]
    summary: str

    @property
    def ok(self) -> bool:
        return self.state == "complete" and bool(self.manifest.get("registered"))


def train_s(light: PulseLight) -> float:
    """-> seconds one mark's pulse train lasts (pulses and the gaps between them)."""
    return light.pulses * light.pulse_s + (light.pulses - 1) * light.gap_s


def check_live_codecs(sess: Session) -> None:
    """ConfigError for a camera whose codec cannot be recorded live (see record_config.LIVE_CODECS)."""
    for cam in CAMERAS:
        codec = getattr(sess.cameras, cam).codec
        if codec not in LIVE_CODECS:
            raise ConfigError(sess.manifest, f"cameras.{cam}.codec",
                              f"{codec} cannot be recorded live: an MP4 killed mid-write cannot be read at all; "
                              f"expected one of {', '.join(LIVE_CODECS)} (MJPG for a small lossy ceiling stream)")


def source_timestamps(sess: Session, spec: CameraSpec) -> Path | None:
    """-> ``<stem>_timestamps.csv`` beside a file source, where there is one (its frame numbers are replayed)."""
    from rig.capture.factory import source_kind

    if source_kind(spec.source) != "file":
        return None
    src = sess.path(Path(str(spec.source).removeprefix("file://")))
    candidate = src.with_name(f"{src.stem}_timestamps.csv")
    return candidate if candidate.is_file() else None


class _StopRequest:
    """Ctrl-C while recording: the first asks for a clean stop (with the stop mark), the second for an immediate one."""

    def __init__(self) -> None:
        self.count = 0
        self._old: Any = None
        self._installed = False

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        log.warning("Ctrl-C: %s", "stopping the take (firing the stop mark; Ctrl-C again to skip it)"
                    if self.count == 1 else "stopping now")

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._old)


def record_take(session: Path, take: str, *, duration_s: float | None = None, config: RecordConfig | None = None,
                pulses: bool = True, skip: frozenset[str] = frozenset(), skip_preflight: bool = False,
                overwrite: bool = False, subject: str | None = None, outfit: str | None = None, notes: str = "",
                status_out: TextIO | None = None, echo: TextIO | None = None,
                camera_factory: CameraFactory | None = None, before_write: WriteHook | None = None,
                frame_tap: FrameTapHook | None = None) -> TakeResult:
    """Record take ``take`` of the session at ``session``; -> its result (also printed to ``echo``).

    ``camera_factory(name, spec)`` -> an unopened rig.capture Camera replaces :func:`rig.capture.open_camera`
    for the take itself (benchmarks use it for simulated cameras; the preflight still opens the real ones).
    ``before_write(camera, frame number)`` runs in each writer thread before each frame is written (benchmarks
    and tests stall the writer with it). ``frame_tap(camera, frame)`` gets each grabbed frame on the grab thread
    (``rig record --preview``); it must return at once.

    Raises UserError before anything is written for a refused take name, a failed preflight or a camera
    that cannot be opened; once recording, problems end the take and show in the result's ``state``.
    """
    cfg = config or RecordConfig()
    sess = load_session(Path(session))
    check_live_codecs(sess)
    for unfinished in unfinished_takes(sess.folder):
        if unfinished.name != take:
            log.warning("%s", unfinished.message)
    registered = take in [t.name for t in sess.takes]
    refuse_existing(sess.folder, take, registered, overwrite)
    use_pulses = pulses and (cfg.start_pulse or cfg.stop_pulse)
    if duration_s is not None:
        _check_duration(duration_s, cfg, sess.pulse_light, use_pulses)
    folder = take_folder(sess.folder, take)
    pre: Preflight | None = None
    if not skip_preflight:
        pre = run_preflight(sess, cfg, scratch=folder.parent, duration_s=duration_s, pulses=use_pulses, skip=skip)
        _echo(echo, pre.format())
        if not pre.ok:
            bad = [c for c in pre.checks if not c.ok]
            # Where the report was just printed, name the failed checks only; otherwise say what failed.
            failed = ", ".join(c.name for c in bad) if echo else "; ".join(f"{c.name}: {c.message}" for c in bad)
            raise UserError(f"preflight failed, nothing recorded: {failed} (fix what failed, or skip a check with "
                           f"--skip-check NAME, or all with --skip-preflight)")
    if cfg.keep_frame_memory:
        from rig.record.memory import keep_frame_memory

        keep_frame_memory()
    recorder = _Recorder(sess, take, folder, cfg, duration_s=duration_s, pulses=use_pulses, status_out=status_out,
                         before_write=before_write, frame_tap=frame_tap)
    recorder.open(overwrite=overwrite, camera_factory=camera_factory)
    try:
        recorder.run(pre)
    finally:
        recorder.close()
    manifest = recorder.finish(replace=overwrite and registered, subject=subject, outfit=outfit, notes=notes)
    summary = format_summary(manifest)
    _echo(echo, summary)
    return TakeResult(folder, manifest["state"], manifest, summary)


def _echo(out: TextIO | None, text: str) -> None:
    if out is not None:
        out.write(text + "\n")
        out.flush()


def _check_duration(duration_s: float, cfg: RecordConfig, light: PulseLight, pulses: bool) -> None:
    marks = (train_s(light) * (int(cfg.start_pulse) + int(cfg.stop_pulse))) if pulses else 0.0
    least = cfg.lead_s + marks + cfg.trail_s
    if duration_s <= least:
        raise UserError(f"--duration {duration_s:g}: too short for lead_s {cfg.lead_s:g} s, the marks "
                       f"({marks:.2f} s) and trail_s {cfg.trail_s:g} s; expected more than {least:.2f} s")


class _Recorder:
    """The running take: cameras, streams, pulse light, the manifest (one instance per take)."""

    def __init__(self, sess: Session, take: str, folder: Path, cfg: RecordConfig, *, duration_s: float | None,
                 pulses: bool, status_out: TextIO | None, before_write: WriteHook | None = None,
                 frame_tap: FrameTapHook | None = None) -> None:
        self.sess, self.take, self.folder, self.cfg = sess, take, folder, cfg
        self.before_write = before_write
        self.frame_tap = frame_tap
        self.warnings: list[str] = []
        self.duration_s = duration_s
        self.pulses = pulses
        self.display = StatusDisplay(status_out)
        self.cameras: dict[str, Any] = {}
        self.streams: dict[str, CameraStream] = {}
        self.client: Any = None
        self.pulse_records: list[tuple[str, Any]] = []
        self.pulse_errors: list[str] = []
        self.manifest: dict[str, Any] = {}
        self.stop_reason: str | None = None
        self.t0_ns: int | None = None
        self.t_end_ns: int | None = None
        self.early_stop = False

    # --- set-up ------------------------------------------------------------------------------------

    def open(self, *, overwrite: bool, camera_factory: CameraFactory | None = None) -> None:
        """Open both cameras (settings applied and checked) and the pulse light, then create the take folder."""
        from rig.capture import check_settings, open_camera

        reports: dict[str, str] = {}
        warnings: list[str] = []
        try:
            for cam in CAMERAS:
                spec: CameraSpec = getattr(self.sess.cameras, cam)
                if camera_factory is not None:
                    camera = camera_factory(cam, spec)
                else:
                    camera = open_camera(spec, name=cam, folder=self.sess.folder, replay=self.cfg.replay,
                                         timestamps=source_timestamps(self.sess, spec))
                self.cameras[cam] = camera
                camera.open()
                report = camera.apply(spec)
                reports[cam] = report.format()
                warnings.extend(check_settings(report, spec, name=cam))
            if self.pulses:
                from rig.pulselight.client import PulseLightClient

                light = self.sess.pulse_light
                self.client = PulseLightClient(light.port, light.baud)
                self.client.open()
        except BaseException:
            self.close()
            raise
        if overwrite and self.folder.exists():
            log.warning("--overwrite: replacing %s", self.folder)
            shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.manifest = new_manifest(self.take, self.sess.folder, config=to_plain(self.cfg),
                                     duration_s_planned=self.duration_s, pulses_enabled=self.pulses,
                                     settings=reports, settings_warnings=warnings,
                                     pulse_light=to_plain(self.sess.pulse_light) if self.pulses else None)
        budget = self.cfg.queue_budget_bytes(total_ram_bytes())
        # The frame size is the camera's own (after open: what it delivers), the rate the one asked.
        sizes = queue_sizes({cam: (frame_bytes(self.cameras[cam].resolution), getattr(self.sess.cameras, cam).fps)
                             for cam in CAMERAS}, budget, self.cfg.queue_frames)
        self.manifest["queue_budget_bytes"] = None if self.cfg.queue_frames is not None else budget
        try:
            for cam in CAMERAS:
                spec = getattr(self.sess.cameras, cam)
                camera = self.cameras[cam]
                name = video_name(cam, spec.codec)
                sink = open_sink(self.folder / name, spec.codec, spec.fps, spec.resolution, self.cfg.fsync_every_s)
                ts_name = f"{cam}_timestamps.csv"
                fast = self._is_fast_file(spec)
                self.streams[cam] = CameraStream(
                    cam, camera, sink, TimestampLog(self.folder / ts_name), queue_frames=sizes[cam].frames,
                    stall_timeout_s=self.cfg.stall_timeout_s, fsync_every_s=self.cfg.fsync_every_s,
                    wait_when_full=fast, priority="normal" if fast else self.cfg.priority,
                    before_write=self.before_write, frame_tap=self.frame_tap)
                self.manifest["streams"][cam] = {
                    "video": name, "codec": spec.codec, "timestamps": ts_name, "fps": spec.fps,
                    "resolution": list(spec.resolution), "source": str(spec.source), "finalized": False,
                    "properties": _plain_properties(camera), "queue_frames": sizes[cam].frames,
                    "queue_s": round(sizes[cam].seconds, 2), "queue_bytes": sizes[cam].bytes,
                    # A file replayed as fast as it decodes is not paced: its host times say nothing of a rate.
                    "paced": not fast}
            write_manifest(self.folder, self.manifest)
        except (MediaError, OSError) as exc:
            self._abort_open(exc)
            raise UserError(f"{self.folder}: cannot start writing the take: {exc}") from exc

    def _abort_open(self, exc: Exception) -> None:
        for stream in self.streams.values():
            stream.close_files()
        self.close()
        self.manifest.update(state="failed", error=f"cannot start writing: {exc}")
        try:
            write_manifest(self.folder, self.manifest)
        except MediaError:
            log.error("%s: cannot write take.json either", self.folder)

    def _is_fast_file(self, spec: CameraSpec) -> bool:
        from rig.capture.factory import source_kind

        return self.cfg.replay == "fast" and source_kind(spec.source) == "file"

    def close(self) -> None:
        for camera in self.cameras.values():
            try:
                camera.close()
            except Exception:  # closing must not hide the take's own outcome
                log.exception("closing camera %s", getattr(camera, "name", "?"))
        if self.client is not None:
            try:
                self.client.close()
            except Exception:
                log.exception("closing the pulse light")
            self.client = None

    # --- the take ----------------------------------------------------------------------------------

    def run(self, pre: Preflight | None) -> None:
        if pre is not None:
            self.manifest["preflight"] = pre.as_dict()
        from rig.record.priority import recording_thread

        paced = any(m.get("paced", True) for m in self.manifest["streams"].values())
        with _StopRequest() as stop, recording_thread(self.cfg.priority if paced else "normal"), \
                concurrent.futures.ThreadPoolExecutor(1, "pulse") as pool, self.display.logging_above():
            for s in self.streams.values():
                s.start()
            self._wait_first_frames(stop)
            self.t0_ns = time.monotonic_ns()
            self.manifest["t0_ns"] = self.t0_ns
            log.info("take %s recording", self.take)
            self._loop(stop, pool)
            for s in self.streams.values():
                s.stop()
            self._drain()
            self.t_end_ns = time.monotonic_ns()

    def _wait_first_frames(self, stop: _StopRequest) -> None:
        deadline = time.monotonic() + self.cfg.stall_timeout_s + 1.0
        while time.monotonic() < deadline and not stop.count:
            if all(s.stats.grabbed > 0 or s.ended.is_set() for s in self.streams.values()):
                return
            time.sleep(0.01)

    def _loop(self, stop: _StopRequest, pool: concurrent.futures.ThreadPoolExecutor) -> None:
        cfg, light = self.cfg, self.sess.pulse_light
        assert self.t0_ns is not None
        t0 = self.t0_ns / 1e9
        start_mark: concurrent.futures.Future[list[Any]] | None = None
        stop_mark: concurrent.futures.Future[list[Any]] | None = None
        stopping_at: float | None = None  # monotonic time the streams stop
        last_status = last_manifest = 0.0
        stop_at_s = None if self.duration_s is None else self.duration_s - cfg.trail_s - (
            train_s(light) if self.pulses and cfg.stop_pulse else 0.0)
        while True:
            now = time.monotonic()
            elapsed = now - t0
            if self.pulses and cfg.start_pulse and start_mark is None and elapsed >= cfg.lead_s:
                start_mark = pool.submit(self._fire, "start")
            failed = [s for s in self.streams.values() if s.failed]
            if failed:
                self.stop_reason = "; ".join(_failure_text(s) for s in failed)
                break
            if all(s.ended.is_set() for s in self.streams.values()):
                if self.stop_reason is None:
                    self.stop_reason = "every source reached its end"
                    self.warnings.append(self._sources_ended_warning(elapsed, stop_mark is not None))
                break
            if stop.count >= 2:
                self.stop_reason = "stopped by a second Ctrl-C"
                break
            if stopping_at is None:
                reason = None
                if stop.count == 1:
                    reason = "stopped by Ctrl-C"
                elif stop_at_s is not None and elapsed >= stop_at_s:
                    reason = f"--duration {self.duration_s:g} s reached"
                elif disk_free(self.folder) < cfg.disk_reserve_bytes:
                    reason = (f"free disk space fell below the reserve of {cfg.disk_reserve_mb:g} MB "
                              f"(disk_reserve_mb): stopped before the disk fills")
                    self.early_stop = True
                    log.error("%s: %s", self.take, reason)
                if reason is not None:
                    self.stop_reason = reason
                    started = start_mark is not None or not cfg.start_pulse
                    if self.pulses and cfg.stop_pulse and stop.count < 2 and started:
                        if start_mark is not None:
                            start_mark.result()  # the start train must be over before the stop train
                        stop_mark = pool.submit(self._fire, "stop")
                    stopping_at = float("inf")
            if stopping_at == float("inf") and (stop_mark is None or stop_mark.done()):
                stopping_at = time.monotonic() + cfg.trail_s
            if stopping_at is not None and now >= stopping_at:
                break
            if now - last_status >= cfg.status_interval_s:
                self._show_status(elapsed)
                last_status = now
            if now - last_manifest >= _MANIFEST_EVERY_S:
                self._update_manifest()
                last_manifest = now
            time.sleep(_TICK_S)
        self._show_status(time.monotonic() - t0, force=True)
        for fut in (start_mark, stop_mark):
            if fut is not None:
                try:
                    fut.result(timeout=30)
                except concurrent.futures.TimeoutError:
                    self.pulse_errors.append("a pulse command did not return within 30 s")

    def _sources_ended_warning(self, elapsed_s: float, stop_fired: bool) -> str:
        """-> what to say when the take ended because every source did (file cameras running out)."""
        text = f"the take ended at {elapsed_s:.2f} s because its sources ended, not by --duration or Ctrl-C"
        if self.duration_s is not None and elapsed_s < self.duration_s:
            text += f" ({self.duration_s - elapsed_s:.2f} s short of --duration {self.duration_s:g} s)"
        if self.pulses and self.cfg.stop_pulse and not stop_fired:
            text += ": no stop mark was fired, so the take has no end mark (mark its end by hand, or re-record)"
        log.warning("%s: %s", self.take, text)
        return text

    def _fire(self, mark: str) -> list[Any]:
        from rig.pulselight.client import PulseLightError, fire_mark

        try:
            records = fire_mark(self.client, self.sess.pulse_light)
        except PulseLightError as exc:
            msg = f"{mark} mark failed: {exc}"
            log.error("%s: %s (the take goes on; mark it by hand)", self.take, msg)
            self.pulse_errors.append(msg)
            return []
        self.pulse_records.extend((mark, r) for r in records)
        log.info("%s mark fired: %d pulse(s)", mark, len(records))
        return list(records)

    def _show_status(self, elapsed: float, *, force: bool = False) -> None:
        free = disk_free(self.folder)
        self.display.update([status_line(s, free, elapsed) for s in self.streams.values()], force=force)

    def _drain(self) -> None:
        # A writer may be as far behind as its queue holds (seconds of stall): give it that, and a minute more.
        wait_s = 60.0 + max((float(m.get("queue_s") or 0.0) for m in self.manifest["streams"].values()), default=0.0)
        for s in self.streams.values():
            if not s.join(timeout_s=wait_s):
                s.error = s.error or UserError(f"camera {s.name}: the writer did not finish within {wait_s:.0f} s")
                s.error_kind = s.error_kind or "write"

    # --- after -------------------------------------------------------------------------------------

    def _update_manifest(self) -> None:
        for cam, s in self.streams.items():
            self.manifest["streams"][cam].update(s.status())
        self.manifest["pulses"] = [_pulse_dict(m, r) for m, r in self.pulse_records]
        try:
            write_manifest(self.folder, self.manifest)
        except MediaError as exc:  # a full disk: the streams notice too
            log.error("%s: cannot update take.json (%s)", self.take, exc)

    def finish(self, *, replace: bool, subject: str | None, outfit: str | None, notes: str) -> dict[str, Any]:
        """Write the final take.json, pulses.csv and summary.txt; register a complete take in session.yaml."""
        from rig.session.take import utc_now

        m = self.manifest
        failed = [s for s in self.streams.values() if s.failed]
        for cam, s in self.streams.items():
            m["streams"][cam].update(s.status(), finalized=s.done.is_set())
        m["pulses"] = [_pulse_dict(mk, r) for mk, r in self.pulse_records]
        m["pulse_errors"] = self.pulse_errors
        m["stop_reason"] = self.stop_reason
        m["finished_utc"] = utc_now()
        if self.t0_ns is not None and self.t_end_ns is not None:
            m["recorded_s"] = round((self.t_end_ns - self.t0_ns) / 1e9, 3)
        m["warnings"] = list(self.warnings)
        m["timing_errors"] = [] if failed else self._timing_errors()  # a stalled camera says so already
        m["state"] = "failed" if failed or m["timing_errors"] or any(s.stats.written == 0
                                                                     for s in self.streams.values()) else "complete"
        if m["state"] == "failed":
            m["error"] = "; ".join([_failure_text(s) for s in failed] + m["timing_errors"]) \
                or "a camera recorded no frames"
        if self.pulse_records:
            from rig.pulselight.client import write_pulse_log

            write_pulse_log(self.folder / PULSE_LOG, self.pulse_records)
        write_manifest(self.folder, m)
        if m["state"] == "complete":
            self._register(m, replace=replace, subject=subject, outfit=outfit, notes=notes)
        atomic_write(self.folder / SUMMARY_NAME, format_summary(m) + "\n")
        return m

    def _timing_errors(self) -> list[str]:
        """-> the streams' rate and duration errors (rig.session.timing); none for files replayed fast."""
        from rig.session.timing import StreamTiming, timing_errors

        if any(not self.manifest["streams"][cam].get("paced", True) for cam in self.streams):
            return []
        timings = []
        for cam, s in self.streams.items():
            asked = float(getattr(self.sess.cameras, cam).fps)
            fit = s.stats.fit
            timings.append(StreamTiming(cam, asked, fit.fps(), fit.covered_s(asked), fit.span_s))
        errors = timing_errors(timings)
        for e in errors:
            log.error("%s: %s", self.take, e)
        return errors

    def _register(self, m: dict[str, Any], *, replace: bool, subject: str | None, outfit: str | None,
                  notes: str) -> None:
        rel = Path("raw") / self.take
        streams = m["streams"]
        entry = take_entry(self.take, rel / streams["wall"]["video"], rel / streams["ceiling"]["video"],
                           wall_timestamps=rel / streams["wall"]["timestamps"],
                           ceiling_timestamps=rel / streams["ceiling"]["timestamps"],
                           subject=subject, outfit=outfit, notes=notes)
        try:
            append_take(self.sess.folder, entry, replace=replace)
        except ConfigError as exc:
            m["error"] = f"recorded, but not registered in session.yaml: {exc}"
            log.error("%s", m["error"])
        else:
            m["registered"] = True
        write_manifest(self.folder, m)


def _failure_text(s: CameraStream) -> str:
    if s.error_kind == "stall":
        return f"camera {s.name} stalled: {s.error}"
    if s.error_kind == "write":
        return f"writing camera {s.name}'s video failed: {s.error}"
    return f"camera {s.name} failed: {s.error}"


def _pulse_dict(mark: str, record: Any) -> dict[str, Any]:
    return {"mark": mark, "index": int(record.index), "pulse_ms": float(record.pulse_ms),
            "t_host_before_ns": int(record.t_host_before_ns), "t_host_after_ns": int(record.t_host_after_ns),
            "device_us": None if record.device_us is None else int(record.device_us)}


def _plain_properties(camera: Any) -> dict[str, Any]:
    try:
        return {str(k): v for k, v in camera.properties().items()}
    except Exception:  # a device that cannot report: not worth failing the take over
        return {}


__all__ = ["TakeResult", "check_live_codecs", "record_take", "source_timestamps", "train_s"]
