"""``rig preview SESSION``: open both cameras and the pulse light, serve the page until Ctrl-C, release everything.

The cameras are opened with the manifest's settings through the capture drivers ``rig record`` uses; the
pulse light's serial port is opened at the first Fire (and kept open until the preview stops), so ``rig pulse``
can still be run before that. Ctrl-C (SIGINT) or SIGTERM stops the server, the camera threads and closes the
serial port, then exits 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from aiohttp import web

from nlos_core.errors import ConfigError, UserError
from rig.capture.camera import Camera
from rig.preview.feed import CameraFeed
from rig.preview.server import CAMERAS, PreviewServer
from rig.session.manifest import CameraSpec, Session, load_session

log = logging.getLogger(__name__)

DEFAULT_PORT = 8750
LOOPBACK = "127.0.0.1"


class PulseFirer:
    """Fires one mark of the session's pulse light through :mod:`rig.pulselight.client` (port opened on first use)."""

    def __init__(self, sess: Session) -> None:
        self.light = sess.pulse_light
        self._client: Any = None
        self._lock = threading.Lock()

    def __call__(self) -> dict[str, Any]:
        from rig.pulselight.client import PulseLightClient, PulseLightError, fire_mark

        with self._lock:
            try:
                if self._client is None:
                    client = PulseLightClient(self.light.port, self.light.baud)
                    client.open()
                    self._client = client
                records = fire_mark(self._client, self.light)
            except PulseLightError:
                self._close_locked()  # the next Fire opens the port again
                raise
        return {"pulses": len(records), "port": self.light.port,
                "host_ns": [r.t_host_after_ns for r in records]}

    def _close_locked(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            with contextlib.suppress(OSError, UserError):
                client.close()

    def close(self) -> None:
        with self._lock:
            self._close_locked()


def check_host(host: str) -> str | None:
    """-> a warning when ``host`` opens the preview beyond this machine (None for a loopback address)."""
    try:
        if ipaddress.ip_address(host).is_loopback:
            return None
    except ValueError:
        if host == "localhost":
            return None
    return (f"rig preview: warning: --host {host} lets other machines on that network see the cameras; anyone with "
            "the URL's token can fire the light and edit session.yaml")


def open_feeds(sess: Session, sim_led: Path | None) -> dict[str, CameraFeed]:
    """Start a reader for each camera; a camera that cannot be opened is reported on its panel (and logged)."""
    feeds: dict[str, CameraFeed] = {}
    for name in CAMERAS:
        spec: CameraSpec = getattr(sess.cameras, name)
        wrap = None
        if sim_led is not None:
            from rig.sim.led_camera import LedCamera

            def wrap(cam: Camera, spec: CameraSpec = spec) -> Camera:
                return LedCamera.for_spec(cam, spec, sim_led)

        feed = CameraFeed(name, spec, sess.folder, wrap=wrap)
        try:
            feed.start()
        except UserError as exc:
            feed.sink.error = str(exc)
            print(f"rig preview: warning: {exc}", file=sys.stderr)
        feeds[name] = feed
    return feeds


async def serve(server: PreviewServer, host: str, port: int) -> None:
    """Serve ``server`` on host:port until SIGINT/SIGTERM; prints the URL on a line of its own once it serves."""
    runner = web.AppRunner(server.app, handle_signals=False, access_log=None, shutdown_timeout=1.0)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    try:
        await site.start()
    except OSError as exc:
        await runner.cleanup()
        raise UserError(f"cannot serve on {host}:{port}: {exc.strerror or exc} (choose another --port)") from None
    bound = runner.addresses[0][1] if runner.addresses else port
    shown = f"[{host}]" if ":" in host else host
    print(f"rig preview of {server.session}: open this URL in a browser (Ctrl-C stops):", flush=True)
    print(f"http://{shown}:{bound}/?token={server.token}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        server.closing = True
        await runner.cleanup()


def run_preview(session: Path, *, host: str = LOOPBACK, port: int = DEFAULT_PORT, fps: float = 5.0,
                sim_led: Path | None = None, model: Path | None = None) -> int:
    """The ``rig preview`` command; -> exit code. Releases the cameras and the serial port however it ends."""
    if not 0 < fps <= 30:
        raise ConfigError("command line", "--fps", f"expected 0 < fps <= 30, got {fps}")
    if not 0 <= port <= 65535:
        raise ConfigError("command line", "--port", f"expected a port 0..65535, got {port}")
    sess = load_session(Path(session), require_files=False)
    warning = check_host(host)
    if warning:
        print(warning, file=sys.stderr)
    tracking = None
    if model is not None:
        from rig.preview.tracking import load_tracking

        tracking = load_tracking(model, sess)
    feeds = open_feeds(sess, sim_led)
    firer = PulseFirer(sess)
    server = PreviewServer(sess.folder, feeds, fps=fps, pulse=firer, tracking=tracking)
    if tracking is not None:
        feeds["wall"].sink.listeners.append(tracking.offer)
        tracking.start()
    server.views.start()
    try:
        asyncio.run(serve(server, host, port))
    finally:
        server.views.stop()
        for feed in feeds.values():
            feed.stop()
        if tracking is not None:
            tracking.stop()
        firer.close()
    print("rig preview: stopped; cameras and pulse light released", flush=True)
    return 0
