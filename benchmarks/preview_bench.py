"""``rig preview``'s CPU with both views streaming at 5 fps to a headless page, and ``rig record --preview``.

The cameras are record_bench's simulated ones (wall 1920x1080 at 25 fps, ceiling 1280x720 at 30 fps, frames
copied from pre-made images on every read as a V4L2 grab hands over a buffer, nothing decoded), read by the
preview's own camera threads (rig.preview.feed.CameraFeed). The page is Debian's chromium, headless, in another
process (benchmarks/headless_page.py), so the measured CPU is the preview's alone: this process's user + system
time over the window. Variants, alternated run by run: ``cameras`` (the camera threads only: what reading the
cameras costs anyway) and ``preview`` (cameras + the server + the page pulling both views).

    python benchmarks/preview_bench.py [--seconds 20] [--runs 3] [--scale 1.0] [--fps 5]

With ``--session DIR`` it measures ``rig preview DIR`` itself, a separate process as the user runs it (its file
sources decoded too), from /proc: its CPU over the window with the headless page open.

    python benchmarks/preview_bench.py --session DIR [--seconds 20] [--runs 3]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from aiohttp import web

sys.path.insert(0, str(Path(__file__).resolve().parent))
from record_bench import CEILING, WALL, SimulatedCamera, _images, make_session, scaled

from rig.preview.feed import CameraFeed
from rig.preview.server import PreviewServer
from rig.session.manifest import load_session


def cpu_s() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


class ServerThread:
    """The preview's aiohttp server on a thread of this process (as rig record --preview runs it)."""

    def __init__(self, server: PreviewServer) -> None:
        self.server = server
        self.url = ""
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._serve()), daemon=True)

    async def _serve(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        runner = web.AppRunner(self.server.app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await runner.setup()
        await web.TCPSite(runner, "127.0.0.1", 0).start()
        self.url = f"http://127.0.0.1:{runner.addresses[0][1]}/?token={self.server.token}"
        self._ready.set()
        await self._stop.wait()
        self.server.closing = True
        await runner.cleanup()

    def start(self) -> str:
        self._thread.start()
        self._ready.wait(10)
        return self.url

    def stop(self) -> None:
        assert self._loop is not None and self._stop is not None
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


def run_once(session: Path, images: dict[str, Any], variant: str, seconds: float, fps: float) -> dict[str, Any]:
    sess = load_session(session, require_files=False)
    feeds = {cam: CameraFeed(cam, getattr(sess.cameras, cam), sess.folder,
                             opener=lambda cam=cam: SimulatedCamera(cam, getattr(sess.cameras, cam), images[cam]))
             for cam in ("wall", "ceiling")}
    for f in feeds.values():
        f.start()
    page = None
    server = ServerThread(PreviewServer(sess.folder, feeds, fps=fps)) if variant == "preview" else None
    try:
        if server is not None:
            server.server.views.start()
            url = server.start()
            page = subprocess.Popen([sys.executable, str(Path(__file__).parent / "headless_page.py"), url,
                                     str(seconds)], stdout=subprocess.PIPE, text=True)
            assert page.stdout is not None
            assert page.stdout.readline().strip() == "ready"
        else:
            time.sleep(2.0)  # the same settling time as the page's start
        c0, t0 = cpu_s(), time.monotonic()
        frames0 = {k: f.sink.snapshot().frames for k, f in feeds.items()}
        if page is not None:
            assert page.stdout is not None
            result = json.loads(page.stdout.readline())
            page.wait(30)
        else:
            time.sleep(seconds)
            result = {}
        c1, t1 = cpu_s(), time.monotonic()
        fps_read = {k: (f.sink.snapshot().frames - frames0[k]) / (t1 - t0) for k, f in feeds.items()}
    finally:
        if server is not None:
            server.stop()
            server.server.views.stop()
        for f in feeds.values():
            f.stop()
    return {"variant": variant, "cores": (c1 - c0) / (t1 - t0), "camera_fps": fps_read, **result}


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (Linux /proc), its threads included."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_cli(session: Path, seconds: float, fps: float) -> dict[str, Any]:
    """``rig preview SESSION`` as a subprocess with the headless page; -> its CPU in cores over the window."""
    import os
    import signal

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "preview", str(session), "--port", "0", "--fps",
                             str(fps)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        assert proc.stdout is not None
        url = ""
        while not url:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError("rig preview ended before serving")
            url = line.strip() if line.startswith("http://") else ""
        page = subprocess.Popen([sys.executable, str(Path(__file__).parent / "headless_page.py"), url, str(seconds)],
                                stdout=subprocess.PIPE, text=True)
        assert page.stdout is not None
        assert page.stdout.readline().strip() == "ready"
        c0, t0 = proc_cpu_s(proc.pid), time.monotonic()
        result = json.loads(page.stdout.readline())
        c1, t1 = proc_cpu_s(proc.pid), time.monotonic()
        page.wait(30)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    return {"variant": "rig preview", "cores": (c1 - c0) / (t1 - t0), **result}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--fps", type=float, default=5.0, help="pictures per second on the page (default 5)")
    ap.add_argument("--session", type=Path, help="measure `rig preview SESSION` itself (a separate process)")
    args = ap.parse_args()
    if args.session is not None:
        runs = [run_cli(args.session, args.seconds, args.fps) for _ in range(args.runs)]
        for i, row in enumerate(runs):
            print(f"run {i}: {row}", flush=True)
        print(f"\nmedian of {args.runs}: rig preview {args.session} used "
              f"{statistics.median(r['cores'] for r in runs):.2f} cores with a page pulling both views")
        return 0
    base = Path(tempfile.mkdtemp(prefix="preview_bench_"))
    session = make_session(base, args.scale)
    sizes = {"wall": scaled(WALL, args.scale)["resolution"], "ceiling": scaled(CEILING, args.scale)["resolution"]}
    images = {"wall": _images(tuple(sizes["wall"]), 1), "ceiling": _images(tuple(sizes["ceiling"]), 2)}
    print(f"wall {sizes['wall']} at {WALL['fps']} fps, ceiling {sizes['ceiling']} at {CEILING['fps']} fps; "
          f"page at {args.fps:g} fps; {args.seconds:g} s windows", flush=True)
    rows: dict[str, list[dict[str, Any]]] = {"cameras": [], "preview": []}
    for i in range(args.runs * 2):
        variant = ("cameras", "preview")[i % 2]
        row = run_once(session, images, variant, args.seconds, args.fps)
        rows[variant].append(row)
        print(f"run {i}: {row}", flush=True)
    cams = statistics.median(r["cores"] for r in rows["cameras"])
    prev = statistics.median(r["cores"] for r in rows["preview"])
    pictures = {k: statistics.median(r["pictures_per_s"][k] for r in rows["preview"]) for k in ("wall", "ceiling")}
    print(f"\nmedians of {args.runs}: camera threads alone {cams:.2f} cores; with the preview and a page pulling "
          f"both views {prev:.2f} cores: the preview's own share {prev - cams:.2f} cores; the page showed "
          f"{pictures['wall']:.1f} wall + {pictures['ceiling']:.1f} ceiling pictures/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
