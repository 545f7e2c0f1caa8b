"""Capture side of the rig: cameras (devices, streams, replayed files) with per-frame timestamps.

``open_camera(spec, name=...)`` -> an unopened :class:`Camera`; ``cam.open()``, ``cam.apply(spec)`` ->
:class:`SettingsReport` (give it to :func:`check_settings`), ``cam.read(timeout_s)`` -> :class:`Frame`.
``list_devices()`` tells which video devices this machine has.
"""

from rig.capture.camera import (
    DEFAULT_TIMEOUT_S,
    Camera,
    CameraError,
    CameraStalled,
    Frame,
    SettingResult,
    SettingsReport,
    check_settings,
)
from rig.capture.factory import open_camera, source_kind
from rig.capture.v4l2 import DeviceInfo, DeviceMode, list_devices

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "Camera",
    "CameraError",
    "CameraStalled",
    "DeviceInfo",
    "DeviceMode",
    "Frame",
    "SettingResult",
    "SettingsReport",
    "check_settings",
    "list_devices",
    "open_camera",
    "source_kind",
]
