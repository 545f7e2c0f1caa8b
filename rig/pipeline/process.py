"""``rig process``: sessions -> dataset. Every take brought up to date (rig.pipeline.takes), then packaged in order.

A take already in the dataset is kept while its content digest (what its stages were made from, the packaging
settings and code) is unchanged and its clip files are intact; from the first take that differs on, takes are
packaged again, so the dataset equals one made from scratch. A failing take is reported and the others go on.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shlex
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core import lock
from nlos_core.config import read_yaml_mapping, to_plain
from nlos_core.digest import data_digest, source_digest
from nlos_core.errors import ConfigError, MediaError, UserError, error_text
from nlos_core.provenance import read_record
from rig.groundtruth.io import TrackTable, load_track_csv
from rig.groundtruth.track import TrackConfig
from rig.package.alias import finish_alias, held_mode, prepare_alias
from rig.package.card import take_facts, write_card
from rig.package.dataset import (
    SUBSET,
    drop_takes_after,
    kept_prefix,
    load_manifest,
    next_clip_id,
    open_manifest,
    refresh_manifest,
    write_manifest,
)
from rig.package.export import small_dataset_warnings
from rig.package.take import PackageConfig, TakeInfo, TakeResult, package_take, split_of, write_take_clips
from rig.pipeline.runrecord import RunRecord, sigterm_as_interrupt
from rig.pipeline.stages import CODE, load_wall_frames
from rig.pipeline.takes import TakeOutcome, TakeRef, session_takes
from rig.pipeline.workers import prepare_all
from rig.session.manifest import Session, load_session
from rig.sync.io import load_sync

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProcessSummary:
    """What ``rig process`` did, take by take."""

    sessions: int
    outcomes: list[TakeOutcome]
    clips_written: int
    takes_kept: int

    @property
    def failed(self) -> list[TakeOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def takes(self) -> int:
        return len(self.outcomes)

    def format(self) -> str:
        head = (f"{self.sessions} session(s), {self.takes} take(s): {self.clips_written} clip(s) written, "
                f"{self.takes_kept} take(s) already in the dataset, {len(self.failed)} failed")
        rows = [head, "", f"{'take':40s} {'result':10s} detail"]
        for o in self.outcomes:
            detail = o.reason if o.status != "ok" else "; ".join(o.notes)
            if o.diagnostic is not None:
                detail += f" (plot: {o.diagnostic})"
            result = f"{o.clips} clip(s)" if o.status == "ok" and o.clips is not None else o.status
            rows.append(f"{o.session + '/' + o.take:40s} {result:10s} {detail}")
        return "\n".join(rows)


def _calibration_errors(sess: Session) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, path in (("intrinsics", sess.calibration.ceiling_intrinsics), ("room", sess.calibration.room)):
        if path is None:
            continue
        data = read_yaml_mapping(sess.path(path))
        out[key] = {k: data[k] for k in ("reprojection_error_px", "residual_px", "residual_max_px", "frames_used")
                    if k in data}
    return out


def _tracking_stats(t: TrackTable) -> dict[str, Any]:
    reproj = t.reproj_px[t.valid]
    return {"frames": len(t.frame), "measured": int(t.valid.sum()),
            "median_reproj_px": float(np.median(reproj)) if len(reproj) else None}


def dataset_config(config: PackageConfig, track_config: TrackConfig) -> dict[str, Any]:
    """The settings a dataset's clips are made with, as its manifest stores them."""
    return {**to_plain(config), "tracking": to_plain(track_config)}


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


def process(sessions: list[Path], dataset: Path, *, config: PackageConfig | None = None, force: bool = False,
            jobs: int = 1, progress: bool = False, report: bool = True, track_config: TrackConfig | None = None,
            skip: Sequence[str] = (), work: Path | None = None, verify: bool = False, wait_s: float = 0.0,
            command: str = "", alias: str | None = None, scheduler: str | None = None,
            local_workers: int = 0) -> ProcessSummary:
    """Process every take of every session into ``dataset``; a failing take is reported, the others go on.

    ``skip`` names takes to leave out (``SESSION/TAKE``, the session as typed or by name); ``work`` is where
    per-take results go instead of ``SESSION/processed/``; ``verify`` re-hashes every byte of the clips of the
    takes a rerun keeps (otherwise their files' sizes are checked). The dataset is locked for the whole run
    (nlos_core.lock: a second writer is refused, naming this one, unless it waits ``wait_s``), and the manifest's
    ``run`` records what was asked and how the run ended (running, complete, partial, interrupted). ``alias``
    is the form of ``real_shot/`` (rig.package.alias: "link" or "copy"; None keeps the dataset's, a link for a new
    one). Every run ends by rewriting the card ``DATASET/README.md`` and warning when the dataset is too small for
    a split, ours or the authors' (rig.package.export.small_dataset_warnings).

    With ``scheduler`` (a Dask scheduler's address) or ``local_workers`` (a LocalCluster of that many processes)
    each take is a task on the cluster (rig.pipeline.cluster); this process stays the dataset's one writer.
    """
    dataset = Path(dataset)
    options: dict[str, Any] = {"force": force, "verify": verify, "skip": list(skip),
                               "work": None if work is None else str(work), "jobs": jobs}
    on_cluster = bool(scheduler or local_workers)
    if on_cluster:
        from rig.pipeline.cluster import connect, require_distributed

        require_distributed("--scheduler" if scheduler else "--local-workers")  # before the lock is taken
        options["cluster"] = scheduler or f"local:{local_workers}"
    run = RunRecord([str(s) for s in sessions], options)
    with lock.exclusive(dataset, command=command or shlex.join(sys.argv), wait_s=wait_s,
                        hint="wait for it to end (or --wait SECONDS)"), sigterm_as_interrupt():
        try:
            with contextlib.ExitStack() as stack:
                client = None
                if on_cluster:
                    # After the cluster is closed (callbacks run last first): a task it was still running when
                    # the run stopped (Ctrl-C) may have written into staging after the run removed it.
                    stack.callback(shutil.rmtree, dataset / ".staging", ignore_errors=True)
                    client = stack.enter_context(connect(scheduler, local_workers))
                summary = _process_locked(sessions, dataset, run, config=config, force=force, jobs=jobs,
                                          progress=progress, report=report, track_config=track_config, skip=skip,
                                          work=work, verify=verify, alias=alias,
                                          client=client)
        except BaseException as exc:  # recorded, then re-raised: Ctrl-C, SIGTERM, a full disk, a bug
            run.end(dataset, "interrupted", reason=str(exc) or type(exc).__name__)
            with contextlib.suppress(UserError, OSError):  # the card says how it ended, where it can be written
                if run.record:
                    write_card(dataset)
            raise
        run.end(dataset, "partial" if run.failed else "complete")
        write_card(dataset)  # (not for a dataset that has never held a clip)
        for warning in small_dataset_warnings(dataset, load_manifest(dataset) or {}):
            log.warning("%s", warning)
    return summary


def _process_locked(sessions: list[Path], dataset: Path, run: RunRecord, *, config: PackageConfig | None,
                    force: bool, jobs: int, progress: bool, report: bool, track_config: TrackConfig | None,
                    skip: Sequence[str], work: Path | None, verify: bool, alias: str | None = None,
                    client: Any = None) -> ProcessSummary:
    config = config or PackageConfig()
    track_config = track_config or TrackConfig()
    plain = dataset_config(config, track_config)
    before = load_manifest(dataset) or {}  # the alias as it was, before --force can start the manifest afresh
    manifest = open_manifest(dataset, plain, force)  # refuse other settings before any heavy work
    # real_shot/ (the authors' loader's name) before any heavy work: a filesystem without links stops the run now
    manifest["alias"] = prepare_alias(dataset, alias, held_mode(before), before.get("clips", []))
    refs_by_session: list[list[TakeRef]] = []
    names: dict[str, Path] = {}
    broken: list[TakeOutcome] = []  # sessions that cannot be read: reported, the others go on
    for folder in sessions:
        try:
            refs = session_takes(Path(folder), work=work, dataset=dataset)
            sess_name = refs[0].session.label if refs else load_session(Path(folder)).label
        except UserError as exc:
            broken.append(TakeOutcome(str(folder), "*", "failed", f"session: {exc}"))
            continue
        if sess_name in names:  # a mistake on the command line: refused before any work
            raise ConfigError(Path(folder) / "session.yaml", "name",
                              f"{sess_name!r} is also the name of {names[sess_name]}: clips are filed by "
                              "session name, so each session needs its own")
        names[sess_name] = Path(folder)
        refs_by_session.append(refs)
    outcomes: dict[tuple[str, str], TakeOutcome] = {}
    todo: list[list[TakeRef]] = []
    for refs in refs_by_session:
        keep = []
        for r in refs:
            why = r.take.exclude or _skipped(r, skip)
            if why:
                outcomes[(r.session.label, r.take.name)] = TakeOutcome(str(r.layout.session), r.take.name, "excluded",
                                                                       why)
            else:
                keep.append(r)
        todo.append(keep)
    run.start(dataset, manifest, [f"{r.session.label}/{r.take.name}" for refs in refs_by_session for r in refs],
              [{"take": f"{k[0]}/{k[1]}", "reason": o.reason} for k, o in outcomes.items()])
    staging = dataset / ".staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    written = 0
    staged: dict[tuple[str, str], Any] = {}  # on a cluster: what the workers packaged into staging
    try:
        if client is None:
            prepared = prepare_all(todo, track_config, config.size_px, progress, jobs)
        else:
            from rig.pipeline.cluster import run_takes

            held = {(t.get("session"), t.get("take")): t.get("provenance") for t in manifest["takes"]}
            prepared, found, staged = run_takes(client, todo, held, staging, config, track_config, report, progress)
        for o, r in prepared:
            outcomes[(r.session.label, r.take.name)] = o
        good = [r for o, r in prepared if o.status == "ok"]
        wanted = [(r.session.label, r.take.name, package_digest(r, config)) for r in good]
        if client is not None:
            good, wanted = _same_code(good, wanted, found, outcomes)
        kept = kept_prefix(dataset, manifest, wanted, rehash=verify)
        drop_takes_after(dataset, manifest, kept)
        write_manifest(dataset, manifest)  # kept clips of an older manifest have their sizes now
        redo = list(zip(good, wanted, strict=True))[kept:]
        if client is not None:  # found in the dataset by a worker, but packaged again after all (after a change)
            from rig.pipeline.cluster import stage_takes

            staged.update(stage_takes(client, [r for r, (s, t, _) in redo if (s, t) not in staged], staging,
                                      config, report))
        for r, (_, _, digest) in redo:
            o = outcomes[(r.session.label, r.take.name)]
            try:
                done = staged.pop((r.session.label, r.take.name), None) or stage_package(r, staging, config, report)
                if isinstance(done, (UserError, OSError)):  # raised on a worker
                    raise done
                no_report = commit_package(r, done, digest, manifest, dataset)
            except (UserError, OSError) as exc:  # a full disk fails this take; the manifest does not claim it
                o.status, o.reason = "failed", f"package: {error_text(exc)}"
                continue
            o.clips = len(done.entries)
            written += len(done.entries)
            if not done.entries:
                o.notes.append(_no_clip_advice(done, config, track_config))
            if no_report:
                o.notes.append(no_report)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # also after an error or Ctrl-C: no half-written clip is left
    for r in good[:kept]:
        o = outcomes[(r.session.label, r.take.name)]
        o.clips = sum(1 for c in manifest["clips"] if (c["session"], c["take"]) == (r.session.label, r.take.name))
        o.notes.append("already in the dataset")
    finish_alias(dataset, manifest["alias"], manifest["clips"])
    ordered = [outcomes[(r.session.label, r.take.name)] for refs in refs_by_session for r in refs]
    run.failed = [{"take": f"{o.session}/*", "reason": o.reason} for o in broken]
    run.failed += [{"take": f"{s}/{t}", "reason": o.reason} for (s, t), o in outcomes.items() if o.status == "failed"]
    return ProcessSummary(len(sessions), broken + ordered, written, kept)


def _same_code(good: list[TakeRef], wanted: list[tuple[str, str, str]], found: dict[tuple[str, str], str],
               outcomes: dict[tuple[str, str], TakeOutcome]) -> tuple[list[TakeRef], list[tuple[str, str, str]]]:
    """The takes whose package digest a cluster worker found as this client does; the others fail (the worker
    runs other packaging code, or saw other files: its clips would not be those the manifest describes)."""
    same = [i for i, (s, t, digest) in enumerate(wanted) if found.get((s, t)) == digest]
    for i in sorted(set(range(len(good))) - set(same)):
        o = outcomes[wanted[i][:2]]
        o.status, o.reason = "failed", ("package: the worker's package digest differs from this client's: install "
                                        "the same nlos-rig on every worker and the client, on one shared file system")
    return [good[i] for i in same], [wanted[i] for i in same]


def _skipped(ref: TakeRef, skip: Sequence[str]) -> str:
    for item in skip:
        session, _, take = item.rpartition("/")
        if take == ref.take.name and session in (str(ref.layout.session), ref.session.label,
                                                 str(ref.layout.session).rstrip("/")):
            return "--skip"
    return ""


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
    track = load_track_csv(p.track_csv)
    sync_map, sync_data = load_sync(p.sync_json), json.loads(p.sync_json.read_text(encoding="utf-8"))
    result = package_take(frames, track, sync_map, sync_data, TakeInfo.of(sess, ref.take.name), config)
    written = write_take_clips(result, stage)
    budgets = _label_budgets(sess, ref.take.name, result, track, sync_data, sync_map, config)
    no_report = ""
    if report:
        from rig.package.report import take_report  # matplotlib only when asked for

        try:
            take_report(sess, ref.take.name, result, stage / "report.png", frames)
        except (UserError, OSError) as exc:  # the clips are there: the take is packaged, only its page is missing
            no_report = f"no quick-look page ({error_text(exc)})"
    return StagedTake(stage, written, result.summary, split_of(name, ref.take.name, config), _tracking_stats(track),
                      _calibration_errors(sess), no_report, budgets, take_facts(sess, ref.take.name))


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


def _no_clip_advice(result: TakeResult | StagedTake, config: PackageConfig, track_config: TrackConfig) -> str:
    """Why a take gave no clip, and what would change that."""
    s = result.summary
    window, usable = s["window_frames"], s["usable_in_window"]
    run = int(s.get("longest_usable_run", 0))
    tips = []
    if usable < 0.5 * window:
        # Most frames unmeasured: often the set-up (the walking area outside the ceiling view, markers too small
        # there), which `rig check` measures from the calibration.
        tips.append("`rig check` says whether the ceiling camera covers the walking area with markers large enough")
        if track_config.min_markers == 0:
            tips.append("--min-markers 3 accepts frames with one marker covered")
    if run and run < config.clip_frames:
        tips.append(f"--clip-frames {run} fits the longest usable run")
    why = (f"no clip: {usable} of {window} wall frames between the marks have a usable position, the longest run "
           f"{run} < {config.clip_frames} frames per clip")
    return why + (" (" + "; ".join(tips) + ")" if tips else "")
