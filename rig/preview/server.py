"""The preview's web server (aiohttp): the page, the MJPEG streams, the state JSON and the actions.

Every request needs the run's token (``?token=...`` in the URL, or the ``X-Rig-Token`` header): another page
open in the same browser cannot fire the light, change a camera or edit session.yaml, nor watch the cameras.
A request without it gets 403. Nothing is written anywhere but the session's session.yaml (and its lock file).

One worker thread (:class:`Views`) makes every picture a few times a second, whoever watches: JPEGs of both
cameras' frames (downscaled) and of the wall's signal view, the histograms, the markers and the overlays; the
stream handlers only send the newest JPEG, so more viewers cost no more encoding.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import os
import secrets
import shutil
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import web

from nlos_core.config import load_dataclass, to_plain
from nlos_core.errors import ConfigError, UserError
from rig.capture.camera import CameraError, SettingsReport, check_settings
from rig.preview.analysis import (
    CeilingAnalyser,
    SignalView,
    downscale,
    encode_jpeg,
    histogram,
    room_overlay,
)
from rig.preview.feed import ViewSink
from rig.session.manifest import CameraSettings, CameraSpec, Session, load_session
from rig.session.yamledit import set_session_keys

log = logging.getLogger(__name__)

CAMERAS = ("wall", "ceiling")
TOKEN_HEADER = "X-Rig-Token"
#: Widest JPEG the page gets (px); the overlays are in full-resolution px and scaled by the page.
STREAM_WIDTH_PX = 640
#: Settings the page may set, and their types.
SETTING_KEYS: dict[str, type] = {"exposure_ms": float, "gain": float, "white_balance_k": float, "focus": float,
                                 "auto_exposure": bool, "autofocus": bool}


@dataclass
class CameraView:
    """What the page shows of one camera: the newest JPEGs and the analysis of that frame."""

    jpeg: bytes | None = None
    signal_jpeg: bytes | None = None
    seq: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    # The last few JPEGs by seq: the page asks for the frame its overlay was computed on, so the two agree.
    recent: deque[tuple[int, bytes]] = field(default_factory=lambda: deque(maxlen=8))


class Views:
    """Makes every camera's pictures and analysis at ``fps`` on its own thread (see the module's text)."""

    def __init__(self, sinks: dict[str, ViewSink], sess: Session, fps: float, *, nice: int = 0) -> None:
        self.sinks = sinks
        self.nice = nice
        self.fps = fps
        self.views = {name: CameraView() for name in sinks}
        self.lock = threading.Lock()
        self.signal = SignalView()
        self.ceiling = _ceiling_analyser(sess)
        self.overlay = _room_overlay(sess)
        self.cpu_s = 0.0
        self.board_listener: Callable[[int, list[float] | None], None] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="preview-views", daemon=True)

    def start(self) -> Views:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        lower_thread_priority(self.nice)
        period = 1.0 / self.fps
        next_t = time.monotonic()
        while not self._stop.is_set():
            t0 = time.thread_time()
            for name, sink in self.sinks.items():
                try:
                    self._update(name, sink)
                except Exception:  # a bad frame must not end the preview; the log says what went wrong
                    log.exception("preview: analysing the %s frame failed", name)
            self.cpu_s += time.thread_time() - t0
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def _update(self, name: str, sink: ViewSink) -> None:
        snap = sink.snapshot()
        view = self.views[name]
        if snap.image is None or snap.seq == view.seq:
            return
        image = snap.image
        h, w = image.shape[:2]
        small = downscale(image, STREAM_WIDTH_PX)
        info: dict[str, Any] = {"width": w, "height": h, "frames": snap.frames, "dropped": snap.dropped,
                                "t_ns": snap.t_ns,
                                "fps": round(snap.fps, 2), "histogram": histogram(small)}
        signal_jpeg = None
        if name == "wall":
            signal_jpeg = encode_jpeg(self.signal.update(small))
        if name == "ceiling" and self.ceiling is not None:
            info["overlay"] = self.ceiling.analyse(image).as_dict()
            if self.board_listener is not None:
                self.board_listener(snap.t_ns, info["overlay"]["board_room_m"])
            if self.overlay is not None:
                info["room"] = self.overlay
        jpeg = encode_jpeg(small)
        with self.lock:
            view.jpeg, view.seq, view.info = jpeg, snap.seq, info
            view.recent.append((snap.seq, jpeg))
            if signal_jpeg is not None:
                view.signal_jpeg = signal_jpeg


def lower_thread_priority(nice: int) -> None:
    """Make the calling thread yield the CPU to the others (Linux: a thread's own nice value); 0: leave it."""
    if nice <= 0:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (OSError, AttributeError) as exc:  # not Linux, or not permitted: the preview just competes as usual
        log.debug("preview: cannot lower the thread's priority: %s", exc)


def _ceiling_analyser(sess: Session) -> CeilingAnalyser | None:
    from calibration.boards import load_board, load_charuco
    from calibration.camera import load_camera_info
    from calibration.room import load_room

    def optional(load: Callable[[Path], Any], rel: Path | None) -> Any:
        if rel is None:
            return None
        try:
            return load(sess.path(rel))
        except (UserError, OSError, ValueError) as exc:
            log.warning("preview: %s: %s (shown without it)", rel, exc)
            return None

    board = optional(load_board, sess.boards.head)
    cam = optional(load_camera_info, sess.calibration.ceiling_intrinsics)
    # The ChArUco corners and their coverage help only before the intrinsics exist (and cost a detection a frame).
    charuco = optional(load_charuco, sess.boards.charuco) if cam is None else None
    room = optional(load_room, sess.calibration.room)
    return CeilingAnalyser(board, charuco, cam, room, sess.cameras.ceiling.resolution)


def _room_overlay(sess: Session) -> dict[str, Any] | None:
    from calibration.camera import load_camera_info
    from calibration.room import load_room

    cal = sess.calibration
    if cal.ceiling_intrinsics is None or cal.room is None:
        return None
    try:
        cam = load_camera_info(sess.path(cal.ceiling_intrinsics))
        room = load_room(sess.path(cal.room))
    except (UserError, OSError, ValueError) as exc:
        log.warning("preview: no room overlay: %s", exc)
        return None
    if cam.size != sess.cameras.ceiling.resolution:
        return None
    return room_overlay(cam, room, sess.walking_area(), sorted(set(sess.head_heights_m().values())))


def _report_dict(report: SettingsReport | None) -> list[dict[str, Any]]:
    if report is None:
        return []
    return [{"name": r.name, "asked": _plain(r.asked), "got": _plain(r.got), "ok": r.ok, "note": r.note}
            for r in report.results]


def _plain(v: object) -> object:
    return list(v) if isinstance(v, tuple) else v


class PreviewServer:
    """The aiohttp application of one preview run; see the module's text.

    ``feeds`` maps a camera name to an object with a ``sink`` (:class:`ViewSink`) and optionally ``apply(spec)``
    and ``report`` (a :class:`rig.preview.feed.CameraFeed`); ``pulse`` fires one mark (None: no light here).
    """

    def __init__(self, session: Path, feeds: dict[str, Any], *, fps: float = 5.0,
                 pulse: Callable[[], dict[str, Any]] | None = None, recording: bool = False,
                 token: str | None = None, nice: int = 0, tracking: Any = None) -> None:
        self.session = Path(session)
        self.sess = load_session(self.session, require_files=False)
        self.feeds = feeds
        self.token = token or secrets.token_urlsafe(18)
        self.fps = fps
        self.pulse = pulse
        self.recording = recording
        self.fired: list[dict[str, Any]] = []
        self.checks: list[dict[str, Any]] = []
        self.views = Views({n: f.sink for n, f in feeds.items()}, self.sess, fps, nice=nice)
        self.tracking = tracking  # rig.preview.tracking.LiveTracking, or None
        if tracking is not None:
            self.views.board_listener = tracking.board_seen
        self.started_ns = time.monotonic_ns()
        self._lock = threading.Lock()  # one action at a time (fire, settings, session.yaml)
        self.closing = False  # set when the server stops: the streams end
        self.app = self._make_app()

    # -- the application ------------------------------------------------------------------------------------------

    def _make_app(self) -> web.Application:
        app = web.Application(middlewares=[self._token_middleware], client_max_size=64 * 1024)
        app.router.add_get("/", self._index)
        app.router.add_get("/stream/{camera}/{view}", self._stream)
        app.router.add_get("/frame/{camera}/{view}", self._frame)
        app.router.add_get("/api/state", self._state)
        app.router.add_post("/api/fire", self._fire)
        app.router.add_post("/api/region", self._region)
        app.router.add_post("/api/settings", self._settings)
        app.router.add_post("/api/checks", self._checks)
        return app

    @web.middleware
    async def _token_middleware(self, request: web.Request,
                                handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
                                ) -> web.StreamResponse:
        given = request.query.get("token") or request.headers.get(TOKEN_HEADER) or ""
        if not secrets.compare_digest(given.encode(), self.token.encode()):
            return web.Response(status=403, text="rig preview: this request needs the token printed by rig preview "
                                                 "(open the URL it printed)\n")
        return await handler(request)

    def _camera(self, request: web.Request, name: str | None = None) -> str:
        cam = name if name is not None else request.match_info["camera"]
        if cam not in self.feeds:
            raise web.HTTPNotFound(text=f"no camera {cam!r} (cameras: {', '.join(self.feeds)})\n")
        return cam

    async def _index(self, request: web.Request) -> web.Response:
        page = resources.files("rig.preview").joinpath("static/index.html").read_text(encoding="utf-8")
        config = {"token": self.token, "cameras": list(self.feeds), "fps": self.fps, "recording": self.recording,
                  "tracking": self.tracking is not None,
                  "session": self.sess.label if hasattr(self.sess, "label") else str(self.session)}
        page = page.replace("/*CONFIG*/null", json.dumps(config))
        return web.Response(text=page, content_type="text/html", headers={"Cache-Control": "no-store"})

    def _jpeg(self, cam: str, view: str, seq: int | None = None) -> tuple[bytes | None, int]:
        v = self.views.views[cam]
        with self.views.lock:
            if seq is not None and view == "frame":
                for s, data in v.recent:
                    if s == seq:
                        return data, s
            return (v.signal_jpeg if view == "signal" else v.jpeg), v.seq

    async def _frame(self, request: web.Request) -> web.Response:
        """One JPEG: the newest, or with ``?seq=N`` the frame the state's overlay of that seq was computed on."""
        cam = self._camera(request)
        seq = request.query.get("seq")
        data, _ = self._jpeg(cam, request.match_info["view"], int(seq) if seq and seq.isdigit() else None)
        if data is None:
            raise web.HTTPServiceUnavailable(text="no frame yet\n")
        return web.Response(body=data, content_type="image/jpeg", headers={"Cache-Control": "no-store"})

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        """multipart/x-mixed-replace MJPEG: the newest JPEG of the view whenever there is a new one, at most fps."""
        cam = self._camera(request)
        view = request.match_info["view"]
        if view not in ("frame", "signal"):
            raise web.HTTPNotFound(text=f"no view {view!r} (frame, signal)\n")
        resp = web.StreamResponse(headers={"Content-Type": "multipart/x-mixed-replace; boundary=frame",
                                           "Cache-Control": "no-store"})
        await resp.prepare(request)
        last = -1
        period = 1.0 / self.fps
        with contextlib.suppress(ConnectionResetError, asyncio.CancelledError):
            while not self.closing:
                data, seq = self._jpeg(cam, view)
                if data is not None and seq != last:
                    last = seq
                    await resp.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                     + str(len(data)).encode() + b"\r\n\r\n" + data + b"\r\n")
                await asyncio.sleep(period)
        return resp

    async def _state(self, request: web.Request) -> web.Response:
        cams: dict[str, Any] = {}
        for name, feed in self.feeds.items():
            try:
                since = int(request.query.get(f"since_{name}", "0") or 0)
            except ValueError:
                since = 0
            v = self.views.views[name]
            with self.views.lock:
                info = dict(v.info)
            spec: CameraSpec = getattr(self.sess.cameras, name)
            cams[name] = {**info, "seq": v.seq, "error": feed.sink.error,
                          "trace": [[t, round(b, 2)] for t, b in feed.sink.trace_since(since)],
                          "pulse_roi_px": spec.pulse_roi_px, "crop": None if spec.crop is None else
                          dataclasses.asdict(spec.crop), "settings": dataclasses.asdict(spec.settings),
                          "readback": _report_dict(getattr(feed, "report", None))}
        body = {"now_ns": time.monotonic_ns(), "cameras": cams, "fired": self.fired[-10:], "checks": self.checks,
                "pulse_light": self.pulse is not None, "recording": self.recording,
                "cpu_s": round(self.views.cpu_s, 3)}
        if self.tracking is not None:
            body["tracking"] = self.tracking.state()
        return web.json_response(body, dumps=lambda o: json.dumps(o, default=_plain))

    async def _fire(self, request: web.Request) -> web.Response:
        if self.pulse is None:
            return web.json_response({"ok": False, "error": "no pulse light here"}, status=409)
        t_ns = time.monotonic_ns()
        try:
            result = await asyncio.get_running_loop().run_in_executor(None, self._locked, self.pulse)
        except UserError as exc:
            return web.json_response({"ok": False, "error": str(exc)}, status=502)
        entry = {"t_ns": t_ns, **result}
        self.fired.append(entry)
        return web.json_response({"ok": True, **entry})

    def _locked(self, fn: Callable[[], Any]) -> Any:
        with self._lock:
            return fn()

    async def _region(self, request: web.Request) -> web.Response:
        """{camera, kind: pulse_roi | crop_square | crop_quad, points: [[x, y], ...] full-resolution px} -> saved."""
        try:
            body = await request.json()
            cam = self._camera(request, str(body["camera"]))
            key, value = region_value(str(body["kind"]), body["points"], getattr(self.sess.cameras, cam).resolution)
        except (ValueError, KeyError, TypeError) as exc:
            return web.json_response({"ok": False, "error": f"bad region: {exc}"}, status=400)

        def save() -> Session:
            return set_session_keys(self.session, {("cameras", cam, key): value}, command="rig preview")

        try:
            self.sess = await asyncio.get_running_loop().run_in_executor(None, self._locked, save)
        except UserError as exc:
            return web.json_response({"ok": False, "error": str(exc)}, status=409)
        sink = self.feeds[cam].sink
        if key == "pulse_roi_px":
            sink.roi_px = tuple(value)
        return web.json_response({"ok": True, "camera": cam, "key": f"cameras.{cam}.{key}", "value": value})

    async def _settings(self, request: web.Request) -> web.Response:
        """{camera, settings: {exposure_ms, ...}, save: bool} -> applied through the driver, read back, saved."""
        try:
            body = await request.json()
            cam = self._camera(request, str(body["camera"]))
            asked: dict[str, Any] = {k: SETTING_KEYS[k](v) if v is not None else None
                                     for k, v in dict(body["settings"]).items()}
        except (ValueError, KeyError, TypeError) as exc:
            return web.json_response({"ok": False, "error": f"bad settings: {exc}"}, status=400)
        feed = self.feeds[cam]
        spec: CameraSpec = getattr(self.sess.cameras, cam)
        try:  # checked as session.yaml's loader checks them, before anything reaches the camera
            settings = load_dataclass(CameraSettings, {**to_plain(spec.settings), **asked},
                                      "rig preview settings", f"cameras.{cam}.settings")
        except ConfigError as exc:
            return web.json_response({"ok": False, "error": str(exc)}, status=400)
        new_spec = dataclasses.replace(spec, settings=settings)
        loop = asyncio.get_running_loop()
        try:
            if not hasattr(feed, "apply"):
                raise CameraError(f"camera {cam}: settings cannot change while rig record records")
            report = await loop.run_in_executor(None, self._locked, lambda: feed.apply(new_spec))
            if body.get("save"):
                values: dict[tuple[str, ...], Any] = {("cameras", cam, "settings", k): v for k, v in asked.items()}
                self.sess = await loop.run_in_executor(
                    None, self._locked, lambda: set_session_keys(self.session, values, command="rig preview"))
            else:
                self.sess = dataclasses.replace(self.sess, cameras=dataclasses.replace(
                    self.sess.cameras, **{cam: new_spec}))
        except UserError as exc:
            return web.json_response({"ok": False, "error": str(exc)}, status=409)
        return web.json_response({"ok": True, "readback": _report_dict(report), "saved": bool(body.get("save"))})

    async def _checks(self, request: web.Request) -> web.Response:
        self.checks = await asyncio.get_running_loop().run_in_executor(None, self._locked, self.run_checks)
        return web.json_response({"ok": True, "checks": self.checks})

    def run_checks(self) -> list[dict[str, Any]]:
        """The recorder's preflight checks that need no second opening of the cameras, with their verdicts."""
        from rig.record import preflight

        pre = preflight.Preflight()
        for name, feed in self.feeds.items():
            report = getattr(feed, "report", None)
            if report is None:
                continue
            try:
                warnings = check_settings(report, getattr(self.sess.cameras, name), name=name)
                pre.add(f"{name} settings", True, "; ".join(warnings) or "all settings accepted")
            except CameraError as exc:
                pre.add(f"{name} settings", False, str(exc))
            snap = feed.sink.snapshot()
            spec: CameraSpec = getattr(self.sess.cameras, name)
            ok = snap.fps >= 0.9 * spec.fps
            pre.add(f"{name} rate", ok, f"{snap.fps:.1f} fps measured, {spec.fps:g} asked; {snap.dropped} dropped")
        free_mb = shutil.disk_usage(self.session).free / 1e6
        pre.add("disk", free_mb > 1000, f"{free_mb:.0f} MB free on the session's disk")
        ceiling = self.feeds.get("ceiling")
        snap = ceiling.sink.snapshot() if ceiling is not None else None
        if snap is not None and snap.image is not None and self.sess.boards.head is not None:
            preflight.check_board(pre, self.sess, [snap.image])
        if self.pulse is not None:
            pre.add("pulse light", bool(self.fired) and "error" not in self.fired[-1],
                    "fired from this page" if self.fired else "not fired yet: press Fire")
        return [{"name": c.name, "ok": c.ok, "message": c.message} for c in pre.checks]


def region_value(kind: str, points: list[list[float]], resolution: tuple[int, int]) -> tuple[str, Any]:
    """A shape drawn on the page -> (the camera key, its value in full-resolution px, clipped to the image).

    ``pulse_roi``: two corners -> ``pulse_roi_px`` [x, y, w, h]; ``crop_square``: two corners -> ``crop``
    {square_px: [x, y, side]} (the side the smaller of the box's); ``crop_quad``: four corners TL, TR, BR, BL ->
    ``crop`` {quad_px: [[x, y] x 4]}.
    """
    w, h = resolution
    pts = [(min(max(float(p[0]), 0.0), w - 1.0), min(max(float(p[1]), 0.0), h - 1.0)) for p in points]
    if kind in ("pulse_roi", "crop_square"):
        if len(pts) != 2:
            raise ValueError(f"{kind} needs 2 corners, got {len(pts)}")
        x0, x1 = sorted(round(p[0]) for p in pts)
        y0, y1 = sorted(round(p[1]) for p in pts)
        if x1 - x0 < 1 or y1 - y0 < 1:
            raise ValueError("the box is empty")
        if kind == "pulse_roi":
            return "pulse_roi_px", [x0, y0, x1 - x0, y1 - y0]
        side = min(x1 - x0, y1 - y0)
        return "crop", {"square_px": [x0, y0, side]}
    if kind == "crop_quad":
        if len(pts) != 4:
            raise ValueError(f"crop_quad needs 4 corners, got {len(pts)}")
        return "crop", {"quad_px": [[round(x, 1), round(y, 1)] for x, y in pts]}
    raise ValueError(f"unknown kind {kind!r} (pulse_roi, crop_square, crop_quad)")


def settings_dict(settings: CameraSettings) -> dict[str, Any]:
    return dataclasses.asdict(settings)
