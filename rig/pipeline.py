"""The stages of a take and the one take loop: ``rig track SESSION``, ``rig sync SESSION`` and ``rig process``.

Per take, each video is decoded once:

- **ceiling** pass: the head board tracked in every frame (track CSV, HDF5 detail, plot) and, from the same
  decoded frames, the ceiling's pulse-light reductions;
- **wall** pass: the wall's pulse-light reductions and every wall frame reduced as clips store it (the crop,
  area-averaged to ``size_px`` square, before rounding);
- **sync**: pulses found in both signals, paired, clock model fitted (sync JSON, plot): no decoding;
- **package**: the cleaned track sampled at every wall frame, cut into clips, written into the dataset.

Each of the first three is a :class:`Stage` whose result is cached in the take's work folder
(:mod:`rig.session.layout`) with its provenance (:mod:`nlos_core.provenance`): it is reused only when the
inputs' content, the settings the stage reads, its code and its own output files are as recorded; otherwise
it is recomputed and the log says why. A take that fails is reported and the loop goes on with the others.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.atomic import atomic_path
from nlos_core.config import differences, read_yaml_mapping, to_plain
from nlos_core.digest import data_digest, file_digest, source_digest
from nlos_core.errors import ConfigError, MediaError, UserError
from nlos_core.provenance import digests, read_record, record_path, why_stale, write_record
from nlos_core.version import package_version
from rig.groundtruth.io import load_track_csv
from rig.groundtruth.track import TrackConfig, run_track
from rig.package.dataset import MANIFEST, SUBSET, load_manifest, write_manifest
from rig.package.frames import wall_transform
from rig.package.take import (
    PackageConfig,
    TakeInfo,
    TakeResult,
    normalize_config,
    package_take,
    split_of,
    write_take_clips,
)
from rig.session.layout import SessionLayout, TakePaths, session_layout
from rig.session.manifest import _TAKE_NAME, Session, Take, load_session
from rig.sync.fit import sync_signals
from rig.sync.io import load_sync
from rig.sync.pulses import PulseConfig
from rig.sync.run import camera_source, write_sync_outputs
from rig.sync.signals import SignalReducer, SignalSource, check_roi, load_signal, save_signal, stream_data

log = logging.getLogger(__name__)

_DECODE = ("rig.media.video", "rig.media.rawvideo")
CODE = {
    "ceiling": ("rig.pipeline", "rig.groundtruth.track", "rig.groundtruth.io", "calibration.detect",
                "calibration.edges", "calibration.headpose", "calibration.room", "calibration.camera",
                "calibration.boards", "rig.sync.signals", *_DECODE),
    "ceiling_signal": ("rig.pipeline", "rig.sync.signals", *_DECODE),
    "wall": ("rig.pipeline", "rig.package.frames", "rig.sync.signals", *_DECODE),
    "sync": ("rig.pipeline", "rig.sync.signals", "rig.sync.pulses", "rig.sync.fit", "rig.sync.io", "rig.sync.run"),
    "package": ("rig.pipeline", "rig.package.take", "rig.package.clips", "rig.package.dataset",
                "rig.groundtruth.clean", "rig.package.frames"),
}
"""The modules whose source is each stage's code version."""


@dataclass(frozen=True)
class Stage:
    """One cached step of a take.

    Attributes:
        name: ``ceiling``, ``wall`` or ``sync``.
        folder: where its outputs and provenance live.
        inputs: input name -> file (their content is digested).
        settings: the settings the stage reads, as plain data.
        outputs: output name -> file the run writes (the plots are not results and not listed).
        run: computes and writes the outputs.
    """

    name: str
    folder: Path
    inputs: dict[str, Path]
    settings: dict[str, Any]
    outputs: dict[str, Path]
    run: Callable[[], None]


def ensure(stage: Stage, *, context: str = "") -> str | None:
    """Run ``stage`` unless its cached result is provably current -> why it was (re)computed, or None."""
    code = source_digest(CODE[stage.name])
    if read_record(stage.folder, stage.name) is None and not record_path(stage.folder, stage.name).exists():
        # A first run: nothing to compare with, so the inputs are hashed while the stage decodes them (a thread
        # of its own; hashlib lets go of the GIL), not before it.
        with ThreadPoolExecutor(max_workers=1) as pool:
            hashing = pool.submit(digests, stage.inputs)
            stage.run()
            inputs = hashing.result()
        write_record(stage.folder, stage.name, code, inputs, stage.settings, stage.outputs)
        return "no earlier result"
    inputs = digests(stage.inputs)
    why = why_stale(stage.folder, stage.name, code, inputs, stage.settings, stage.outputs)
    if why is None:
        return None
    log.warning("%s%s: recomputing (%s)", context, stage.name, why)
    stage.run()
    write_record(stage.folder, stage.name, code, inputs, stage.settings, stage.outputs)
    return why


# ----------------------------------------------------------------------------------------------- passes


def _signal_source(sess: Session, take: Take, cam: str) -> SignalSource:
    spec = sess.cameras.wall if cam == "wall" else sess.cameras.ceiling
    video = take.wall if cam == "wall" else take.ceiling
    ts = take.wall_timestamps if cam == "wall" else take.ceiling_timestamps
    return camera_source(spec, sess.path(video), sess.path(ts) if ts else None)


def _signal_settings(src: SignalSource) -> dict[str, Any]:
    """What the per-frame reduction depends on (the rest of a source's settings is the sync's)."""
    return {"roi_px": list(src.roi_px) if src.roi_px is not None else None}


def ceiling_stage(sess: Session, take: Take, paths: TakePaths, config: TrackConfig, *, progress: bool = False,
                  plot: bool = True, allow_truncated: bool = False) -> Stage:
    """Track the head board and reduce the ceiling's pulse light, in one decode of the ceiling video."""
    cal = sess.calibration
    missing = [key for key, value in (("calibration.ceiling_intrinsics", cal.ceiling_intrinsics),
                                      ("calibration.room", cal.room)) if value is None]
    if missing:
        raise ConfigError(sess.manifest, missing[0],
                          "needed for tracking: run `rig calibrate intrinsics` / `rig calibrate room` and add it")
    assert cal.ceiling_intrinsics is not None and cal.room is not None
    video = sess.path(take.ceiling)
    inputs = {"ceiling_video": video, "intrinsics": sess.path(cal.ceiling_intrinsics), "room": sess.path(cal.room),
              "head_board": sess.path(sess.boards.head)}
    src = _signal_source(sess, take, "ceiling")

    def run() -> None:
        from rig.media.video import probe_video

        info = probe_video(video)
        check_roi(src, info.width, info.height)
        reducer = SignalReducer(src)
        run_track(video, inputs["intrinsics"], inputs["room"], inputs["head_board"], paths.track_csv, config=config,
                  progress=progress, plot=plot, allow_truncated=allow_truncated, also=reducer.add)
        save_signal(paths.ceiling_signal, reducer.rows(), info.fps, (info.width, info.height))

    settings = {"tracking": to_plain(config), "allow_truncated": allow_truncated, "signal": _signal_settings(src)}
    outputs = {"track.csv": paths.track_csv, "track.h5": paths.track_h5, "ceiling_signal": paths.ceiling_signal}
    return Stage("ceiling", paths.folder, inputs, settings, outputs, run)


def ceiling_signal_stage(sess: Session, take: Take, paths: TakePaths, *, progress: bool = False) -> Stage:
    """Only the ceiling's pulse-light reductions (``rig sync SESSION`` of a session not calibrated or tracked).

    Its output is byte for byte the one the ceiling pass writes from the same video, so either may feed sync.
    """
    video = sess.path(take.ceiling)
    src = _signal_source(sess, take, "ceiling")

    def run() -> None:
        from tqdm import tqdm

        from rig.media.video import decoded_frames, probe_video

        info = probe_video(video)
        check_roi(src, info.width, info.height)
        reducer = SignalReducer(src)
        with tqdm(total=info.frames, unit="frame", desc=f"{take.name} ceiling", disable=not progress,
                  leave=False) as bar:
            for frame in decoded_frames(video, buffer=16):
                reducer.add(frame)
                bar.update(1)
        rows = reducer.rows()
        if len(rows) < info.frames:
            raise MediaError(f"{video}: truncated or damaged: its header says {info.frames} frames but only "
                             f"{len(rows)} could be decoded")
        save_signal(paths.ceiling_signal, rows, info.fps, (info.width, info.height))

    return Stage("ceiling_signal", paths.folder, {"ceiling_video": video}, {"signal": _signal_settings(src)},
                 {"ceiling_signal": paths.ceiling_signal}, run)


def wall_stage(sess: Session, take: Take, paths: TakePaths, size_px: int, *, progress: bool = False) -> Stage:
    """Reduce the wall's pulse light and every wall frame as clips store it, in one decode of the wall video."""
    video = sess.path(take.wall)
    src = _signal_source(sess, take, "wall")
    spec = sess.cameras.wall

    def run() -> None:
        from tqdm import tqdm

        from rig.media.video import decoded_frames, probe_video

        info = probe_video(video)
        check_roi(src, info.width, info.height)
        transform = wall_transform(spec, size_px, (info.width, info.height))
        reducer = SignalReducer(src)
        n = 0
        with atomic_path(paths.wall_frames) as tmp, tmp.open("wb") as fh, \
                tqdm(total=info.frames, unit="frame", desc=f"{take.name} wall", disable=not progress,
                     leave=False) as bar:
            for frame in decoded_frames(video, buffer=16):
                reducer.add(frame)
                fh.write(np.ascontiguousarray(transform(frame), dtype=np.float32).tobytes())
                n += 1
                bar.update(1)
            if n < info.frames:
                raise MediaError(f"{video}: truncated or damaged: its header says {info.frames} frames but only "
                                 f"{n} could be decoded")
        save_signal(paths.wall_signal, reducer.rows(), info.fps, (info.width, info.height))

    settings = {"signal": _signal_settings(src), "frames": {"size_px": size_px, "crop": to_plain(spec.crop)}}
    outputs = {"wall_signal": paths.wall_signal, "wall_frames": paths.wall_frames}
    return Stage("wall", paths.folder, {"wall_video": video}, settings, outputs, run)


def load_wall_frames(path: Path, size_px: int) -> np.ndarray:
    """The wall pass's reduced frames -> ``(N, S, S, 3) float32`` RGB (memory-mapped, read-only)."""
    frame_bytes = size_px * size_px * 3 * 4
    size = path.stat().st_size
    if size % frame_bytes:
        raise MediaError(f"{path}: {size} bytes is not a whole number of {size_px}x{size_px} frames")
    return np.memmap(path, dtype=np.float32, mode="r", shape=(size // frame_bytes, size_px, size_px, 3))


def sync_stage(sess: Session, take: Take, paths: TakePaths, *, config: PulseConfig | None = None,
               max_drift_ppm: float = 1000.0, plot: bool = True) -> Stage:
    """Find the pulses in both passes' signals and fit the clock model (no decoding)."""
    cfg = config or PulseConfig()
    wall_src, ceil_src = _signal_source(sess, take, "wall"), _signal_source(sess, take, "ceiling")
    pulse_s = sess.pulse_light.pulse_s
    inputs = {"wall_signal": paths.wall_signal, "ceiling_signal": paths.ceiling_signal}
    for name, ts in (("wall_timestamps", wall_src.timestamps), ("ceiling_timestamps", ceil_src.timestamps)):
        if ts is not None:
            inputs[name] = ts

    def run() -> None:
        datas = []
        for src, path in ((wall_src, paths.wall_signal), (ceil_src, paths.ceiling_signal)):
            rows, fps, size = load_signal(path)
            datas.append(stream_data(src, rows, fps, size, pulse_s))
        result = sync_signals(wall_src, datas[0], ceil_src, datas[1], pulse_s=pulse_s, config=cfg,
                              max_drift_ppm=max_drift_ppm)
        write_sync_outputs(result, paths.sync_json, plot=plot)

    def source_settings(src: SignalSource) -> dict[str, Any]:
        return {"roi_px": list(src.roi_px) if src.roi_px is not None else None, "bands": src.bands,
                "shutter": src.shutter, "readout": src.readout, "surround": src.surround}

    settings = {"pulse_s": pulse_s, "max_drift_ppm": max_drift_ppm, "detector": to_plain(cfg),
                "wall": source_settings(wall_src), "ceiling": source_settings(ceil_src)}
    return Stage("sync", paths.folder, inputs, settings, {"sync.json": paths.sync_json}, run)


# ------------------------------------------------------------------------------------------ take loop


@dataclass(frozen=True)
class TakeRef:
    """One take of one session, as the loop meets it."""

    session: Session
    take: Take
    layout: SessionLayout

    @property
    def label(self) -> str:
        return f"{self.layout.session}/{self.take.name}"

    @property
    def paths(self) -> TakePaths:
        return self.layout.take(self.take.name)


@dataclass
class TakeOutcome:
    """What happened to one take: its status is ``ok``, ``failed`` or ``excluded``."""

    session: str
    take: str
    status: str = "ok"
    reason: str = ""
    notes: list[str] = field(default_factory=list)
    clips: int | None = None
    diagnostic: Path | None = None


def session_takes(session: Path, *, takes: Sequence[str] | None = None, work: Path | None = None,
                  dataset: Path | None = None) -> list[TakeRef]:
    """A session's takes (or those named) with the folder their results go to."""
    sess = load_session(Path(session))
    name = sess.label
    if not _TAKE_NAME.match(name):
        raise ConfigError(sess.manifest, "name", f"{name!r} cannot name a folder (letters, digits, '_', '-' or '.'; "
                                                 "with no name, the session folder's name is used)")
    known = [t.name for t in sess.takes]
    unknown = sorted(set(takes or []) - set(known))
    if unknown:
        raise ConfigError(sess.manifest, "takes", f"no take called {unknown[0]!r} (takes: {', '.join(known)})")
    layout = session_layout(Path(session), name, work=work, dataset=dataset)
    return [TakeRef(sess, t, layout) for t in sess.takes if not takes or t.name in takes]


def _diagnostic(ref: TakeRef, stage: str) -> Path | None:
    """After a failure: a plot a person can look at (the pulse signals, or the tracking coverage)."""
    from rig.package.diagnostics import signal_plot, track_coverage_plot

    try:
        if stage == "ceiling" and ref.paths.track_csv.is_file():
            return track_coverage_plot(ref.paths.track_csv, ref.paths.folder / "failed_track.png")
        if stage in ("sync", "wall", "ceiling"):
            return signal_plot({cam: path for cam, path in (("wall", ref.paths.wall_signal),
                                                           ("ceiling", ref.paths.ceiling_signal)) if path.is_file()},
                               ref.paths.folder / "failed_signals.png", title=ref.label)
    except (UserError, OSError, ValueError) as exc:
        log.debug("no diagnostic plot for %s: %s", ref.label, exc)
    return None


def prepare_take(ref: TakeRef, *, track_config: TrackConfig, size_px: int, progress: bool = False,
                 stages: Sequence[str] = ("ceiling", "wall", "sync"), plot: bool = True,
                 max_drift_ppm: float = 1000.0, raise_errors: bool = False, allow_truncated: bool = False
                 ) -> TakeOutcome:
    """Bring a take's cached stages up to date -> its outcome (a failure is caught and described, not raised)."""
    out = TakeOutcome(str(ref.layout.session), ref.take.name)
    context = f"{ref.label}: "
    builders: dict[str, Callable[[], Stage]] = {
        "ceiling": lambda: ceiling_stage(ref.session, ref.take, ref.paths, track_config, progress=progress,
                                         plot=plot, allow_truncated=allow_truncated),
        "ceiling_signal": lambda: ceiling_signal_stage(ref.session, ref.take, ref.paths, progress=progress),
        "wall": lambda: wall_stage(ref.session, ref.take, ref.paths, size_px, progress=progress),
        "sync": lambda: sync_stage(ref.session, ref.take, ref.paths, max_drift_ppm=max_drift_ppm, plot=plot),
    }
    for name in stages:
        try:
            why = ensure(builders[name](), context=context)
        except UserError as exc:
            if raise_errors:
                raise
            out.status, out.reason = "failed", f"{name}: {exc}"
            out.diagnostic = _diagnostic(ref, name)
            return out
        if why is not None:
            out.notes.append(f"{name} {'computed' if why == 'no earlier result' else 'recomputed: ' + why}")
    return out


def _prepare_session(refs: list[TakeRef], track_config: TrackConfig, size_px: int, progress: bool
                     ) -> list[TakeOutcome]:
    return [prepare_take(r, track_config=track_config, size_px=size_px, progress=progress) for r in refs]


# ---------------------------------------------------------------------------------------------- process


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

    @property
    def takes_skipped(self) -> int:
        return self.takes_kept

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


def _tracking_stats(track_csv: Path) -> dict[str, Any]:
    t = load_track_csv(track_csv)
    reproj = t.reproj_px[t.valid]
    return {"frames": len(t.frame), "measured": int(t.valid.sum()),
            "median_reproj_px": float(np.median(reproj)) if len(reproj) else None}


def dataset_config(config: PackageConfig, track_config: TrackConfig) -> dict[str, Any]:
    """The settings a dataset's clips are made with, as its manifest stores them."""
    return {**to_plain(config), "tracking": to_plain(track_config)}


def _open_manifest(dataset: Path, plain: dict[str, Any], force: bool) -> dict[str, Any]:
    manifest = load_manifest(dataset)
    if manifest is not None:
        held = normalize_config(manifest.get("config"))
        if held != plain:
            changed = differences(held, plain)
            if not force:
                raise ConfigError(dataset / MANIFEST, "config",
                                  "the dataset holds clips made with other settings (" + "; ".join(changed)
                                  + "): write to another folder, or --force to start it afresh")
            log.warning("--force: starting %s afresh (%s)", dataset, "; ".join(changed))
            _remove_clips(dataset, manifest["clips"])
            (dataset / MANIFEST).unlink()
            manifest = None
        else:
            manifest["config"] = plain  # an older flat form of the same settings
    if manifest is None:
        manifest = {"format": "NLOS-Track real-shot", "software": {"nlos-rig": package_version()}, "config": plain,
                    "clips": [], "takes": []}
    return manifest


def _clip_folder(dataset: Path, clip_id: Any) -> Path:
    """A manifest's clip id -> its folder, refusing any id that is not a plain folder name inside the dataset."""
    if not isinstance(clip_id, str) or not clip_id.isdigit():
        raise ConfigError(Path(dataset) / MANIFEST, "clips.id", f"expected a clip number like '0000', got {clip_id!r}")
    return Path(dataset) / SUBSET / clip_id


def _remove_clips(dataset: Path, clips: list[dict[str, Any]]) -> None:
    for c in clips:
        shutil.rmtree(_clip_folder(dataset, c.get("id")), ignore_errors=True)


def _package_digest(ref: TakeRef, config: PackageConfig) -> str:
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


def _kept_prefix(dataset: Path, manifest: dict[str, Any], wanted: list[tuple[str, str, str]]) -> int:
    """How many of the manifest's takes are the first of ``wanted`` (session, take, digest), unchanged and with
    every clip file in place as the manifest's checksums say (a run killed while moving clips in leaves some out)."""
    n = 0
    for entry, (session, take, digest) in zip(manifest["takes"], wanted, strict=False):
        if (entry.get("session"), entry.get("take"), entry.get("provenance")) != (session, take, digest):
            break
        clips = [c for c in manifest["clips"] if (c.get("session"), c.get("take")) == (session, take)]
        if not all(_clip_intact(dataset, c) for c in clips):
            log.warning("%s/%s: clip files missing or changed in %s: packaging it again", session, take, dataset)
            break
        n += 1
    return n


def _clip_intact(dataset: Path, clip: dict[str, Any]) -> bool:
    folder = _clip_folder(dataset, clip.get("id"))
    sums = clip.get("sha256")
    if not isinstance(sums, dict) or not sums:
        return False
    for name, digest in sums.items():
        path = folder / str(name)
        if Path(str(name)).name != name or not path.is_file():
            return False
        try:
            if file_digest(path) != f"sha256:{digest}":
                return False
        except MediaError:
            return False
    return True


def process(sessions: list[Path], dataset: Path, *, config: PackageConfig | None = None, force: bool = False,
            jobs: int = 1, progress: bool = False, report: bool = True, track_config: TrackConfig | None = None,
            skip: Sequence[str] = (), work: Path | None = None) -> ProcessSummary:
    """Process every take of every session into ``dataset``; a failing take is reported, the others go on.

    ``skip`` names takes to leave out (``SESSION/TAKE``, the session as typed or by name); ``work`` is where
    per-take results go instead of ``SESSION/processed/``.
    """
    config = config or PackageConfig()
    track_config = track_config or TrackConfig()
    dataset = Path(dataset)
    plain = dataset_config(config, track_config)
    manifest = _open_manifest(dataset, plain, force)  # refuse other settings before any heavy work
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
    prepared = _prepare_all(todo, track_config, config.size_px, progress, jobs)
    for o, r in prepared:
        outcomes[(r.session.label, r.take.name)] = o
    good = [r for o, r in prepared if o.status == "ok"]
    wanted = [(r.session.label, r.take.name, _package_digest(r, config)) for r in good]
    kept = _kept_prefix(dataset, manifest, wanted)
    _drop_takes_after(dataset, manifest, kept)
    written = 0
    staging = dataset / ".staging"
    shutil.rmtree(staging, ignore_errors=True)
    for r, (_, _, digest) in list(zip(good, wanted, strict=True))[kept:]:
        o = outcomes[(r.session.label, r.take.name)]
        try:
            result = _package_one(r, digest, manifest, dataset, staging, config, report)
        except UserError as exc:
            o.status, o.reason = "failed", f"package: {exc}"
            continue
        o.clips = len(result.clips)
        written += len(result.clips)
        if not result.clips:
            o.notes.append(_no_clip_advice(result, config, track_config))
    for r, _ in [(r, 0) for r in good[:kept]]:
        o = outcomes[(r.session.label, r.take.name)]
        o.clips = sum(1 for c in manifest["clips"] if (c["session"], c["take"]) == (r.session.label, r.take.name))
        o.notes.append("already in the dataset")
    shutil.rmtree(staging, ignore_errors=True)
    ordered = [outcomes[(r.session.label, r.take.name)] for refs in refs_by_session for r in refs]
    return ProcessSummary(len(sessions), broken + ordered, written, kept)


def _skipped(ref: TakeRef, skip: Sequence[str]) -> str:
    for item in skip:
        session, _, take = item.rpartition("/")
        if take == ref.take.name and session in (str(ref.layout.session), ref.session.label,
                                                 str(ref.layout.session).rstrip("/")):
            return "--skip"
    return ""


def _prepare_all(todo: list[list[TakeRef]], track_config: TrackConfig, size_px: int, progress: bool, jobs: int
                 ) -> list[tuple[TakeOutcome, TakeRef]]:
    """Tracking, the wall pass and sync of every take: the heavy, independent part (worker processes if asked)."""
    if jobs > 1 and len(todo) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = list(pool.map(_prepare_session, todo, [track_config] * len(todo), [size_px] * len(todo),
                                    [False] * len(todo)))
    else:
        results = [_prepare_session(refs, track_config, size_px, progress) for refs in todo]
    return [(o, r) for refs, outs in zip(todo, results, strict=True) for o, r in zip(outs, refs, strict=True)]


def _drop_takes_after(dataset: Path, manifest: dict[str, Any], kept: int) -> None:
    """Forget (and delete the clips of) every take after the first ``kept``: they are packaged again, in order."""
    keep = {(t["session"], t["take"]) for t in manifest["takes"][:kept]}
    dropped = [c for c in manifest["clips"] if (c.get("session"), c.get("take")) not in keep]
    if not dropped and len(manifest["takes"]) == kept:
        return
    _remove_clips(dataset, dropped)
    redo = [f"{t['session']}/{t['take']}" for t in manifest["takes"][kept:]]
    if redo:
        log.warning("packaging again (changed, or after a changed take): %s", ", ".join(redo))
    manifest["clips"] = [c for c in manifest["clips"] if (c.get("session"), c.get("take")) in keep]
    manifest["takes"] = manifest["takes"][:kept]
    _refresh(manifest)
    write_manifest(dataset, manifest)


def _refresh(manifest: dict[str, Any]) -> None:
    manifest["updated_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    manifest["splits"] = {s: [c["id"] for c in manifest["clips"] if c["split"] == s] for s in ("train", "val", "test")}


def _next_id(manifest: dict[str, Any]) -> int:
    return 1 + max((int(c["id"]) for c in manifest["clips"]), default=-1)


def _package_one(ref: TakeRef, digest: str, manifest: dict[str, Any], dataset: Path, staging: Path,
                 config: PackageConfig, report: bool) -> TakeResult:
    sess, p = ref.session, ref.paths
    name = sess.label
    stage = staging / f"{name}-{ref.take.name}"
    frames = load_wall_frames(p.wall_frames, config.size_px)
    result = package_take(frames, load_track_csv(p.track_csv), load_sync(p.sync_json),
                          json.loads(p.sync_json.read_text(encoding="utf-8")), TakeInfo.of(sess, ref.take.name), config)
    written = write_take_clips(result, stage)
    stats = _tracking_stats(p.track_csv)
    calib = _calibration_errors(sess)
    split = split_of(name, ref.take.name, config)
    moves = []
    for k, entry in enumerate(written):
        clip_id = f"{_next_id(manifest):04d}"
        moves.append((stage / str(k), dataset / SUBSET / clip_id))
        manifest["clips"].append({"id": clip_id, "split": split, **entry, "tracking": stats, "calibration": calib})
    manifest["takes"].append({"session": name, "take": ref.take.name, "split": split, "provenance": digest,
                              **result.summary})
    _refresh(manifest)
    # The manifest first, then the clip folders, each moved whole: a folder in real-shot/ is always a complete
    # clip (the public loader lists the folders), and a run killed in between leaves the manifest naming clips
    # that are not there yet, which the next run notices (their digests no longer match) and redoes.
    write_manifest(dataset, manifest)
    from nlos_core.atomic import replace_folder

    for src, dst in moves:
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists():
            shutil.rmtree(dst)  # left by a run that was killed: not in the manifest
        replace_folder(src, dst)
    if report:
        from rig.package.report import take_report  # matplotlib only when asked for

        take_report(sess, ref.take.name, result, dataset / "reports" / f"{name}_{ref.take.name}.png", frames)
    return result


def _no_clip_advice(result: TakeResult, config: PackageConfig, track_config: TrackConfig) -> str:
    """Why a take gave no clip, and what would change that."""
    s = result.summary
    window, usable = s["window_frames"], s["usable_in_window"]
    run = int(s.get("longest_usable_run", 0))
    tips = []
    if usable < 0.5 * window and track_config.min_markers == 0:
        tips.append("--min-markers 3 accepts frames with one marker covered")
    if run and run < config.clip_frames:
        tips.append(f"--clip-frames {run} fits the longest usable run")
    why = (f"no clip: {usable} of {window} wall frames between the marks have a usable position, the longest run "
           f"{run} < {config.clip_frames} frames per clip")
    return why + (" (" + "; ".join(tips) + ")" if tips else "")


# ------------------------------------------------------------------------------------------ track, sync


def track_session(session: Path, *, takes: list[str] | None = None, config: TrackConfig | None = None,
                  progress: bool = False, plot: bool = True, allow_truncated: bool = False, work: Path | None = None
                  ) -> list[TakeOutcome]:
    """``rig track SESSION``: the ceiling pass of every take (or those named), reused where current.

    The first failing take raises: a person tracking one session wants its error, not a table.
    """
    refs = session_takes(Path(session), takes=takes, work=work)
    cfg = config or TrackConfig()
    return [prepare_take(r, track_config=cfg, size_px=PackageConfig().size_px, progress=progress, plot=plot,
                         stages=("ceiling",), raise_errors=True, allow_truncated=allow_truncated) for r in refs]


def sync_session(session: Path, *, takes: list[str] | None = None, progress: bool = False, plot: bool = True,
                 max_drift_ppm: float = 1000.0, work: Path | None = None) -> list[TakeOutcome]:
    """``rig sync SESSION``: the pulse signals of both videos and the sync of every take (or those named)."""
    refs = session_takes(Path(session), takes=takes, work=work)
    return [prepare_take(r, track_config=TrackConfig(), size_px=PackageConfig().size_px, progress=progress,
                         plot=plot, max_drift_ppm=max_drift_ppm, stages=("ceiling_signal", "wall", "sync"),
                         raise_errors=True) for r in refs]
