"""Small synthetic pulse-light videos written through the real codecs, with their truth.

A scene (a smooth texture) with a square LED that switches on and off at known times. Each row of a frame
integrates the light over its own exposure window (frame k, row r: ``[k + 0.5 - s/2 + readout (r + 0.5) / H,
... + s)`` in frame coordinates, the convention of rig.sync.pulses), so short shutters and rolling shutters
look as a camera records them. The light also lights the whole scene a little (``glow``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.media.video import VideoWriter
from rig.sync.pulses import overlap_fraction


@dataclass(frozen=True)
class Camera:
    """One synthetic camera: its nominal rate, clock error, start time and exposure."""

    fps: float
    drift_ppm: float = 0.0  # the camera's true rate is fps * (1 + drift_ppm * 1e-6)
    start_s: float = 0.0  # when its frame 0 starts, on the light's clock
    shutter: float = 1.0
    readout: float = 0.0
    codec: str = "FFV1"
    size: tuple[int, int] = (64, 48)
    led_box: tuple[int, int, int, int] = (40, 10, 6, 6)  # x, y, w, h px
    led_dn: float = 110.0
    glow_dn: float = 3.0
    noise: float = 1.5

    @property
    def true_fps(self) -> float:
        return self.fps * (1.0 + self.drift_ppm * 1e-6)

    def frame_of(self, t_s: np.ndarray | float) -> np.ndarray:
        """Light clock seconds -> this camera's continuous frame coordinates."""
        return (np.asarray(t_s, dtype=np.float64) - self.start_s) * self.true_fps


def pulse_times(marks_s: list[float], pulse_s: float, train: int = 1, gap_s: float = 0.2) -> list[tuple[float, float]]:
    """Start/stop marks -> [(on, off)] seconds: ``train`` pulses at each mark, ``gap_s`` dark between them."""
    out = []
    for m in marks_s:
        for i in range(train):
            on = m + i * (pulse_s + gap_s)
            out.append((on, on + pulse_s))
    return out


def write_video(path: Path, cam: Camera, pulses_s: list[tuple[float, float]], duration_s: float,
                seed: int = 0) -> np.ndarray:
    """Write the camera's view of the light -> (P,) true pulse onsets in this video's frame coordinates."""
    rng = np.random.default_rng(seed)
    w, h = cam.size
    n = int(duration_s * cam.fps)
    yy, xx = np.mgrid[0:h, 0:w]
    scene = (100 + 30 * np.sin(xx / 7.0 + 1.3) * np.cos(yy / 5.0) + 10 * np.sin((xx + 2 * yy) / 3.0)).astype(np.float32)
    x, y, bw, bh = cam.led_box
    led = np.zeros((h, w), np.float32)
    led[y:y + bh, x:x + bw] = cam.led_dn
    on_f = np.array([cam.frame_of(a) for a, _ in pulses_s])
    len_f = np.array([cam.frame_of(b) - cam.frame_of(a) for a, b in pulses_s])
    rows = np.arange(h)
    with VideoWriter(path, cam.codec, cam.fps, (w, h)) as out:
        for k in range(n):
            start = k + 0.5 - cam.shutter / 2 + cam.readout * (rows + 0.5) / h  # (H,) exposure starts per row
            lit = sum((overlap_fraction(o, d, start, cam.shutter) for o, d in zip(on_f, len_f, strict=True)),
                      np.zeros(h))
            img = scene + lit[:, None].astype(np.float32) * (led + cam.glow_dn)
            img = img + rng.normal(0.0, cam.noise, img.shape).astype(np.float32)
            grey = np.clip(img + 0.5, 0, 255).astype(np.uint8)
            out.write(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    return on_f
