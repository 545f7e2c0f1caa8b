"""A camera with the simulated pulse light's LED drawn in: the light a real camera would see when it flashes.

:class:`LedCamera` wraps any opened :class:`~rig.capture.camera.Camera` (a replayed video file, typically) and,
in every frame grabbed while the simulated pulse light (:mod:`rig.sim.pulse_device`, started with ``led_file``)
has its LED on, draws a bright disc where the camera's pulse region was when the camera was opened: a test
or a demo then sees the light come and go in the pictures, not just in a serial log. The LED's state crosses
processes through the ``led_file`` ("1" on, "0" off) the simulated device replaces at each change.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from rig.capture.camera import Camera, Frame, SettingsReport
from rig.session.manifest import CameraSpec


def led_is_on(led_file: Path) -> bool:
    """Whether the simulated LED is on now ("1" in ``led_file``; a missing or unreadable file: off)."""
    try:
        return led_file.read_text(encoding="ascii").strip() == "1"
    except OSError:
        return False


def draw_led(image: np.ndarray, centre_px: tuple[int, int], radius_px: int) -> np.ndarray:
    """(H, W, 3) uint8 -> a copy with a saturated white disc (with a dimmer halo) at ``centre_px``."""
    out = image.copy()
    cv2.circle(out, centre_px, max(2, round(radius_px * 1.6)), (200, 200, 200), -1, lineType=cv2.LINE_AA)
    cv2.circle(out, centre_px, max(1, radius_px), (255, 255, 255), -1, lineType=cv2.LINE_AA)
    return out


class LedCamera(Camera):
    """``inner`` with the simulated LED drawn in at ``centre_px`` while ``led_file`` says it is on."""

    def __init__(self, inner: Camera, led_file: Path, centre_px: tuple[int, int], radius_px: int) -> None:
        self.inner = inner
        self.led_file = Path(led_file)
        self.centre_px = centre_px
        self.radius_px = radius_px
        self.name, self.fps, self.resolution = inner.name, inner.fps, inner.resolution

    @staticmethod
    def for_spec(inner: Camera, spec: CameraSpec, led_file: Path) -> LedCamera:
        """Put the LED in the middle of ``spec.pulse_roi_px`` (the image's top-left area where there is none)."""
        w, h = spec.resolution
        x, y, rw, rh = spec.pulse_roi_px or (w // 20, h // 20, max(4, w // 10), max(4, h // 10))
        return LedCamera(inner, led_file, (x + rw // 2, y + rh // 2), max(2, min(rw, rh) // 4))

    def open(self) -> None:
        self.inner.open()
        self.fps, self.resolution = self.inner.fps, self.inner.resolution

    def apply(self, spec: CameraSpec) -> SettingsReport:
        return self.inner.apply(spec)

    def read(self, timeout_s: float | None = None) -> Frame | None:
        frame = self.inner.read(timeout_s)
        if frame is None or not led_is_on(self.led_file):
            return frame
        return dataclasses.replace(frame, image=draw_led(frame.image, self.centre_px, self.radius_px))

    def properties(self) -> dict[str, float | str]:
        return {**self.inner.properties(), "simulated_led": str(self.led_file)}

    def close(self) -> None:
        self.inner.close()

    @property
    def is_open(self) -> bool:
        return self.inner.is_open
