"""``rig record`` under the real load: wall 1920x1080 at 25 fps (RAW) + ceiling 1280x720 at 30 fps (MJPG), 60 s.

The two cameras are simulated: each delivers frames on the monotonic clock at its rate, like a
device (a grab that comes more than 4 frame periods late finds frames lost, shown as sensor-frame
gaps). Frames come from 16 pre-made images per camera (a smooth wall or floor with sensor noise of
2 grey levels, so MJPG sees realistic detail) and are copied on every read, as a V4L2 grab hands
over a new buffer; nothing is decoded, so the numbers are the recorder's own. Everything else is
the real recorder (rig.record.recorder.record_take, its threads, queues, writers, fsync, take.json, session.yaml).

Measured: frames dropped (target 0), the writer's headroom = its throughput while busy / the camera's
rate (target >= 1.5 for the wall), the process's CPU use, the disk write rate.

Faults on purpose: ``--stall-s S`` stalls both writers for S seconds (a disk that stops answering: a real
sleep in the real writer threads, through record_take's ``before_write`` hook) ``--stall-at-s`` into the
take; ``--load N`` runs N busy processes (a synthetic CPU load of N) during every take. ``--compare``
alternates, run by run, the recorder as it was (``--set`` ``queue_frames=48 priority=normal``) and as it is
(defaults: queues sized by the memory budget, grab threads at real-time priority where permitted).
``--scale 0.5`` records at half the resolution (960x540 + 640x360), so a comparison fits in a minute on
a small machine; the results say which resolution they were measured at.

    python benchmarks/record_bench.py [--duration 60] [--runs 1] [--out DIR] [--keep] [--no-keep-frame-memory]
        [--scale 1.0] [--stall-s 0] [--stall-at-s 3] [--load 0] [--compare] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from nlos_core.config import apply_overrides, load_dataclass, parse_assignments, read_yaml_mapping, to_plain
from rig.capture.camera import Camera, Frame, SettingResult, SettingsReport
from rig.record.config import RecordConfig
from rig.record.recorder import record_take
from rig.session.init import init_session
from rig.session.manifest import CameraSpec

WALL = {"resolution": [1920, 1080], "fps": 25.0, "codec": "RAW"}
CEILING = {"resolution": [1280, 720], "fps": 30.0, "codec": "MJPG"}
_IMAGES = 16
_DEVICE_BUFFERS = 4
BEFORE = {"queue_frames": 48, "priority": "normal"}
"""The recorder before issue 13: a fixed 48-frame queue (1.9 s at 25 fps), threads at normal priority."""


def _images(size: tuple[int, int], seed: int) -> np.ndarray:
    """-> (16, H, W, 3) uint8: a smooth lit surface plus Gaussian noise of 2 grey levels, per image."""
    w, h = size
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    base = 90 + 60 * np.exp(-(((x - 0.6 * w) / (0.5 * w)) ** 2 + ((y - 0.4 * h) / (0.6 * h)) ** 2))
    out = np.empty((_IMAGES, h, w, 3), dtype=np.uint8)
    for i in range(_IMAGES):
        noise = rng.normal(0.0, 2.0, (h, w, 1)).astype(np.float32)
        out[i] = np.clip(base[..., None] * np.array([0.9, 1.0, 1.1], np.float32) + noise, 0, 255).astype(np.uint8)
    return out


class SimulatedCamera(Camera):
    """A camera that delivers ``images`` in a loop at ``fps`` on the monotonic clock (see the module doc)."""

    def __init__(self, name: str, spec: CameraSpec, images: np.ndarray) -> None:
        self.name, self.fps, self.resolution = name, spec.fps, spec.resolution
        self._images = images
        self._open = False
        self._period_ns = 1e9 / spec.fps
        self._t0_ns = 0
        self._k = 0
        self.lost = 0
        self.late_ms: list[float] = []  # how late each read came after its frame was due

    def open(self) -> None:
        self._open = True
        self._t0_ns = time.monotonic_ns()
        self._k = 0

    def apply(self, spec: CameraSpec) -> SettingsReport:
        return SettingsReport(self.name, (SettingResult("resolution", spec.resolution, self.resolution, True),
                                          SettingResult("fps", spec.fps, self.fps, True)))

    def read(self, timeout_s: float | None = None) -> Frame | None:
        now = time.monotonic_ns()
        due = self._t0_ns + round(self._k * self._period_ns)
        behind = int((now - due) // self._period_ns)
        self.late_ms.append(max(now - due, 0) / 1e6)
        if behind > _DEVICE_BUFFERS:  # the device overwrote frames nobody fetched
            self.lost += behind - _DEVICE_BUFFERS
            self._k += behind - _DEVICE_BUFFERS
            due = self._t0_ns + round(self._k * self._period_ns)
        before = time.monotonic_ns()
        if due > before:
            time.sleep((due - before) / 1e9)
        image = self._images[self._k % len(self._images)].copy()
        frame = Frame(image, self._k, self._k, before, time.monotonic_ns(), due)
        self._k += 1
        return frame

    def properties(self) -> dict[str, float | str]:
        return {"backend": "simulated", "fps": self.fps}

    def close(self) -> None:
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open


def scaled(camera: dict[str, Any], scale: float) -> dict[str, Any]:
    """-> the camera's settings with its resolution scaled by ``scale`` (even sizes, for MJPG)."""
    w, h = camera["resolution"]
    return {**camera, "resolution": [max(2, round(w * scale / 2) * 2), max(2, round(h * scale / 2) * 2)]}


def make_session(folder: Path, scale: float = 1.0) -> Path:
    init_session(folder)
    path = folder / "session.yaml"
    data = read_yaml_mapping(path)
    data["cameras"]["wall"].update(source=0, pixel_format=None, **scaled(WALL, scale))
    data["cameras"]["ceiling"].update(source=1, **scaled(CEILING, scale))
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return folder


def _spin() -> None:
    while True:
        pass


def start_load(n: int) -> list[Any]:
    """Start ``n`` busy processes (a CPU load of n); stop them with :func:`stop_load`."""
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_spin, daemon=True) for _ in range(n)]
    for p in procs:
        p.start()
    return procs


def stop_load(procs: list[Any]) -> None:
    for p in procs:
        p.kill()
        p.join()


def writer_stall(stall_s: float, at_s: float, fps: dict[str, float]) -> Any:
    """-> a ``before_write`` hook that sleeps ``stall_s`` in each writer when it reaches ``at_s`` of frames."""
    def hook(camera: str, frame: int) -> None:
        if stall_s > 0 and frame == round(at_s * fps[camera]):
            time.sleep(stall_s)

    return hook


def open_preview(session: Path, duration_s: float) -> tuple[Any, Any]:
    """``rig record --preview``'s page server and a headless Chromium page pulling both views (its own process,
    benchmarks/headless_page.py) -> (preview, page process)."""
    import subprocess

    from rig.preview.tap import RecordingPreview

    preview = RecordingPreview(session, port=0).start()
    page = subprocess.Popen([sys.executable, str(Path(__file__).parent / "headless_page.py"), str(preview.url),
                             str(max(duration_s - 4.0, 1.0))], stdout=subprocess.PIPE, text=True)
    return preview, page


def run_once(session: Path, take: str, duration_s: float, images: dict[str, np.ndarray],
             config: RecordConfig, *, stall_s: float = 0.0, stall_at_s: float = 3.0, load: int = 0,
             preview: bool = False) -> dict[str, Any]:
    cams: dict[str, SimulatedCamera] = {}

    def factory(name: str, spec: CameraSpec) -> SimulatedCamera:
        cams[name] = SimulatedCamera(name, spec, images[name])
        return cams[name]

    fps = {"wall": float(WALL["fps"]), "ceiling": float(CEILING["fps"])}  # type: ignore[arg-type]
    procs = start_load(load)
    live, page = open_preview(session, duration_s) if preview else (None, None)
    try:
        usage0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.monotonic()
        result = record_take(session, take, duration_s=duration_s, config=config, pulses=False,
                             skip_preflight=True, camera_factory=factory, status_out=sys.stderr,
                             before_write=writer_stall(stall_s, stall_at_s, fps),
                             frame_tap=None if live is None else live.offer)
        wall_s = time.monotonic() - t0
    finally:
        stop_load(procs)
        page_out = ""
        if page is not None:
            page_out = page.communicate(timeout=60)[0]
        if live is not None:
            live.stop()
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    m = result.manifest
    row: dict[str, Any] = {"state": m["state"], "recorded_s": m.get("recorded_s"), "cpu_cores": cpu_s / wall_s}
    if live is not None:
        row["preview"] = {"page": page_out.strip().splitlines()[-1] if page_out.strip() else "no page output",
                          "tap_skipped": {c: t.skipped for c, t in live.taps.items()}}
    total_bytes = 0
    for cam in ("wall", "ceiling"):
        s = m["streams"][cam]
        fps = s["fps"]
        busy = s["writer_busy_s"]
        row[cam] = {"frames": s["frames"], "dropped": s["dropped_queue"] + s["dropped_camera"],
                    "dropped_queue": s["dropped_queue"], "lost_at_device": cams[cam].lost,
                    "grab_late_p99_ms": float(np.percentile(cams[cam].late_ms, 99)),
                    "grab_late_max_ms": float(np.max(cams[cam].late_ms)),
                    "measured_fps": s["measured_fps"], "max_queue": s["max_queue"],
                    "queue_frames": s["queue_frames"], "queue_s": s["queue_s"],
                    "priority": s.get("priority", {}).get("grab", "?"),
                    "writer_busy": busy / m["recorded_s"], "headroom": (s["frames"] / busy) / fps if busy else None,
                    "mb_per_s": s["bytes"] / m["recorded_s"] / 1e6}
        total_bytes += s["bytes"]
    row["disk_mb_per_s"] = total_bytes / m["recorded_s"] / 1e6
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per take (default 60)")
    ap.add_argument("--runs", type=int, default=1, help="takes to record; medians are reported (default 1)")
    ap.add_argument("--out", type=Path, help="session folder to record into (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the recorded takes (several GB per minute)")
    ap.add_argument("--no-keep-frame-memory", action="store_true",
                    help="leave glibc's malloc thresholds alone (RecordConfig.keep_frame_memory=False), to compare")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="resolution scale of both cameras (default 1: 1920x1080 + 1280x720; 0.5 for a quick run)")
    ap.add_argument("--stall-s", type=float, default=0.0, help="stall both writers this long once (default 0)")
    ap.add_argument("--stall-at-s", type=float, default=3.0, help="when the stall starts, seconds of frames (3)")
    ap.add_argument("--load", type=int, default=0, help="busy processes running during each take (default 0)")
    ap.add_argument("--compare", action="store_true",
                    help=f"alternate the recorder before issue 13 ({BEFORE}) and now, run by run")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="any RecordConfig setting, for every run")
    ap.add_argument("--preview", action="store_true",
                    help="alternate, run by run, without and with rig record --preview's page open in headless "
                         "Chromium pulling both views")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    base = args.out or Path(tempfile.mkdtemp(prefix="record_bench_"))
    if (base / "session.yaml").exists():
        shutil.rmtree(base)
    session = make_session(base, args.scale)
    manifest = (session / "session.yaml").read_text(encoding="utf-8")
    wall_res, ceiling_res = scaled(WALL, args.scale)["resolution"], scaled(CEILING, args.scale)["resolution"]
    images = {"wall": _images(tuple(wall_res), 1), "ceiling": _images(tuple(ceiling_res), 2)}
    variants = ["before", "now"] if args.compare else ["now"]
    if args.preview:
        variants = [*variants, *(f"{v}+preview" for v in variants)]
    base_cfg = {**to_plain(RecordConfig(keep_frame_memory=not args.no_keep_frame_memory)),
                **parse_assignments(args.set or [], "--set")}
    configs = {v: load_dataclass(RecordConfig, apply_overrides(base_cfg, BEFORE if v.startswith("before") else {},
                                                               "bench"), "bench") for v in variants}
    rows: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    print(f"wall {wall_res[0]}x{wall_res[1]} at {WALL['fps']} fps RAW, ceiling {ceiling_res[0]}x{ceiling_res[1]} "
          f"at {CEILING['fps']} fps MJPG (scale {args.scale:g}); {args.duration:g} s takes; writer stall "
          f"{args.stall_s:g} s at {args.stall_at_s:g} s; CPU load {args.load}", flush=True)
    try:
        for i in range(args.runs * len(variants)):
            variant = variants[i % len(variants)]
            row = run_once(session, f"bench{i:02d}", args.duration, images, configs[variant], stall_s=args.stall_s,
                           stall_at_s=args.stall_at_s, load=args.load, preview=variant.endswith("+preview"))
            rows[variant].append(row)
            print(f"run {i} ({variant}): {row}", flush=True)
            if not args.keep:  # free the disk and forget the take again
                shutil.rmtree(session / "raw" / f"bench{i:02d}", ignore_errors=True)
                (session / "session.yaml").write_text(manifest, encoding="utf-8")
    finally:
        if not args.keep and args.out is None:
            shutil.rmtree(base, ignore_errors=True)
    print(f"\n{args.runs} run(s) of {args.duration:g} s per variant, medians (scale {args.scale:g}: wall "
          f"{wall_res[0]}x{wall_res[1]}, ceiling {ceiling_res[0]}x{ceiling_res[1]}; stall {args.stall_s:g} s; "
          f"load {args.load}):")
    print("| variant | stream | frames | dropped (queue + device) | grab late p99 / max ms | measured fps | "
          "writer busy | headroom | largest queue | queue (s of stall) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for variant in variants:
        vr = rows[variant]
        for cam in ("wall", "ceiling"):
            def med(key: str, cam: str = cam, vr: list[dict[str, Any]] = vr) -> float:
                return statistics.median(float(r[cam][key]) for r in vr)

            print(f"| {variant} | {cam} | {med('frames'):.0f} | {med('dropped'):.0f} ({med('dropped_queue'):.0f} + "
                  f"{med('lost_at_device'):.0f}) | {med('grab_late_p99_ms'):.0f} / {med('grab_late_max_ms'):.0f} | "
                  f"{med('measured_fps'):.2f} | {med('writer_busy'):.1%} | {med('headroom'):.2f} | "
                  f"{med('max_queue'):.0f} | {vr[0][cam]['queue_frames']} ({vr[0][cam]['queue_s']:.1f} s) |")
        print(f"{variant}: process CPU {statistics.median(r['cpu_cores'] for r in vr):.2f} cores; disk "
              f"{statistics.median(r['disk_mb_per_s'] for r in vr):.1f} MB/s; grab priority "
              f"{vr[0]['wall']['priority']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
