"""``rig record --preview``: the page served on its own thread, fed by the recorder's grab threads through taps.

The recorder owns the cameras and the serial port while it records, so this page shows and analyses the frames
it grabs (each through a :class:`~rig.preview.feed.FrameTap` that never blocks the grab thread) and can still set
the regions in session.yaml (under the lock the recorder takes to register the take); Fire and the camera
settings are the recorder's alone while it records.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
from pathlib import Path
from typing import Any

from aiohttp import web

from nlos_core.errors import UserError
from rig.preview.feed import FrameTap
from rig.preview.run import LOOPBACK, check_host
from rig.preview.server import CAMERAS, PreviewServer, lower_thread_priority
from rig.session.manifest import load_session

log = logging.getLogger(__name__)

#: The nice value of the preview's threads while rig record records.
RECORDING_NICE = 10


class _Tapped:
    """A feed the server can show: the tap is its sink; no ``apply`` (settings are the recorder's)."""

    def __init__(self, tap: FrameTap) -> None:
        self.sink = tap
        self.report = None


class RecordingPreview:
    """Serve the preview of a recording on host:port from a thread; :meth:`offer` is the recorder's frame tap."""

    def __init__(self, session: Path, *, host: str = LOOPBACK, port: int = 0, fps: float = 5.0) -> None:
        sess = load_session(Path(session), require_files=False)
        self.taps = {cam: FrameTap(cam, getattr(sess.cameras, cam).pulse_roi_px) for cam in CAMERAS}
        # The page's work yields the CPU to the recorder's writers (nice 10): while recording, the take comes first.
        self.server = PreviewServer(sess.folder, {c: _Tapped(t) for c, t in self.taps.items()}, fps=fps,
                                    recording=True, nice=RECORDING_NICE)
        self.host, self.port = host, port
        self.url: str | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="preview-server", daemon=True)

    def offer(self, camera: str, frame: Any) -> None:
        tap = self.taps.get(camera)
        if tap is not None:
            tap.offer(frame)

    def start(self) -> RecordingPreview:
        warning = check_host(self.host)
        if warning:
            print(warning, file=sys.stderr)
        self.server.views.start()
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            self.server.views.stop()
            raise self._error
        print("rig record --preview: open this URL in a browser:", flush=True)
        print(self.url, flush=True)
        return self

    def _run(self) -> None:
        lower_thread_priority(RECORDING_NICE)
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # reported by start() in the recorder's thread
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        runner = web.AppRunner(self.server.app, handle_signals=False, access_log=None, shutdown_timeout=1.0)
        await runner.setup()
        try:
            await web.TCPSite(runner, self.host, self.port).start()
        except OSError as exc:
            await runner.cleanup()
            raise UserError(f"--preview: cannot serve on {self.host}:{self.port}: {exc.strerror or exc} "
                            "(choose another --preview-port)") from None
        bound = runner.addresses[0][1] if runner.addresses else self.port
        self.url = f"http://{self.host}:{bound}/?token={self.server.token}"
        self._ready.set()
        try:
            await self._stop.wait()
        finally:
            self.server.closing = True
            await runner.cleanup()

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=5.0)
        self.server.views.stop()
