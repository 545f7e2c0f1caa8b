"""``rig sync`` as library calls: one take's two videos -> sync JSON + plot; or every take of a session."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from nlos_core.errors import ConfigError
from rig.session.manifest import CameraSpec
from rig.sync.fit import SyncResult, sync_streams, sync_summary
from rig.sync.io import write_sync_json
from rig.sync.pulses import PulseConfig
from rig.sync.signals import SignalSource

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SyncRun:
    result: SyncResult
    json_path: Path
    plot_path: Path | None

    def format(self) -> str:
        r = self.result
        lines = []
        for name, s in (("wall", r.wall), ("ceiling", r.ceiling)):
            onsets = s.index.to_video(s.onsets_sensor)
            unc = [p.onset_uncertainty for p in s.detection.pulses]
            lines.append(f"{name:8s} {s.fps:g} fps, {s.data.frames} frames, pulses at frames "
                         + ", ".join(f"{o:.3f} (±{u:.3f})" for o, u in zip(onsets, unc, strict=True))
                         + (f"; {len(s.index.dropped)} dropped frames" if len(s.index.dropped) else ""))
        lines.append(f"ceiling_frame = {r.scale:.6f} * wall_frame + {r.offset:.4f} (relative drift "
                     f"{r.relative_drift_ppm:+.0f} ppm; residuals "
                     + ", ".join(f"{x:+.4f}" for x in r.residuals) + " frames)")
        worst = max(p.onset_uncertainty for s in (r.wall, r.ceiling) for p in s.detection.pulses)
        if worst > 0.1 and len(r.residuals) <= 2:
            lines.append(f"note: an onset is uncertain by up to ±{worst:.2f} frames: its edges fell between "
                         "exposures (short shutter); more pulses would pin it down")
        lines.append(f"wrote {self.json_path}" + (f" (plot {self.plot_path})" if self.plot_path else ""))
        return "\n".join(lines)


def run_sync(wall: SignalSource, ceiling: SignalSource, out_json: Path, *, pulse_s: float | None = None,
             config: PulseConfig | None = None, max_drift_ppm: float = 1000.0, progress: bool = False,
             plot: bool = True) -> SyncRun:
    """Sync one take and write its sync JSON (and ``<stem>_sync.png``); nothing is written on failure."""
    result = sync_streams(wall, ceiling, pulse_s=pulse_s, config=config, max_drift_ppm=max_drift_ppm,
                          progress=progress)
    return write_sync_outputs(result, Path(out_json), plot=plot)


def write_sync_outputs(result: SyncResult, out_json: Path, *, plot: bool = True) -> SyncRun:
    """Write a sync's JSON (the contract's file) and, when asked, its plot ``<stem>_sync.png``."""
    plot_path = out_json.with_name(out_json.stem + "_sync.png") if plot else None
    if plot_path is not None:
        from rig.sync.plot import plot_sync  # matplotlib only when asked for

        plot_sync(result, plot_path)
    write_sync_json(out_json, sync_summary(result))
    return SyncRun(result, out_json, plot_path)


def camera_source(spec: CameraSpec, video: Path, timestamps: Path | None) -> SignalSource:
    """A session camera's settings -> how to read its pulse signal."""
    shutter = 1.0
    if spec.settings.exposure_ms is not None:
        shutter = min(1.0, spec.settings.exposure_ms * spec.fps / 1000.0)
    return SignalSource(video, spec.pulse_roi_px, shutter=shutter, readout=spec.rolling_shutter_readout,
                        timestamps=timestamps)


def with_overrides(src: SignalSource, roi: list[int] | None, shutter: float | None, readout: float | None,
                   timestamps: str | None) -> SignalSource:
    """Command-line options over a camera's settings."""
    if shutter is not None and not 0 < shutter <= 1:
        raise ConfigError("rig sync", "--*-shutter", f"expected exposure/frame period in (0, 1], got {shutter}")
    if readout is not None and not 0 <= readout < 1:
        raise ConfigError("rig sync", "--*-readout", f"expected readout time/frame period in [0, 1), got {readout}")
    if roi is not None and len(roi) != 4:
        raise ConfigError("rig sync", "--*-roi", f"expected X Y W H, got {roi}")
    return replace(
        src,
        roi_px=(int(roi[0]), int(roi[1]), int(roi[2]), int(roi[3])) if roi is not None else src.roi_px,
        shutter=shutter if shutter is not None else src.shutter,
        readout=readout if readout is not None else src.readout,
        timestamps=Path(timestamps) if timestamps is not None else src.timestamps)
