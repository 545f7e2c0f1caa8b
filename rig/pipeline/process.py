"""``rig process``: sessions -> dataset. Every take brought up to date (rig.pipeline.takes), then packaged in order.

A take already in the dataset is kept while its content digest (what its stages were made from, the packaging
settings and code) is unchanged and its clip files are intact; from the first take that differs on, takes are
packaged again, so the dataset equals one made from scratch. A failing take is reported and the others go on.
"""

from __future__ import annotations

import contextlib
import logging
import shlex
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nlos_core import lock
from nlos_core.config import to_plain
from nlos_core.errors import ConfigError, UserError, error_text
from rig.groundtruth.track import TrackConfig
from rig.package.alias import finish_alias, held_mode, prepare_alias
from rig.package.card import write_card
from rig.package.dataset import (
    drop_takes_after,
    kept_prefix,
    load_manifest,
    open_manifest,
    write_manifest,
)
from rig.package.export import small_dataset_warnings
from rig.package.take import PackageConfig, TakeResult
from rig.pipeline.runrecord import RunRecord, sigterm_as_interrupt
from rig.pipeline.staging import StagedTake, commit_package, package_digest, stage_package
from rig.pipeline.takes import TakeOutcome, TakeRef, session_takes
from rig.pipeline.workers import prepare_all
from rig.session.manifest import load_session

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


def dataset_config(config: PackageConfig, track_config: TrackConfig) -> dict[str, Any]:
    """The settings a dataset's clips are made with, as its manifest stores them."""
    return {**to_plain(config), "tracking": to_plain(track_config)}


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
            prepared = prepare_all(todo, track_config, config.size_px, progress, jobs, config.high_precision)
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
