"""Packaging one take: into its staging folder (anywhere the dataset's file system is mounted: a ``--jobs`` worker,
a Dask worker or this process), then moved into the dataset by its one writer.

:func:`stage_package` writes only ``staging/<session>-<take>/``; :func:`commit_package` adds the take's manifest
entries and moves its clip folders in, each whole, so ``real-shot/`` only ever holds complete clips.
:func:`package_digest` is what a take's clips depend on, by content (the dataset keeps a take while it is unchanged).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.config import read_yaml_mapping, to_plain
from nlos_core.digest import data_digest, source_digest
from nlos_core.errors import MediaError, UserError, error_text
from nlos_core.provenance import read_record
from rig.groundtruth.io import TrackTable, load_track_csv
from rig.package.card import take_facts
from rig.package.dataset import SUBSET, next_clip_id, refresh_manifest, write_manifest
from rig.package.take import PackageConfig, TakeInfo, TakeResult, package_take, split_of, write_take_clips
from rig.pipeline.stages import CODE, load_wall_frames, wall_frames_f16_path
from rig.pipeline.takes import TakeRef
from rig.session.manifest import Session
from rig.sync.io import load_sync

log = logging.getLogger(__name__)


def calibration_errors(sess: Session) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, path in (("intrinsics", sess.calibration.ceiling_intrinsics), ("room", sess.calibration.room)):
        if path is None:
            continue
        data = read_yaml_mapping(sess.path(path))
        out[key] = {k: data[k] for k in ("reprojection_error_px", "residual_px", "residual_max_px", "frames_used")
                    if k in data}
    return out


def tracking_stats(t: TrackTable) -> dict[str, Any]:
    reproj = t.reproj_px[t.valid]
    return {"frames": len(t.frame), "measured": int(t.valid.sum()),
            "median_reproj_px": float(np.median(reproj)) if len(reproj) else None}


def package_digest(ref: TakeRef, config: PackageConfig) -> str:
    """Everything a take's clips depend on, by content: what the take's stages were made from (their inputs'
    digests, settings and code, not where the files lie), the packaging settings and the packaging code."""
    upstream = {}
    for stage in ("ceiling", "wall", "sync"):
        rec = read_record(ref.paths.folder, stage)
        if rec is None:
            raise MediaError(f"{ref.paths.folder}: the {stage} result has no provenance record")
        upstream[stage] = {"inputs": rec.inputs, "settings": rec.settings, "code": rec.code}
    sess = ref.session
    return data_digest({
        "upstream": upstream,
        "settings": {"package": to_plain(config), "room_size_m": list(sess.room_size_m),
                     "pulses": sess.pulse_light.pulses, "ceiling_fps": sess.cameras.ceiling.fps,
                     "session": sess.label, "take": ref.take.name},
        "code": source_digest(CODE["package"])})


@dataclass
class StagedTake:
    """One take packaged into its staging folder (``folder/<k>/`` per clip, ``folder/report.png``), not yet moved
    into the dataset: what a cluster worker hands back to the one writer (small: the clips stay on disk)."""

    folder: Path
    entries: list[dict[str, Any]]  # write_take_clips' manifest entries, checksums and sizes included
    summary: dict[str, Any]  # TakeResult.summary
    split: str
    tracking: dict[str, Any]
    calibration: dict[str, Any]
    no_report: str  # why the take has no quick-look page ("" when it has one, or none was asked for)
    budgets: list[dict[str, Any]] | None  # each clip's error budget (None: it could not be computed)
    recording: dict[str, Any]  # rig.package.card.take_facts: the take's subject, outfit, rates, ...


def stage_package(ref: TakeRef, staging: Path, config: PackageConfig, report: bool) -> StagedTake:
    """Package one take into ``staging/<session>-<take>/`` (clips and quick-look page) -> what to move in.

    Writes nothing but that folder (emptied first: an attempt on a worker that died may have left part of it), so
    it can run anywhere the dataset's file system is mounted; :func:`commit_package` moves it in.
    """
    sess, p = ref.session, ref.paths
    name = sess.label
    stage = staging / f"{name}-{ref.take.name}"
    shutil.rmtree(stage, ignore_errors=True)
    # Not its parents: a task still running on a worker after its run ended (Ctrl-C) must not recreate the
    # staging the client removed.
    stage.mkdir()
    frames = load_wall_frames(p.wall_frames, config.size_px)
    frames_f16 = (load_wall_frames(wall_frames_f16_path(p), config.size_px, np.float16) if config.high_precision
                  else None)
    track = load_track_csv(p.track_csv)
    sync_map, sync_data = load_sync(p.sync_json), json.loads(p.sync_json.read_text(encoding="utf-8"))
    result = package_take(frames, track, sync_map, sync_data, TakeInfo.of(sess, ref.take.name), config,
                          frames_f16=frames_f16)
    written = write_take_clips(result, stage)
    budgets = _label_budgets(sess, ref.take.name, result, track, sync_data, sync_map, config)
    no_report = ""
    if report:
        from rig.package.report import take_report  # matplotlib only when asked for

        try:
            take_report(sess, ref.take.name, result, stage / "report.png", frames)
        except (UserError, OSError) as exc:  # the clips are there: the take is packaged, only its page is missing
            no_report = f"no quick-look page ({error_text(exc)})"
    return StagedTake(stage, written, result.summary, split_of(name, ref.take.name, config), tracking_stats(track),
                      calibration_errors(sess), no_report, budgets, take_facts(sess, ref.take.name))


def commit_package(ref: TakeRef, staged: StagedTake, digest: str, manifest: dict[str, Any], dataset: Path) -> str:
    """Move a staged take into the dataset (manifest entries, clip folders, page) -> why it has no page ("").

    On an error the in-memory manifest and the clip folders are as before the take (a full disk while the clips
    are moved in must not leave the manifest claiming a take whose clips are not all there).
    """
    name = ref.session.label
    max_error_mm = ref.session.quality.max_route_error_mm
    moves = []
    held = len(manifest["clips"]), len(manifest["takes"])
    for k, entry in enumerate(staged.entries):
        clip_id = f"{next_clip_id(manifest):04d}"
        moves.append((staged.folder / str(k), dataset / SUBSET / clip_id))
        budget = {} if staged.budgets is None else {"label_error_mm": staged.budgets[k],
                                                    "label_error_flagged": staged.budgets[k]["rms"] > max_error_mm}
        manifest["clips"].append({"id": clip_id, "split": staged.split, **entry, "tracking": staged.tracking,
                                  "calibration": staged.calibration, **budget})
    flagged = {} if not staged.budgets else {"label_error_flagged": any(b["rms"] > max_error_mm
                                                                        for b in staged.budgets)}
    manifest["takes"].append({"session": name, "take": ref.take.name, "split": staged.split, "provenance": digest,
                              **staged.summary, "recording": staged.recording, **flagged})
    refresh_manifest(manifest)
    # The manifest first, then the clip folders, each moved whole: a folder in real-shot/ is always a complete
    # clip (the public loader lists the folders), and a run killed in between leaves the manifest naming clips
    # that are not there yet, which the next run notices (their digests no longer match) and redoes.
    from nlos_core.atomic import replace_folder

    moved: list[Path] = []
    try:
        write_manifest(dataset, manifest)
        for src, dst in moves:
            dst.parent.mkdir(parents=True, exist_ok=True)
            if dst.exists():
                shutil.rmtree(dst)  # left by a run that was killed: not in the manifest
            replace_folder(src, dst)
            moved.append(dst)
    except (UserError, OSError):
        del manifest["clips"][held[0]:], manifest["takes"][held[1]:]
        refresh_manifest(manifest)
        for dst in moved:
            shutil.rmtree(dst, ignore_errors=True)
        with contextlib.suppress(UserError):  # the manifest on disk may name this take's clips: not any more
            write_manifest(dataset, manifest)
        raise
    page = staged.folder / "report.png"
    if staged.no_report or not page.is_file():
        return staged.no_report
    try:
        (dataset / "reports").mkdir(exist_ok=True)
        os.replace(page, dataset / "reports" / f"{name}_{ref.take.name}.png")
    except OSError as exc:  # the clips are in: the take is packaged, only its page is missing
        return f"no quick-look page ({error_text(exc)})"
    return ""


def _label_budgets(sess: Session, take: str, result: TakeResult, track: TrackTable, sync_data: dict[str, Any],
                   sync_map: Any, config: PackageConfig) -> list[dict[str, Any]] | None:
    """Each clip's error budget (rig.package.budget); None (and a log line) where it cannot be computed."""
    from rig.package.budget import session_calibration_map, take_label_budgets

    if not result.entries:
        return []
    try:
        subject = sess.take(take).subject or sess.subject or None
        cmap = session_calibration_map(sess, sess.head_height_m(subject))
        budgets, _ = take_label_budgets(cmap, result, track, sync_data, sync_map, config.sampling)
    except (UserError, OSError, ValueError, np.linalg.LinAlgError) as exc:
        log.warning("%s/%s: no error budget: %s", sess.label, take, exc)
        return None
    for b in budgets:
        if b["rms"] > sess.quality.max_route_error_mm:
            log.warning("%s/%s: expected route error %.1f mm RMS exceeds quality.max_route_error_mm (%g mm)",
                        sess.label, take, b["rms"], sess.quality.max_route_error_mm)
    return budgets


