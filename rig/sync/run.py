"""``rig sync`` as library calls: one take's two videos -> sync JSON + plot; or every take of a session."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from nlos_core.errors import ConfigError
from rig.session.manifest import CameraSpec
from rig.sync.fit import SyncError, SyncResult, sync_streams, sync_summary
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
        if r.pulse_s_measured is not None:
            given = "" if r.pulse_s is None else f", given {r.pulse_s:g} s"
            lines.append(f"pulse length measured {r.pulse_s_measured:.3f} s (±{r.pulse_s_uncertainty or 0.0:.4f})"
                         f"{given}")
        lines += [f"warning: {w}" for w in r.warnings]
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
    """Sync one take and write its sync JSON (and ``<stem>_sync.png``).

    On a refusal no JSON is written, but the plot of both signals is (when asked), and the message says where.
    """
    try:
        result = sync_streams(wall, ceiling, pulse_s=pulse_s, config=config, max_drift_ppm=max_drift_ppm,
                              progress=progress, pulse_s_source="--pulse-s")
    except SyncError as exc:
        raise plot_refusal(exc, Path(out_json), plot=plot) from None
    return write_sync_outputs(result, Path(out_json), plot=plot)


def plot_path_of(out_json: Path) -> Path:
    """Where a sync JSON's plot goes: ``<stem>_sync.png`` beside it."""
    return out_json.with_name(out_json.stem + "_sync.png")


def plot_refusal(exc: SyncError, out_json: Path, *, plot: bool = True) -> SyncError:
    """A refused sync -> the same error, its message naming the plot of both signals written beside ``out_json``."""
    if not plot or exc.streams is None:
        return exc
    from rig.sync.plot import plot_signals  # matplotlib only when asked for

    path = plot_path_of(out_json)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        plot_signals(exc.streams, path, str(exc))
    except (OSError, ValueError) as plot_exc:  # the refusal is the news; a plot that fails must not hide it
        log.warning("could not write the signal plot %s: %s", path, plot_exc)
        return exc
    return SyncError(f"{exc} (signals plotted in {path})", exc.streams)


def write_sync_outputs(result: SyncResult, out_json: Path, *, plot: bool = True) -> SyncRun:
    """Write a sync's JSON (the contract's file) and, when asked, its plot ``<stem>_sync.png``."""
    plot_path = plot_path_of(out_json) if plot else None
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
