"""``rig process``: sessions -> dataset. Tracking, sync, cleaning and packaging of every take.

Results already computed are reused while they are newer than everything they were computed from
(processed/<take>/track.csv, sync.json). Clips go to DATASET/real-shot/NNNN, numbered on from the
clips already there; manifest.json is rewritten after every take, so an interrupted run resumes at
the first take it lacks. A dataset made with another packaging configuration is refused unless
``force`` (which starts it afresh).
"""

from __future__ import annotations

import json
import logging
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.config import read_yaml_mapping, to_plain
from nlos_core.errors import ConfigError, MediaError
from rig.groundtruth.io import load_track_csv, read_track_h5
from rig.groundtruth.track import TrackConfig, detail_path, run_track, session_track_path
from rig.package.dataset import MANIFEST, SUBSET, load_manifest, write_manifest
from rig.package.take import PackageConfig, TakeResult, package_take, split_of
from rig.session.manifest import Session, load_session
from rig.sync.run import run_sync, session_sync_path, take_sources

log = logging.getLogger(__name__)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("nlos-rig")
    except PackageNotFoundError:
        return "unknown"


def _fresh(output: Path, inputs: list[Path]) -> bool:
    """Whether ``output`` exists and is newer than every input."""
    if not output.is_file():
        return False
    t = output.stat().st_mtime
    return all(p.stat().st_mtime <= t for p in inputs if p.is_file())


def _track_config_matches(track_csv: Path, config: TrackConfig) -> bool:
    try:
        _, attrs = read_track_h5(detail_path(track_csv))
    except MediaError:
        return False
    return bool(json.loads(str(attrs.get("config", "{}"))) == to_plain(config))


def prepare_session(session: Path, progress: bool = False, track_config: TrackConfig | None = None) -> list[str]:
    """Track and sync every take of a session where the results are missing or stale -> what was (re)done."""
    track_config = track_config or TrackConfig()
    sess = load_session(Path(session))
    cal = sess.calibration
    if cal.ceiling_intrinsics is None or cal.room is None:
        raise ConfigError(sess.manifest, "calibration", "ceiling_intrinsics and room are needed: calibrate first")
    done = []
    for take in sess.takes:
        track_out = session_track_path(sess.folder, take.name)
        track_inputs = [sess.path(take.ceiling), sess.path(cal.ceiling_intrinsics), sess.path(cal.room),
                        sess.path(sess.boards.head)]
        if not (_fresh(track_out, track_inputs) and _track_config_matches(track_out, track_config)):
            run_track(track_inputs[0], track_inputs[1], track_inputs[2], track_inputs[3], track_out,
                      config=track_config, progress=progress)
            done.append(f"{take.name}: tracked")
        sync_out = session_sync_path(sess.folder, take.name)
        sync_inputs = [sess.path(take.wall), sess.path(take.ceiling), sess.manifest]
        sync_inputs += [sess.path(p) for p in (take.wall_timestamps, take.ceiling_timestamps) if p]
        if not _fresh(sync_out, sync_inputs):
            wall, ceiling = take_sources(sess, take.name)
            run_sync(wall, ceiling, sync_out, pulse_s=sess.pulse_light.pulse_s, progress=progress)
            done.append(f"{take.name}: synced")
    return done


@dataclass(frozen=True)
class ProcessSummary:
    sessions: int
    takes: int
    takes_skipped: int  # already in the dataset
    clips_written: int
    lines: list[str]

    def format(self) -> str:
        head = (f"{self.sessions} session(s), {self.takes} take(s): {self.clips_written} clip(s) written, "
                f"{self.takes_skipped} take(s) already in the dataset")
        return "\n".join([head, *self.lines])


def _calibration_errors(sess: Session) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, path in (("intrinsics", sess.calibration.ceiling_intrinsics), ("room", sess.calibration.room)):
        if path is None:
            continue
        data = read_yaml_mapping(sess.path(path))
        out[key] = {k: data[k] for k in ("reprojection_error_px", "residual_px", "residual_max_px", "frames_used")
                    if k in data}
    return out


def _tracking_stats(track_csv: Path) -> dict[str, Any]:
    t = load_track_csv(track_csv)
    reproj = t.reproj_px[t.valid]
    return {"frames": len(t.frame), "measured": int(t.valid.sum()),
            "median_reproj_px": float(np.median(reproj)) if len(reproj) else None}


def process(sessions: list[Path], dataset: Path, *, config: PackageConfig | None = None, force: bool = False,
            jobs: int = 1, progress: bool = False, report: bool = True,
            track_config: TrackConfig | None = None) -> ProcessSummary:
    """Process every take of every session into ``dataset``."""
    config = config or PackageConfig()
    track_config = track_config or TrackConfig()
    dataset = Path(dataset)
    plain = {**to_plain(config), "tracking": to_plain(track_config)}
    manifest = load_manifest(dataset)
    if manifest is not None and manifest.get("config") != plain:
        if not force:
            raise ConfigError(dataset / MANIFEST, "config",
                              f"the dataset holds clips made with {manifest.get('config')}, not {plain}: "
                              "write to another folder, or --force to start it afresh")
        shutil.rmtree(dataset / SUBSET, ignore_errors=True)
        (dataset / MANIFEST).unlink()
        manifest = None
    if manifest is None:
        manifest = {"format": "NLOS-Track real-shot", "software": {"nlos-rig": _version()}, "config": plain,
                    "clips": [], "takes": []}
    lines: list[str] = []
    folders = [Path(s) for s in sessions]
    loaded: dict[str, Session] = {}  # by name, in order
    for folder in folders:
        sess = load_session(folder)
        name = sess.name or sess.folder.name
        if name in loaded:
            raise ConfigError(sess.manifest, "name", f"{name!r} is also the name of {loaded[name].folder}: clips "
                                                     "are filed by session name, so each session needs its own")
        loaded[name] = sess
    # Tracking and sync are the heavy part and independent per session: worker processes when asked.
    if jobs > 1 and len(folders) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            done_all = pool.map(prepare_session, folders, [False] * len(folders), [track_config] * len(folders))
            for folder, done in zip(folders, done_all, strict=True):
                lines += [f"{folder.name}/{d}" for d in done]
    else:
        for folder in folders:
            lines += [f"{folder.name}/{d}" for d in prepare_session(folder, progress, track_config)]
    staging = dataset / ".staging"
    shutil.rmtree(staging, ignore_errors=True)
    _drop_incomplete_takes(dataset, manifest)
    have = {(t["session"], t["take"]) for t in manifest["takes"]}
    n_takes = skipped = written = 0
    for name, sess in loaded.items():
        calib = _calibration_errors(sess)
        for take in sess.takes:
            n_takes += 1
            if (name, take.name) in have:
                skipped += 1
                continue
            track_csv = session_track_path(sess.folder, take.name)
            stage = staging / f"{name}-{take.name}"
            result = package_take(sess, take.name, track_csv, session_sync_path(sess.folder, take.name), stage,
                                  config)
            stats = _tracking_stats(track_csv)
            split = split_of(name, take.name, config)
            moves = []
            for k, entry in enumerate(result.clips):
                clip_id = f"{_next_id(manifest):04d}"
                moves.append((stage / str(k), dataset / SUBSET / clip_id))
                manifest["clips"].append({"id": clip_id, "split": split, **entry, "tracking": stats,
                                          "calibration": calib})
            manifest["takes"].append({"session": name, "take": take.name, "split": split, **result.summary})
            manifest["updated_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
            manifest["splits"] = {s: [c["id"] for c in manifest["clips"] if c["split"] == s]
                                  for s in ("train", "val", "test")}
            # The manifest first, then the clip folders, each moved whole: a folder in real-shot/ is always a
            # complete clip (the public loader lists the folders), and a run killed in between leaves the
            # manifest naming clips that are not there yet, which the next run notices and redoes.
            write_manifest(dataset, manifest)
            for src, dst in moves:
                dst.parent.mkdir(parents=True, exist_ok=True)
                if dst.exists():
                    shutil.rmtree(dst)  # left by a run that was killed: not in the manifest
                src.rename(dst)
            written += len(moves)
            if report:
                from rig.package.report import take_report  # matplotlib only when asked for

                take_report(sess, take.name, result, dataset / "reports" / f"{name}_{take.name}.png")
            lines.append(_take_line(name, result))
    shutil.rmtree(staging, ignore_errors=True)
    return ProcessSummary(len(folders), n_takes, skipped, written, lines)


def _drop_incomplete_takes(dataset: Path, manifest: dict[str, Any]) -> None:
    """Forget takes whose clips are not all in place (a run killed while moving them): they are redone."""
    missing = {(c["session"], c["take"]) for c in manifest["clips"]
               if not all((dataset / SUBSET / c["id"] / f).is_file() for f in c["sha256"])}
    if not missing:
        return
    for c in manifest["clips"]:
        if (c["session"], c["take"]) in missing:
            shutil.rmtree(dataset / SUBSET / c["id"], ignore_errors=True)
    manifest["clips"] = [c for c in manifest["clips"] if (c["session"], c["take"]) not in missing]
    manifest["takes"] = [t for t in manifest["takes"] if (t["session"], t["take"]) not in missing]
    log.warning("redoing %d take(s) whose clips were not all written: %s", len(missing), sorted(missing))


def _next_id(manifest: dict[str, Any]) -> int:
    return 1 + max((int(c["id"]) for c in manifest["clips"]), default=-1)


def _take_line(session: str, r: TakeResult) -> str:
    s, c = r.summary, r.summary["clean"]
    unused = s["window_frames"] - s["frames_in_clips"]
    return (f"{session}/{r.take}: {s['clips']} clip(s) from {s['window_frames']} wall frames between the marks; "
            f"{unused} not in a clip ({s['window_frames'] - s['usable_in_window']} without a usable position, "
            f"the rest too short for a clip); ceiling track: {c['measured']} measured, {c['filled']} filled, "
            f"{c['flagged']} implausible, {c['unfilled']} in gaps too long to fill")
