"""Cameras: file replay (frames, sensor numbers, pacing, drops), settings reports and checks, stalls, devices
(`rig cameras` itself: tests/e2e/test_cameras_cli.py)."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from nlos_core.errors import MediaError
from rig.capture import (
    Camera,
    CameraError,
    CameraStalled,
    Frame,
    SettingsReport,
    check_settings,
    list_devices,
    open_camera,
    source_kind,
)
from rig.capture.camera import SensorCounter
from rig.capture.opencv_camera import OpenCVCamera, ThreadedCamera
from rig.capture.v4l2 import parse_formats
from rig.media.rawvideo import RawVideoWriter
from rig.media.timestamps import load_timestamps
from rig.session.manifest import CameraSettings, CameraSpec, load_session
from tests.unit.rig.conftest import TimestampsFactory

W, H = 64, 48


def _spec(source: int | str = "wall.rawv", fps: float = 25.0, size: tuple[int, int] = (W, H),
          **settings: Any) -> CameraSpec:
    return CameraSpec(source=source, fps=fps, resolution=size,
                      settings=dataclasses.replace(CameraSettings(exposure_ms=10.0), **settings))


@pytest.fixture
def source_frames(rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 256, (12, H, W, 3), dtype=np.uint8)


@pytest.fixture
def raw_file(tmp_path: Path, source_frames: np.ndarray) -> Path:
    path = tmp_path / "wall.rawv"
    with RawVideoWriter(path, 25.0, (W, H)) as writer:
        for f in source_frames:
            writer.write(f)
    return path


def _read_all(cam: Camera) -> list[Frame]:
    frames = []
    while (f := cam.read(timeout_s=2.0)) is not None:
        frames.append(f)
    return frames


def test_fast_replay_returns_the_file_frame_by_frame(raw_file: Path, source_frames: np.ndarray) -> None:
    cam = open_camera(_spec(), name="wall", folder=raw_file.parent, replay="fast")
    assert not cam.is_open  # open_camera does not open: the recorder (or `with`) does
    with cam:
        frames = _read_all(cam)
        assert cam.read() is None  # the end stays the end
    np.testing.assert_array_equal(np.stack([f.image for f in frames]), source_frames)
    assert [f.index for f in frames] == list(range(12))
    assert [f.sensor_frame for f in frames] == list(range(12))
    assert [f.t_device_ns for f in frames] == [round(k * 1e9 / 25.0) for k in range(12)]  # media time
    assert all(f.t_host_before_ns <= f.t_host_after_ns for f in frames)
    assert not cam.is_open


def test_realtime_replay_is_paced_at_the_file_rate(raw_file: Path) -> None:
    with open_camera(_spec(), name="wall", folder=raw_file.parent) as cam:  # realtime is the default
        frames = _read_all(cam)
    before = np.array([f.t_host_before_ns for f in frames], dtype=np.int64)
    mean_interval_s = float(np.mean(np.diff(before))) / 1e9
    assert mean_interval_s == pytest.approx(1 / 25.0, rel=0.10)
    assert (before[-1] - before[0]) / 1e9 == pytest.approx(11 / 25.0, rel=0.10)


def test_replay_of_a_session_video_with_its_timestamps_shows_its_drops(
        tiny_session: Path, make_timestamps: TimestampsFactory) -> None:
    sess = load_session(tiny_session)
    take = sess.takes[0]
    ts_path = make_timestamps(tiny_session / "raw/walk01/wall_drops.csv", 10, 25.0, drops={4: 2})
    spec = dataclasses.replace(sess.cameras.wall, source=str(take.wall))
    with open_camera(spec, name="wall", folder=tiny_session, timestamps=ts_path) as cam:
        frames = _read_all(cam)
    ts = load_timestamps(ts_path)
    assert [f.sensor_frame for f in frames] == ts.sensor_frame.tolist()
    assert ts.t_device_ns is not None and [f.t_device_ns for f in frames] == ts.t_device_ns.tolist()
    steps = np.diff([f.sensor_frame for f in frames])
    assert steps.tolist() == [1, 1, 1, 1, 3, 1, 1, 1, 1]
    # Realtime replay leaves the dropped frames' time out: three periods after frame 4, one elsewhere.
    gaps_s = np.diff([f.t_host_before_ns for f in frames]) / 1e9
    assert gaps_s[4] == pytest.approx(3 / 25.0, abs=0.025)
    assert np.median(np.delete(gaps_s, 4)) == pytest.approx(1 / 25.0, abs=0.008)


def test_a_reader_that_falls_behind_loses_frames_like_a_device(raw_file: Path) -> None:
    cam = open_camera(_spec(), name="wall", folder=raw_file.parent, buffer_frames=2)
    with cam:
        first = cam.read()
        time.sleep(0.25)  # ~6 periods late: the 2 buffers fill, the next frames are lost
        rest = _read_all(cam)
        dropped = cam.properties()["dropped_late"]
    assert first is not None and first.sensor_frame == 0
    sensor = [f.sensor_frame for f in rest]
    assert sensor[:2] == [1, 2]  # what the buffers held
    assert sensor[2] > 3  # a gap: frames arrived while both buffers were full
    assert dropped == 12 - 1 - len(rest) > 0
    assert [f.index for f in rest] == list(range(1, 1 + len(rest)))


def test_file_source_reports_settings_as_not_applicable(raw_file: Path) -> None:
    spec = _spec(gain=0.0, white_balance_k=4600.0)
    with open_camera(spec, name="wall", folder=raw_file.parent) as cam:
        report = cam.apply(spec)
    assert isinstance(report, SettingsReport) and report.camera == "wall"
    assert report.failures() == ()
    names = [r.name for r in report.results]
    assert names[:2] == ["resolution", "fps"]
    assert {"pixel_format", "auto_exposure", "exposure_ms", "gain", "white_balance_k", "autofocus"} <= set(names)
    gain = report.result("gain")
    assert gain is not None and gain.ok and "not applicable" in gain.note
    assert check_settings(report, spec, name="wall") == []
    text = report.format()
    assert "camera wall" in text and "all settings accepted" in text and "64x48" in text


def test_mismatched_file_mode_is_reported_and_refused(raw_file: Path) -> None:
    spec = _spec(size=(1280, 720), fps=30.0)
    with open_camera(spec, name="ceiling", folder=raw_file.parent) as cam:
        assert cam.resolution == (W, H) and cam.fps == 25.0  # the file's, once open
        report = cam.apply(spec)
    failed = {r.name: r for r in report.failures()}
    assert set(failed) == {"resolution", "fps"}
    assert failed["resolution"].asked == (1280, 720) and failed["resolution"].got == (W, H)
    assert "REFUSED" in report.format() and "2 settings not accepted" in report.format()
    with pytest.raises(CameraError, match=r"camera ceiling: delivers 64x48 frames, expected "
                                          r"cameras\.ceiling\.resolution 1280x720"):
        check_settings(report, spec, name="ceiling")
    # The frame rate alone is a warning: the recording is usable, rig check will flag the rate.
    spec_fps = _spec(fps=30.0)
    with open_camera(spec_fps, name="ceiling", folder=raw_file.parent) as cam:
        warnings = check_settings(cam.apply(spec_fps), spec_fps, name="ceiling")
    assert len(warnings) == 1 and "fps asked 30, got 25" in warnings[0]


def test_auto_exposure_is_an_error_for_the_wall_only(raw_file: Path) -> None:
    spec = _spec(auto_exposure=True)
    with open_camera(spec, name="wall", folder=raw_file.parent) as cam:
        report = cam.apply(spec)
    with pytest.raises(CameraError, match=r"camera wall: auto exposure is on.*cameras\.wall\.allow_auto_exposure"):
        check_settings(report, spec, name="wall")
    allowed = dataclasses.replace(spec, allow_auto_exposure=True)
    assert check_settings(report, allowed, name="wall") == []
    warnings = check_settings(report, spec, name="ceiling")
    assert len(warnings) == 1 and "auto exposure is on" in warnings[0]


def test_auto_exposure_the_device_did_not_turn_off_is_an_error_for_the_wall() -> None:
    from rig.capture import SettingResult

    report = SettingsReport("wall", (SettingResult("auto_exposure", False, True, False, "V4L2 value 3"),
                                     SettingResult("gain", 0.0, 12.0, False, "the device kept another value")))
    with pytest.raises(CameraError, match="the camera did not turn it off: V4L2 value 3"):
        check_settings(report, _spec(), name="wall")
    warnings = check_settings(report, _spec(), name="ceiling")
    assert len(warnings) == 2 and "gain asked 0, got 12" in warnings[1]


class _StallingCamera(ThreadedCamera):
    """A test source that delivers ``n`` frames, then blocks until ``release`` is set (an unplugged camera)."""

    def __init__(self, n: int) -> None:
        super().__init__("wall", 100.0, (W, H))
        self.n = n
        self.release = threading.Event()
        self.delivered = 0

    def _open(self) -> None:
        pass

    def _grab(self) -> tuple[np.ndarray, int | None] | None:
        if self.delivered >= self.n:
            self.release.wait(10)
        self.delivered += 1
        return np.full((H, W, 3), self.delivered, dtype=np.uint8), None

    def _release(self) -> None:
        pass

    def apply(self, spec: CameraSpec) -> SettingsReport:
        return SettingsReport(self.name, ())

    def properties(self) -> dict[str, float | str]:
        return {}


def test_a_camera_that_stops_delivering_raises_stalled_within_the_timeout() -> None:
    cam = _StallingCamera(3)
    with cam:
        assert [cam.read(timeout_s=1.0).index for _ in range(3)] == [0, 1, 2]  # type: ignore[union-attr]
        t0 = time.monotonic()
        with pytest.raises(CameraStalled, match=r"camera wall: no frame within 0\.3 s"):
            cam.read(timeout_s=0.3)
        waited = time.monotonic() - t0
        assert 0.28 <= waited < 1.0
        with pytest.raises(CameraStalled):  # still stalled: the same grab is waited on, not a second one
            cam.read(timeout_s=0.1)
        cam.release.set()  # the source comes back: the pending grab delivers
        frame = cam.read(timeout_s=1.0)
        assert frame is not None and frame.index == 3 and int(frame.image[0, 0, 0]) == 4
    assert not cam.is_open


def test_host_clock_gaps_count_as_dropped_sensor_frames() -> None:
    counter = SensorCounter(25.0)
    period = 40_000_000
    stamps = [0, period, 2 * period, 5 * period + 3_000_000, 6 * period, 7 * period - 10_000_000]
    assert [counter.count(t) for t in stamps] == [0, 1, 2, 5, 6, 7]
    # A camera a little slower than nominal (29.97 vs 30 fps) never makes up drops.
    slow = SensorCounter(30.0)
    assert [slow.count(round(k * 1e9 / 29.97)) for k in range(3000)] == list(range(3000))


class _FakeV4L2Capture:
    """A test input standing in for a UVC camera behind OpenCV's V4L2 backend: two modes, some controls refused."""

    def __init__(self, refuse: set[int]) -> None:
        self.refuse = refuse
        self.modes = {(640, 480), (1280, 720)}
        self.props = {cv2.CAP_PROP_FRAME_WIDTH: 640.0, cv2.CAP_PROP_FRAME_HEIGHT: 480.0, cv2.CAP_PROP_FPS: 30.0,
                      cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter.fourcc(*"MJPG")), cv2.CAP_PROP_AUTO_EXPOSURE: 3.0,
                      cv2.CAP_PROP_EXPOSURE: 156.0, cv2.CAP_PROP_GAIN: 4.0, cv2.CAP_PROP_AUTO_WB: 1.0,
                      cv2.CAP_PROP_WB_TEMPERATURE: 6500.0, cv2.CAP_PROP_AUTOFOCUS: 1.0, cv2.CAP_PROP_FOCUS: 0.0}
        self.pending_width = 640.0

    def set(self, prop: int, value: float) -> bool:
        if prop in self.refuse or prop not in self.props:
            return False
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            self.pending_width = value
            return True
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            if (int(self.pending_width), int(value)) not in self.modes:
                return False
            self.props[cv2.CAP_PROP_FRAME_WIDTH] = self.pending_width
        if prop == cv2.CAP_PROP_WB_TEMPERATURE:
            value = round(value / 100) * 100  # a device with 100 K steps
        self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, -1.0)

    def getBackendName(self) -> str:
        return "V4L2"

    def release(self) -> None:
        pass


class _FakeDeviceCamera(OpenCVCamera):
    def __init__(self, refuse: set[int]) -> None:
        super().__init__(0, name="wall", fps=25.0, resolution=(W, H))
        self.fake = _FakeV4L2Capture(refuse)

    def _open(self) -> None:
        self._cap = self.fake  # type: ignore[assignment]
        self.backend = self.fake.getBackendName()
        self._read_mode()


def _device_spec() -> CameraSpec:
    return CameraSpec(source=0, fps=30.0, resolution=(1280, 720), pixel_format="MJPG",
                      settings=CameraSettings(exposure_ms=10.0, gain=0.0, white_balance_k=4650.0, focus=12.0))


def test_device_settings_are_set_in_v4l2_units_and_read_back() -> None:
    cam = _FakeDeviceCamera(set())
    with cam:
        report = cam.apply(_device_spec())
        props = cam.fake.props
    assert report.failures() == (), report.format()
    assert cam.resolution == (1280, 720) and cam.fps == 30.0
    assert props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0  # V4L2 manual
    assert props[cv2.CAP_PROP_EXPOSURE] == 100.0  # 10 ms in units of 100 us
    assert props[cv2.CAP_PROP_AUTO_WB] == 0.0 and props[cv2.CAP_PROP_AUTOFOCUS] == 0.0
    assert props[cv2.CAP_PROP_FOCUS] == 12.0
    wb = report.result("white_balance_k")
    assert wb is not None and wb.got == 4600.0 and wb.ok  # within a device step
    exposure = report.result("exposure_ms")
    assert exposure is not None and exposure.got == 10.0
    assert check_settings(report, _device_spec(), name="wall") == []


def test_device_that_refuses_manual_exposure_and_a_mode_is_reported() -> None:
    with _FakeDeviceCamera({cv2.CAP_PROP_AUTO_EXPOSURE, cv2.CAP_PROP_GAIN}) as cam:
        spec = dataclasses.replace(_device_spec(), resolution=(1920, 1080))
        report = cam.apply(spec)
    failed = {r.name: r for r in report.failures()}
    assert set(failed) == {"resolution", "auto_exposure", "gain"}
    assert failed["resolution"].got == (640, 480)
    assert failed["auto_exposure"].got is True and "V4L2 value 3" in failed["auto_exposure"].note
    assert "refused" in failed["gain"].note
    with pytest.raises(CameraError, match=r"delivers 640x480 frames.*; camera wall: auto exposure is on"):
        check_settings(report, spec, name="wall")


def test_stream_backend_reads_frames_through_opencv(tmp_path: Path, make_video: object,
                                                    rng: np.random.Generator) -> None:
    frames = rng.integers(0, 256, (8, H, W, 3), dtype=np.uint8)
    from rig.media.video import VideoWriter

    with VideoWriter(tmp_path / "s.mkv", "FFV1", 25.0, (W, H)) as writer:
        for f in frames:
            writer.write(f)
    spec = _spec(source=str(tmp_path / "s.mkv"))
    with OpenCVCamera(str(tmp_path / "s.mkv"), name="ceiling", fps=30.0, resolution=(1, 1), stream=True) as cam:
        assert cam.resolution == (W, H) and cam.fps == 25.0 and cam.properties()["backend"] == "FFMPEG"
        report = cam.apply(spec)
        got = _read_all(cam)
    assert report.failures() == ()
    np.testing.assert_array_equal(np.stack([f.image for f in got]), frames)  # FFV1 is lossless
    assert [f.sensor_frame for f in got] == list(range(8))
    assert [f.t_device_ns for f in got] == [k * 40_000_000 for k in range(8)]


def test_a_stream_that_stalls_raises_stalled_and_its_end_ends_the_camera(tmp_path: Path,
                                                                         rng: np.random.Generator) -> None:
    from rig.media.video import VideoWriter

    with VideoWriter(tmp_path / "s.mkv", "FFV1", 25.0, (W, H)) as writer:
        for _ in range(40):
            writer.write(rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    data = (tmp_path / "s.mkv").read_bytes()
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    hang_up = threading.Event()

    def serve() -> None:  # half the file, then silence with the connection open: a stalled stream
        conn, _ = server.accept()
        conn.sendall(data[: len(data) // 2])
        hang_up.wait(20)
        conn.close()

    threading.Thread(target=serve, daemon=True).start()
    cam = OpenCVCamera(f"tcp://127.0.0.1:{port}", name="ceiling", fps=25.0, resolution=(W, H), stream=True)
    try:
        with cam:
            got: list[Frame] = []
            t0 = time.monotonic()
            with pytest.raises(CameraStalled, match=r"stream tcp://127\.0\.0\.1:\d+\): no frame within 0\.5 s"):
                while len(got) < 40:
                    frame = cam.read(timeout_s=0.5)
                    assert frame is not None
                    got.append(frame)
                    t0 = time.monotonic()
            assert time.monotonic() - t0 < 2.0
            assert 5 <= len(got) < 40 and [f.sensor_frame for f in got] == list(range(len(got)))
            hang_up.set()  # the server hangs up: whatever was buffered comes out, then the stream ends
            tail: list[Frame] = []
            while (frame := cam.read(timeout_s=5.0)) is not None:
                tail.append(frame)
            assert len(got) + len(tail) < 40
            t_close = time.monotonic()
        assert time.monotonic() - t_close < 1.0
    finally:
        server.close()


def test_missing_sources_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(MediaError, match=r"nope\.mkv: video file does not exist"):
        open_camera(_spec(source="nope.mkv"), name="wall", folder=tmp_path).open()
    with pytest.raises(CameraError, match=r"camera wall \(device /dev/video99\): /dev/video99 does not exist.*"
                                          r"rig cameras"):
        open_camera(_spec(source="/dev/video99"), name="wall").open()
    with pytest.raises(CameraError, match="cannot be opened"):
        open_camera(_spec(source=63), name="wall").open()
    with pytest.raises(CameraError, match="only with a video file"):
        open_camera(_spec(source=0), name="wall", timestamps=tmp_path / "t.csv")
    with pytest.raises(CameraError, match="read before open"):
        open_camera(_spec(source="x.rawv"), name="wall", folder=tmp_path).read()
    assert [source_kind(s) for s in (0, "2", "/dev/video0", "rtsp://cam/1", "raw/w.rawv")] == \
        ["device", "device", "device", "stream", "file"]


def test_device_nodes_are_listed_with_sysfs_names(tmp_path: Path) -> None:
    dev, sysfs = tmp_path / "dev", tmp_path / "sys"
    for n in (0, 2, 10):
        (dev / f"video{n}").parent.mkdir(parents=True, exist_ok=True)
        (dev / f"video{n}").write_bytes(b"")
        (sysfs / f"video{n}").mkdir(parents=True)
        (sysfs / f"video{n}" / "name").write_text(f"Cam {n}\n")
    (dev / "videofoo").write_bytes(b"")
    (dev / "v4l/by-id").mkdir(parents=True)
    (dev / "v4l/by-id/usb-Lab_Cam_1234-video-index0").symlink_to("../../video2")
    devices = list_devices(dev_dir=dev, sys_dir=sysfs, probe=True)
    assert [(d.index, d.name) for d in devices] == [(0, "Cam 0"), (2, "Cam 2"), (10, "Cam 10")]
    assert all(d.openable is False for d in devices)  # plain files are no cameras
    assert "does not open" in devices[0].format() and devices[0].source == 0
    assert devices[1].source == str(dev / "v4l/by-id/usb-Lab_Cam_1234-video-index0")
    assert "stable path: " in devices[1].format()


V4L2_CTL = """ioctl: VIDIOC_ENUM_FMT
\tType: Video Capture

\t[0]: 'YUYV' (YUYV 4:2:2)
\t\tSize: Discrete 640x480
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\t\tInterval: Discrete 0.067s (15.000 fps)
\t\tSize: Discrete 1920x1080
\t\t\tInterval: Discrete 0.200s (5.000 fps)
\t[1]: 'MJPG' (Motion-JPEG, compressed)
\t\tSize: Discrete 1920x1080
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\t\tInterval: Discrete 0.040s (25.000 fps)
"""

V4L2_CTL_OLD = """ioctl: VIDIOC_ENUM_FMT
\tIndex       : 0
\tType        : Video Capture
\tPixel Format: 'GREY'
\tName        : 8-bit Greyscale
\t\tSize: Stepwise 32x32 - 2592x1944 with step 2/2
"""


def test_v4l2_ctl_formats_are_parsed() -> None:
    modes = parse_formats(V4L2_CTL)
    assert [(m.pixel_format, m.width, m.height, m.fps) for m in modes] == [
        ("YUYV", 640, 480, (30.0, 15.0)), ("YUYV", 1920, 1080, (5.0,)), ("MJPG", 1920, 1080, (30.0, 25.0))]
    assert modes[2].format() == "MJPG  1920x1080 @ 30, 25 fps"
    old = parse_formats(V4L2_CTL_OLD)
    assert [(m.pixel_format, m.width, m.height) for m in old] == [("GREY", 2592, 1944)]
    assert "32x32 to 2592x1944" in old[0].description
    assert parse_formats("ioctl: VIDIOC_ENUM_FMT\n\tType: Video Capture\n") == ()
